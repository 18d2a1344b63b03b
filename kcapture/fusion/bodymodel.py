"""A body model per person: bone lengths learnt online from trusted frames, enforced softly.

A bone's length is learnt only from frames where both its joints are trusted (fused from Tracked
observations of at least two sensors): a running mean over the first WARMUP samples, then an
exponential average with weight `rate`, ignoring samples more than `outlier_frac` off. Enforcing
moves the two joints of each bone along it towards the learnt length, in proportion to the
mobility of its joints (per joint, in [0, 1]; robust uses 0.1 for a joint two sensors track, 0.9
for one only Inferred or predicted), so a poorly seen hand is pulled back to the right distance from its wrist
while a well-seen wrist barely moves.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from kcapture.fusion.arrays import finite_points, squared_norm
from kcapture.fusion.people import PersonTable
from kcapture.skeleton import BONES, N_JOINTS

WARMUP: Final = 30  # samples averaged plainly before the exponential average takes over
MIN_SAMPLES: Final = 10  # a bone is enforced once it has this many trusted samples
ITERATIONS: Final = 3  # Jacobi sweeps over the bones when enforcing


_BONES: Final = np.asarray(BONES)
# (24, 25) incidence of each bone's parent and child joint, to sum per-bone corrections per joint.
_PARENT_OF: Final = np.eye(N_JOINTS)[_BONES[:, 0]]
_CHILD_OF: Final = np.eye(N_JOINTS)[_BONES[:, 1]]
_SPREAD: Final = np.concatenate([_PARENT_OF, _CHILD_OF]).T  # (25, 48): bone shares to joints
_TOUCH: Final = _PARENT_OF + _CHILD_OF  # (24, 25) the two joints of each bone
_ALONG: Final = _CHILD_OF - _PARENT_OF  # (24, 25) each bone's vector from its joints
MIN_TOTAL_MOBILITY: Final = 1e-9  # keeps the share of two fixed joints (mobility 0) finite
MIN_LENGTH_M: Final = 1e-6  # a bone shorter than this has no direction to correct along


class BoneModel:
    """Bone lengths of many people (one `PersonTable` row each), learnt and enforced on (G, 25, 3)
    arrays of G people at once (`observe_many`, `enforce_many`) or one person (`observe`, `enforce`)."""

    def __init__(self, rate: float = 0.02, outlier_frac: float = 0.25):
        self.rate = rate
        self.outlier_frac = outlier_frac
        self.table = PersonTable(lengths=((len(BONES),), np.nan), counts=((len(BONES),), 0.0))

    @property
    def lengths(self) -> dict[int, np.ndarray]:
        """person id -> (24,) learnt bone lengths (m), NaN unknown (a copy)."""
        return {p: self.table.lengths[self.table.row(p)].copy() for p in self.table.ids}

    def observe(self, person: int, joints: np.ndarray, trusted: np.ndarray) -> None:
        """Learn from one person's joints (25, 3) where `trusted` (25,) bool marks good joints."""
        self.observe_many([person], joints[None], trusted[None])

    def observe_many(self, people, joints: np.ndarray, trusted: np.ndarray) -> None:
        """Learn from G people's (ids) joints (G, 25, 3) where `trusted` (G, 25) marks good joints."""
        rows = self.table.rows(people)
        L, n = self.table.lengths[rows], self.table.counts[rows]
        ok = trusted[:, _BONES[:, 0]] & trusted[:, _BONES[:, 1]]
        vec = joints[:, _BONES[:, 1]] - joints[:, _BONES[:, 0]]
        sample = np.sqrt(squared_norm(vec))
        off = np.abs(sample - L) > self.outlier_frac * L  # False where L is unknown (NaN)
        ok &= np.isfinite(sample) & ~((n >= WARMUP) & off)
        gain = np.where(n < WARMUP, 1.0 / (n + 1), self.rate)
        L = np.where(ok, np.where(n == 0, sample, L + gain * (sample - L)), L)
        self.table.lengths[rows], self.table.counts[rows] = L, n + ok

    def forget(self, keep: set[int]) -> None:
        """Drop the people not in `keep`."""
        self.table.forget(keep)

    def enforce(self, person: int, joints: np.ndarray, mobility: np.ndarray) -> np.ndarray:
        """One person's joints (25, 3) with the learnt bones' lengths restored softly (see
        `enforce_many`); a copy."""
        if person not in self.table:
            return joints.copy()
        return self.enforce_many([person], joints[None], mobility[None])[0]

    def enforce_many(self, people, joints: np.ndarray, mobility: np.ndarray) -> np.ndarray:
        """G people's joints (G, 25, 3) with the learnt bones' lengths restored softly; a copy.

        mobility (G, 25) in [0, 1]: how freely a joint may move (small for a well-seen joint). Each
        bone's length error is corrected by the larger mobility of its two joints, shared between
        them in proportion to their mobilities (a distance constraint of position-based dynamics),
        over ITERATIONS Jacobi sweeps. Bones not yet learnt (or of a person never observed), or with
        a missing joint, are left alone.
        """
        rows = self.table.find(people)
        known = rows >= 0
        L = np.where(known[:, None], self.table.lengths[np.maximum(rows, 0)], np.nan)
        ready = known[:, None] & (self.table.counts[np.maximum(rows, 0)] >= MIN_SAMPLES)  # (G, 24)
        m_p, m_c = mobility[:, _BONES[:, 0]], mobility[:, _BONES[:, 1]]
        total = np.maximum(m_p + m_c, MIN_TOTAL_MOBILITY)
        strength = np.maximum(m_p, m_c)
        # per bone, its correction's share at the parent (+) and at the child (-): (G, 48)
        share = np.concatenate([strength * m_p / total, -strength * m_c / total], axis=1)[..., None]
        finite = finite_points(joints)  # (G, 25); enforcing keeps a joint finite or missing
        ready &= finite[:, _BONES[:, 0]] & finite[:, _BONES[:, 1]]
        target = np.where(ready, L, 0.0)
        out = np.where(finite[..., None], joints, 0.0)
        for _ in range(ITERATIONS):
            vec = _ALONG @ out  # (G, 24, 3) child - parent
            length = np.sqrt(squared_norm(vec))
            ok = ready & (length > MIN_LENGTH_M)
            stretch = np.where(ok, (length - target) / np.where(ok, length, 1.0), 0.0)
            step = vec * stretch[..., None]  # (G, 24, 3) the length error along the bone, 0 if not enforced
            delta = _SPREAD @ (np.concatenate([step, step], axis=1) * share)  # (G, 25, 3)
            counts = ok.astype(np.float64) @ _TOUCH  # (G, 25) bones enforced at each joint
            out = out + delta / np.maximum(counts, 1)[..., None]
        return np.where(finite[..., None], out, np.nan)
