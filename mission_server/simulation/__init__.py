"""Closed-loop simulation without MAVLink: planner + tracking controller + plant (closed_loop,
tracking), and the benchmark (bench).
"""
