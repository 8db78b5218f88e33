"""Metric Temporal Logic: syntax tree, parser, negation normal form and monitor.

The language and its discrete-time semantics are those of
``../shared/scenarios/FORMAT.md``; see the module docstrings for the details.
"""

from .monitor import holds, robustness, satisfaction
from .nnf import is_nnf, to_nnf
from .parser import parse
from .syntax import (
    FALSE,
    TRUE,
    UNBOUNDED,
    Always,
    And,
    Atom,
    Const,
    Eventually,
    Formula,
    HorizonEnds,
    Implies,
    Interval,
    MTLError,
    MTLSyntaxError,
    Next,
    Not,
    Or,
    Release,
    Until,
    atoms,
    children,
    intervals,
    whole_steps,
)

__all__ = [
    "parse",
    "to_nnf",
    "is_nnf",
    "satisfaction",
    "holds",
    "robustness",
    "MTLError",
    "MTLSyntaxError",
    "Formula",
    "Const",
    "Atom",
    "Not",
    "And",
    "Or",
    "Implies",
    "Next",
    "Eventually",
    "Always",
    "Until",
    "Release",
    "HorizonEnds",
    "Interval",
    "UNBOUNDED",
    "TRUE",
    "FALSE",
    "atoms",
    "children",
    "intervals",
    "whole_steps",
]
