"""Limb-consistent sources: an arm or a leg taken from one view where the views disagree about it.

Where two views put an elbow or a knee in different places (real Kinects disagree by 10-30 cm on
limbs, each with its own tracking error), a per-joint weighted mean stitches one limb from joints of
different views and breaks its bone lengths. `limb_sources` lowers, chain by chain, the other views'
weights on the joints the chain's main view (the most weight on the chain) tracks: not at all while
the chain's core joints (shoulder-elbow-wrist, hip-knee-ankle; the hand tips and thumbs are too
noisy to judge by) agree within `gate_m - blend_m`, wholly beyond `gate_m`, linearly in between,
so a chain drifting across the gate is not switched from one frame to the next. A joint only the
other views track still comes from them. The robust fusion's body model keeps the bone lengths
steady across a switch.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from kcapture.fusion.arrays import squared_norm
from kcapture.skeleton import Joint, TrackingState

J = Joint
LIMB_CHAINS: Final = tuple(np.array(c) for c in (  # each arm and leg, shoulder or hip to the tips
    (J.ShoulderLeft, J.ElbowLeft, J.WristLeft, J.HandLeft, J.HandTipLeft, J.ThumbLeft),
    (J.ShoulderRight, J.ElbowRight, J.WristRight, J.HandRight, J.HandTipRight, J.ThumbRight),
    (J.HipLeft, J.KneeLeft, J.AnkleLeft, J.FootLeft),
    (J.HipRight, J.KneeRight, J.AnkleRight, J.FootRight)))
CORE: Final = 3  # each chain's first joints judge it (shoulder-elbow-wrist, hip-knee-ankle)
del J


def limb_sources(joints: np.ndarray, present: np.ndarray, states: np.ndarray, weights: np.ndarray,
                 gate_m: float, blend_m: float = 0.0) -> np.ndarray:
    """The weights (S, G, 25) with each limb chain moved towards its main view (module docstring).

    joints (S, G, 25, 3) world metres; present (S, G, 25) observations with a position; states
    (S, G, 25); weights (S, G, 25) >= 0. A view's disagreement on a chain is its worst Tracked core
    joint's distance from the chain's weighted mean; the chain's is the worst view's."""
    share = _takeover(joints, present, states, weights, gate_m, blend_m)  # (G, 4)
    if not share.any():
        return weights
    weights = weights.copy()
    for c, chain in enumerate(LIMB_CHAINS):
        if not share[:, c].any():
            continue
        w = weights[:, :, chain]  # (S, G, C)
        tracked = (w > 0) & (states[:, :, chain] == TrackingState.Tracked)
        keep = np.argmax(w.sum(axis=2), axis=0)  # (G,) the view with the most weight on the chain
        kept = np.take_along_axis(tracked, keep[None, :, None], axis=0)[0]  # (G, C) it tracks these
        other = np.arange(len(w))[:, None] != keep[None, :]  # (S, G)
        scale = np.where(other[..., None] & kept[None], 1.0 - share[None, :, c, None], 1.0)
        weights[:, :, chain] = w * scale  # the rest stays where it is seen
    return weights


def _takeover(joints, present, states, weights, gate_m: float, blend_m: float) -> np.ndarray:
    """(G, 4) how much each chain's main view takes it over: 0 up to gate_m - blend_m of
    disagreement on its core joints, 1 from gate_m on; 0 where fewer than two views track it."""
    wc = weights[:, :, _CORES]  # (S, G, 4, CORE)
    p = np.where(present[:, :, _CORES, None], joints[:, :, _CORES], 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.einsum("sgkc,sgkcx->gkcx", wc, p) / wc.sum(0)[..., None]
    d2 = squared_norm(p - mean[None])
    tracked = (wc > 0) & (states[:, :, _CORES] == TrackingState.Tracked)
    spread = np.sqrt(np.where(tracked, d2, 0.0).max(axis=(0, 3)))  # (G, 4) the worst view's worst joint
    views = tracked.any(axis=3).sum(0)  # (G, 4) views tracking the chain's core
    start = gate_m - blend_m
    share = np.clip((spread - start) / blend_m, 0.0, 1.0) if blend_m > 0 else (spread > gate_m) * 1.0
    return np.where(views >= 2, share, 0.0)


_CORES: Final = np.array([chain[:CORE] for chain in LIMB_CHAINS])  # (4, CORE)
