"""Numbers and arrays as JSON values: a non-finite or missing number is ``null`` (JSON has no
NaN or infinity), an array is nested lists of floats."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["json_number", "json_rows"]


def json_number(x: float | None) -> float | None:
    """``x`` as a float, or None when it is None, NaN or infinite."""
    return float(x) if x is not None and math.isfinite(x) else None


def json_rows(a: np.ndarray | None) -> list:
    """The array ``a`` as nested lists of floats ([] for None)."""
    return [] if a is None else np.asarray(a, dtype=float).tolist()
