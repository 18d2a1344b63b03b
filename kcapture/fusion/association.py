"""Which bodies seen by different sensors are the same person (world frame, per tick)."""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from kcapture.skeleton import Joint

TORSO = (Joint.SpineBase, Joint.SpineMid, Joint.SpineShoulder)
GATE_M = 0.4


def body_centres(joints: np.ndarray, states: np.ndarray) -> np.ndarray:
    """Torso centre of each body, (B, 25, 3) and (B, 25) -> (B, 3); NaN when no torso joint."""
    torso = joints[:, TORSO, :]
    seen = (states[:, TORSO] > 0)[..., None]
    with np.errstate(invalid="ignore"):
        return np.where(seen, torso, 0.0).sum(1) / seen.sum(1)


def match(centres_a: np.ndarray, centres_b: np.ndarray, gate_m: float = GATE_M) -> list[tuple[int, int]]:
    """Hungarian assignment between centres (A, 3) and (B, 3), pairs closer than `gate_m` only."""
    if len(centres_a) == 0 or len(centres_b) == 0:
        return []
    cost = np.linalg.norm(centres_a[:, None, :] - centres_b[None, :, :], axis=-1)
    cost = np.where(np.isfinite(cost), cost, 1e6)
    rows, cols = linear_sum_assignment(cost)
    return [(int(r), int(c)) for r, c in zip(rows, cols) if cost[r, c] <= gate_m]
