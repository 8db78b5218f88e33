"""The command line, on top of everything (nothing imports it): one module per command and their
shared helpers.
"""
