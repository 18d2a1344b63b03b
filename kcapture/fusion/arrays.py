"""Two array helpers for points (..., 3), several times faster than numpy's reductions over a
length-3 last axis (`isfinite(x).all(-1)`, `(x * x).sum(-1)`), which the fusion runs every tick on
arrays over sensors x people x joints."""

from __future__ import annotations

import numpy as np


def finite_points(x: np.ndarray) -> np.ndarray:
    """(...) bool: all three coordinates of each point of x (..., 3) are finite."""
    return np.isfinite(x[..., 0]) & np.isfinite(x[..., 1]) & np.isfinite(x[..., 2])


def squared_norm(x: np.ndarray) -> np.ndarray:
    """(...) squared length of each vector of x (..., 3)."""
    return np.einsum("...k,...k->...", x, x)
