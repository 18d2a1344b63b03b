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

from kcapture.skeleton import BONES, N_JOINTS

WARMUP: Final = 30  # samples averaged plainly before the exponential average takes over
MIN_SAMPLES: Final = 10  # a bone is enforced once it has this many trusted samples
ITERATIONS: Final = 3  # Jacobi sweeps over the bones when enforcing


_BONES: Final = np.asarray(BONES)


class BoneModel:
    """Bone lengths of G people (one row each), learnt and enforced on (G, 25, 3) arrays."""

    def __init__(self, rate: float = 0.02, outlier_frac: float = 0.25):
        self.rate = rate
        self.outlier_frac = outlier_frac
        self.lengths: dict[int, np.ndarray] = {}  # person id -> (24,) metres, NaN unknown
        self.counts: dict[int, np.ndarray] = {}  # person id -> (24,) samples used

    def observe(self, person: int, joints: np.ndarray, trusted: np.ndarray) -> None:
        """Learn from one person's joints (25, 3) where `trusted` (25,) bool marks good joints."""
        L = self.lengths.setdefault(person, np.full(len(BONES), np.nan))
        n = self.counts.setdefault(person, np.zeros(len(BONES)))
        ok = trusted[_BONES[:, 0]] & trusted[_BONES[:, 1]]
        sample = np.linalg.norm(joints[_BONES[:, 1]] - joints[_BONES[:, 0]], axis=-1)
        with np.errstate(invalid="ignore"):
            off = np.abs(sample - L) > self.outlier_frac * L
        ok &= np.isfinite(sample) & ~((n >= WARMUP) & off)
        gain = np.where(n < WARMUP, 1.0 / (n + 1), self.rate)
        L[ok] = np.where(n[ok] == 0, sample[ok], L[ok] + gain[ok] * (sample[ok] - L[ok]))
        n[ok] += 1

    def forget(self, keep: set[int]) -> None:
        """Drop the people not in `keep`."""
        for person in [p for p in self.lengths if p not in keep]:
            del self.lengths[person], self.counts[person]

    def enforce(self, person: int, joints: np.ndarray, mobility: np.ndarray) -> np.ndarray:
        """joints (25, 3) with the learnt bones' lengths restored softly; a copy.

        mobility (25,) in [0, 1]: how freely a joint may move (small for a well-seen joint). Each
        bone's length error is corrected by the larger mobility of its two joints, shared between
        them in proportion to their mobilities (a distance constraint of position-based dynamics),
        over ITERATIONS Jacobi sweeps. Bones not yet learnt, or with a missing joint, are left alone.
        """
        out = joints.copy()
        L = self.lengths.get(person)
        if L is None:
            return out
        ready = self.counts[person] >= MIN_SAMPLES
        parent, child = _BONES[ready, 0], _BONES[ready, 1]
        target = L[ready]
        m_p, m_c = mobility[parent], mobility[child]
        total = np.maximum(m_p + m_c, 1e-9)
        strength = np.maximum(m_p, m_c)
        for _ in range(ITERATIONS):
            vec = out[child] - out[parent]
            length = np.linalg.norm(vec, axis=-1)
            ok = np.isfinite(length) & (length > 1e-6)
            err = np.where(ok, length - target, 0.0)
            direction = np.where(ok[:, None], vec / np.where(ok, length, 1.0)[:, None], 0.0)
            step = (strength * err)[:, None] * direction
            delta = np.zeros_like(out)
            counts = np.zeros(N_JOINTS)
            np.add.at(delta, parent, step * (m_p / total)[:, None])
            np.add.at(delta, child, -step * (m_c / total)[:, None])
            np.add.at(counts, parent, ok)
            np.add.at(counts, child, ok)
            out = out + delta / np.maximum(counts, 1)[:, None]
        return out
