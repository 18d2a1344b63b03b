"""The plain baseline: per joint, the mean of the Tracked observations across sensors."""

from __future__ import annotations

import numpy as np

from kcapture.fused import FusedBody, FusedFrame
from kcapture.fusion import SensorView
from kcapture.fusion.association import body_centres, match
from kcapture.rig import Rig
from kcapture.skeleton import TrackingState


class MeanFuser:
    """Groups bodies across sensors greedily by torso centre, then averages Tracked joints
    (Inferred ones only where no sensor tracks the joint). Fused ids follow the groups over time."""

    def __init__(self, rig: Rig):
        self.rig = rig
        self._next_id = 1
        self._last: dict[int, np.ndarray] = {}  # fused id -> torso centre (3,)

    def step(self, frame: int, t: float, views: list[SensorView]) -> FusedFrame:
        groups: list[list[tuple[int, int]]] = []  # each: [(view index, body index)]
        centres: list[np.ndarray] = []
        for v_i, v in enumerate(views):
            c = body_centres(v.joints, v.states)
            pairs = dict((b, g) for g, b in match(np.array(centres).reshape(-1, 3), c)) \
                if centres else {}
            for b in range(len(v.tracking_ids)):
                if b in pairs:
                    groups[pairs[b]].append((v_i, b))
                else:
                    groups.append([(v_i, b)])
                    centres.append(c[b])
        bodies = [self._fuse_group(views, g) for g in groups]
        ids = self._assign_ids([body_centres(b[0][None], b[1][None])[0] for b in bodies])
        return FusedFrame(frame, t, [FusedBody(i, j, s, c, src)
                                     for i, (j, s, c, src) in zip(ids, bodies)])

    @staticmethod
    def _fuse_group(views: list[SensorView], group: list[tuple[int, int]]):
        joints = np.stack([views[v].joints[b] for v, b in group])  # (S, 25, 3)
        states = np.stack([views[v].states[b] for v, b in group])  # (S, 25)
        tracked = states == TrackingState.Tracked
        use = np.where(tracked.any(0), tracked, states == TrackingState.Inferred)
        n = use.sum(0)
        with np.errstate(invalid="ignore"):
            fused = np.where(use[..., None], joints, 0.0).sum(0) / n[:, None]
        state = np.where(tracked.any(0), 2, np.where(n > 0, 1, 0)).astype(np.uint8)
        fused[n == 0] = np.nan
        confidence = n / len(group)
        sources = tuple(sorted({views[v].sensor_id for v, _ in group}))
        return fused, state, confidence, sources

    def _assign_ids(self, centres: list[np.ndarray]) -> list[int]:
        last_ids = list(self._last)
        prev = np.array([self._last[i] for i in last_ids]).reshape(-1, 3)
        now = np.array(centres).reshape(-1, 3)
        pairs = dict(match(now, prev, gate_m=0.5))
        ids = []
        for k in range(len(centres)):
            if k in pairs:
                ids.append(last_ids[pairs[k]])
            else:
                ids.append(self._next_id)
                self._next_id += 1
        self._last = {i: c for i, c in zip(ids, now) if np.all(np.isfinite(c))}
        return ids
