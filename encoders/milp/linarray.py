"""Arrays of small affine expressions over model variables.

A :class:`LinArray` of length T holds T expressions ``e_i = const_i + sum_k coefs[i, k] x[cols[i, k]]``
with a fixed width K (padded with zero coefficients). The encoder uses them as *enabling
literals*: "e_i = 1 implies subformula holds at time t_i". Keeping them as arrays lets every
operator emit its rows for all time steps in one call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LinArray:
    const: np.ndarray  # (T,)
    cols: np.ndarray  # (T, K) int64
    coefs: np.ndarray  # (T, K) float

    @staticmethod
    def constant(length: int, value: float) -> LinArray:
        return LinArray(
            np.full(length, float(value)),
            np.zeros((length, 0), dtype=np.int64),
            np.zeros((length, 0)),
        )

    @staticmethod
    def of_vars(idx: np.ndarray) -> LinArray:
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        return LinArray(np.zeros(len(idx)), idx[:, None], np.ones((len(idx), 1)))

    def __len__(self) -> int:
        return len(self.const)

    @property
    def width(self) -> int:
        return self.cols.shape[1]

    @property
    def is_constant(self) -> np.ndarray:
        """Per entry: True where the expression has no variable term."""
        return ~np.any(self.coefs != 0.0, axis=1) if self.width else np.ones(len(self), dtype=bool)

    def take(self, which: np.ndarray) -> LinArray:
        return LinArray(self.const[which], self.cols[which], self.coefs[which])

    def padded(self, width: int) -> LinArray:
        if width == self.width:
            return self
        extra = width - self.width
        t = len(self)
        return LinArray(
            self.const,
            np.hstack([self.cols, np.zeros((t, extra), dtype=np.int64)]),
            np.hstack([self.coefs, np.zeros((t, extra))]),
        )

    @staticmethod
    def concat(parts: list[LinArray]) -> LinArray:
        """Stack entries of several arrays (lengths add up)."""
        if not parts:
            return LinArray.constant(0, 0.0)
        width = max(p.width for p in parts)
        parts = [p.padded(width) for p in parts]
        return LinArray(
            np.concatenate([p.const for p in parts]),
            np.vstack([p.cols for p in parts]),
            np.vstack([p.coefs for p in parts]),
        )

    @staticmethod
    def add(parts: list[LinArray]) -> LinArray:
        """Entry-wise sum of arrays of the same length (widths add up)."""
        return LinArray(
            np.sum([p.const for p in parts], axis=0),
            np.hstack([p.cols for p in parts]),
            np.hstack([p.coefs for p in parts]),
        )

    def scaled(self, factor: np.ndarray | float) -> LinArray:
        f = np.asarray(factor, dtype=float)
        return LinArray(self.const * f, self.cols, self.coefs * (f[:, None] if f.ndim else f))
