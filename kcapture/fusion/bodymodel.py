"""A body model per person: bone lengths learnt online from trusted frames, enforced softly.

A bone's length is learnt only from frames where both its joints are trusted (fused from Tracked
observations of several agreeing sensors): a running mean over the first WARMUP samples, then an
exponential average with weight `rate`, ignoring samples more than `outlier_frac` off. Enforcing
moves each child joint (with its whole subtree) along its bone towards the learnt length, by the
fraction `stiffness` (per joint, in [0, 1]: about 0.2 for a well-seen joint, up to 0.9 for one that
only Inferred or predicted), parents first, so a hand stays at forearm length from its wrist.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from kcapture.skeleton import BONES, N_JOINTS

WARMUP: Final = 30  # samples averaged plainly before the exponential average takes over
MIN_SAMPLES: Final = 10  # a bone is enforced once it has this many trusted samples


def _subtrees() -> list[np.ndarray]:
    """For each joint, the indices of itself and all its descendants."""
    children: dict[int, list[int]] = {i: [] for i in range(N_JOINTS)}
    for parent, child in BONES:
        children[parent].append(child)

    def collect(j: int) -> list[int]:
        out = [j]
        for c in children[j]:
            out += collect(c)
        return out

    return [np.array(collect(j)) for j in range(N_JOINTS)]


SUBTREE: Final = _subtrees()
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

    def enforce(self, person: int, joints: np.ndarray, stiffness: np.ndarray) -> np.ndarray:
        """joints (25, 3) with each bone pulled towards its learnt length by stiffness (25,) of
        the child; a copy. Bones not yet learnt, or with a missing joint, are left alone."""
        out = joints.copy()
        L = self.lengths.get(person)
        if L is None:
            return out
        ready = self.counts[person] >= MIN_SAMPLES
        for b, (parent, child) in enumerate(BONES):
            if not ready[b]:
                continue
            vec = out[child] - out[parent]
            length = float(np.sqrt(vec @ vec))
            if not np.isfinite(length) or length < 1e-6:
                continue
            step = stiffness[child] * (L[b] - length)
            out[SUBTREE[child]] += vec * (step / length)
        return out

