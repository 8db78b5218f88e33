"""Missions as ground stations send them.

Mission, fence and rally items (items); the files: QGC .plan (plan_file), QGC WPL (wpl_file),
what both share (mission_file) and the loader that tells them apart (files); the translation of
a mission into a scenario with an MTL specification (translation), with its settings
(spec_settings), the items as local geometry (plan_geometry) and the horizon estimate
(horizon); the local frame (geodesy); the shipped sample missions (samples, and the files
beside it).
"""
