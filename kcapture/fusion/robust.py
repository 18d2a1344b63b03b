"""`--fusion robust` (the default): the paper's weighted sum with better weights, outlier rejection,
left/right correction, a temporal filter and a body model; every part switchable in RobustOptions.

Per tick, for the G people seen by S sensors (arrays over sensors x people x joints):
1. association (`Associator`): stable fused ids, Hungarian on spine centres in the floor plane;
2. left/right (`LeftRight`): back views get their mirror pairs swapped and weight `back_weight`;
3. weights, a product of: state (Tracked 1, Inferred `inferred_weight`, NotTracked 0); distance
   to the sensor, 1 / (1 + (d / distance_ref_m)^2)^2, as Kinect depth noise grows with d^2;
   viewing angle, angle_floor + (1 - angle_floor) |cos| of the torso normal against the
   direction to the sensor; image border, margin to the nearest image edge / border_px, clipped to
   [0, 1] (projected with the sensor's intrinsics if given, else the Kinect default);
   agreement with the filter's prediction, exp(-e^2 / 2 prediction_sigma_m^2) (floor 1e-3),
   which only ranks the sensors against each other: the measurement's strength (the Kalman
   variance and the confidence) comes from the other factors, so a prediction gone astray
   cannot talk the filter out of listening to the sensors;
4. outliers: per joint, the observation farthest from the weighted median of the others (and the
   prediction, with the mean weight) is dropped when farther than outlier_gate_m;
5. the weighted mean, then the constant-velocity Kalman per joint (`filters.JointKalman`), with
   measurement variance measurement_sigma_m^2 / sum of weights; a joint no sensor sees this tick
   rides on its parent with its last fused offset instead of coasting on its own velocity;
6. the body model (`bodymodel.BoneModel`): bone lengths from trusted joints, enforced softly.
Output state: 2 from at least one Tracked observation, 1 from Inferred ones only or from the
filter's prediction while a joint is briefly unseen (max_coast_s), 0 missing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final

import numpy as np

from kcapture.formats.camera import Intrinsics
from kcapture.formats.fused import FusedBody, FusedFrame
from kcapture.formats.rig import Rig
from kcapture.fusion import SensorView
from kcapture.fusion.association import Associator, dense, planar, rig_up
from kcapture.fusion.bodymodel import BoneModel
from kcapture.fusion.filters import JointKalman, KalmanParams
from kcapture.fusion.leftright import LeftRight
from kcapture.skeleton import BONES, END_JOINTS, N_JOINTS, PARENT, TrackingState, facing_direction
from kcapture.transforms import T_cv_from_sensor, invert

PREDICTION_FLOOR: Final = 1e-3
# Body model mobility of a joint fused from >= 2 Tracked observations, from 1, from none.
MOBILITY: Final = (0.1, 0.3, 0.9)
TRUSTED_SOURCES: Final = 2  # Tracked observations a joint needs to teach the body model


def _default_psd() -> tuple[float, ...]:
    psd = np.full(N_JOINTS, 6.0)
    psd[list(END_JOINTS)] = 20.0  # hands and feet accelerate hardest
    return tuple(psd)


@dataclass(frozen=True)
class RobustOptions:
    """Switches and parameters of the robust fusion (see the module docstring)."""

    leftright: bool = True
    weight_state: bool = True
    weight_distance: bool = True
    weight_angle: bool = True
    weight_border: bool = True
    weight_prediction: bool = True
    outliers: bool = True
    filter: bool = True
    bodymodel: bool = True
    inferred_weight: float = 0.2
    back_weight: float = 0.25  # a back view's noise is about twice a front view's
    distance_ref_m: float = 3.0
    angle_floor: float = 0.3
    border_px: float = 30.0
    prediction_sigma_m: float = 0.25
    outlier_gate_m: float = 0.25
    measurement_sigma_m: float = 0.03
    kalman: KalmanParams = field(default_factory=lambda: KalmanParams(accel_psd=_default_psd()))


def weighted_median(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Component-wise weighted median over axis 0: the value at which the cumulative weight first
    reaches half, except that two points give their weighted mean (a median of two is no choice).
    values (K, ..., 3), weights (K, ...) >= 0 -> (..., 3); NaN where all weights are 0."""
    return _weighted_median(values, weights[None])[0]


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted medians of values (K, ..., 3) over K for M weight sets (M, K, ...) -> (M, ..., 3),
    sorting the values once."""
    x = np.where(np.isfinite(values), values, 0.0)
    order = np.argsort(np.where(np.isfinite(values), values, np.inf), axis=0)  # (K, ..., 3)
    xs = np.take_along_axis(x, order, 0)
    w = np.broadcast_to(weights[..., None], weights.shape + (3,))
    ws = np.take_along_axis(w, np.broadcast_to(order[None], w.shape), 1)  # (M, K, ..., 3)
    cum = np.cumsum(ws, axis=1)
    total = cum[:, -1]
    k = np.argmax(cum >= 0.5 * total[:, None], axis=1)  # (M, ..., 3)
    median = np.take_along_axis(np.broadcast_to(xs[None], ws.shape), k[:, None], 1)[:, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.einsum("mk...,k...->m...", ws, xs) / total
    two = (weights > 0).sum(1)[..., None] == 2
    return np.where(total > 0, np.where(two, mean, median), np.nan)


def reject_outliers(joints: np.ndarray, weights: np.ndarray, predicted: np.ndarray,
                    gate_m: float) -> np.ndarray:
    """Weights with, per joint, the worst observation zeroed when it lies farther than gate_m from
    the weighted median of the other sensors and the prediction.

    joints (S, G, 25, 3), weights (S, G, 25), predicted (G, 25, 3) NaN where none -> (S, G, 25)."""
    S = len(joints)
    used = weights > 0
    n_used = used.sum(0)
    mean_w = np.divide(weights.sum(0), n_used, out=np.zeros(weights.shape[1:]), where=n_used > 0)
    has_pred = np.isfinite(predicted).all(-1)
    pts = np.concatenate([joints, np.where(has_pred[..., None], predicted, np.nan)[None]], 0)
    w_all = np.concatenate([weights, np.where(has_pred, mean_w, 0.0)[None]], 0)
    others = np.broadcast_to(w_all[None], (S,) + w_all.shape).copy()
    others[np.arange(S), np.arange(S)] = 0.0  # leave each sensor out of its own reference
    ref = _weighted_median(pts, others)  # (S, G, 25, 3)
    dev = np.where(used, np.linalg.norm(joints - ref, axis=-1), np.nan)
    dev = np.where(np.isfinite(dev), dev, -1.0)
    worst = np.argmax(dev, axis=0)
    drop = (np.arange(S)[:, None, None] == worst[None]) & (dev > gate_m) & ((n_used + has_pred) >= 2)
    return np.where(drop, 0.0, weights)


def border_weight(joints: np.ndarray, T_sensor_from_world: np.ndarray, intrinsics: list[Intrinsics],
                  border_px: float) -> np.ndarray:
    """Margin to the image edge / border_px, clipped to [0, 1]; 0 behind the camera.

    joints (S, G, 25, 3) world, T_sensor_from_world (S, 4, 4) -> (S, G, 25)."""
    T_cv = T_cv_from_sensor @ T_sensor_from_world
    p = np.einsum("sij,sgkj->sgki", T_cv[:, :3, :3], joints) + T_cv[:, None, None, :3, 3]
    K = np.array([[i.fx, i.fy, i.cx, i.cy, i.image_size[0], i.image_size[1]] for i in intrinsics])
    K = K[:, None, None, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.where(p[..., 2] > 0.1, p[..., 2], np.nan)
        u = K[..., 0] * p[..., 0] / z + K[..., 2]
        v = K[..., 1] * p[..., 1] / z + K[..., 3]
        margin = np.minimum(np.minimum(u, K[..., 4] - 1 - u), np.minimum(v, K[..., 5] - 1 - v))
        w = np.clip(margin / border_px, 0.0, 1.0)
    return np.where(np.isfinite(w), w, 0.0)


class RobustFuser:
    """The robust fusion. intrinsics: sensor name -> Intrinsics for the border weight (optional)."""

    def __init__(self, rig: Rig, options: RobustOptions = RobustOptions(),
                 intrinsics: dict[str, Intrinsics] | None = None, associator: Associator | None = None):
        self.rig = rig
        self.options = options
        self.intrinsics = intrinsics or {}
        self.associator = associator or Associator()
        self.leftright = LeftRight()
        self.bones = BoneModel()
        self._filters: dict[int, JointKalman] = {}
        self._offsets: dict[int, np.ndarray] = {}  # person -> (25, 3) last fused joint - parent
        self._kinect = Intrinsics.kinect_default()

    def _intrinsics(self, name: str) -> Intrinsics:
        return self.intrinsics.get(name) or self._kinect

    def step(self, frame: int, t: float, views: list[SensorView]) -> FusedFrame:
        o = self.options
        groups = self.associator.update(t, views)
        keep = self.associator.track_ids
        self._filters = {k: f for k, f in self._filters.items() if k in keep}
        self._offsets = {k: v for k, v in self._offsets.items() if k in keep}
        self.leftright.forget(keep)
        self.bones.forget(keep)
        if not groups:
            return FusedFrame(frame, t, [])
        joints, states, _ = dense(views, groups)
        S, G = joints.shape[:2]
        up = rig_up([v.T_world_from_sensor for v in views])
        sensor_ids = [v.sensor_id for v in views]
        back = np.zeros((S, G), bool)
        if o.leftright:
            sensor_pos = np.stack([v.T_world_from_sensor[:3, 3] for v in views])
            for g, grp in enumerate(groups):
                joints[:, g], states[:, g], back[:, g] = self.leftright.correct(
                    grp.id, t, sensor_ids, sensor_pos, joints[:, g], states[:, g], up)
        present = np.isfinite(joints).all(-1)
        predicted = np.stack([self._filter(grp.id).predict(t) for grp in groups])  # (G, 25, 3)
        evidence, agree = self._weights(groups, views, joints, states, present, back, predicted, up)
        weights = evidence * agree
        if o.outliers:
            weights = reject_outliers(joints, weights, predicted if o.filter else
                                      np.full_like(predicted, np.nan), o.outlier_gate_m)
        total = weights.sum(0)
        evidence = np.where(weights > 0, evidence, 0.0).sum(0)  # (G, 25) strength of the measurement
        n_tracked = ((weights > 0) & (states == TrackingState.Tracked)).sum(0)
        with np.errstate(invalid="ignore", divide="ignore"):
            measured = np.einsum("sgj,sgjk->gjk", weights, np.where(present[..., None], joints, 0.0)) \
                / total[..., None]
        measured[total <= 0] = np.nan
        state = np.where(n_tracked > 0, TrackingState.Tracked,
                         np.where(total > 0, TrackingState.Inferred, TrackingState.NotTracked))
        bodies = []
        for g, grp in enumerate(groups):
            out = measured[g]
            if o.filter:
                var = np.where(total[g] > 0, o.measurement_sigma_m**2 / np.maximum(evidence[g], 1e-9),
                               np.nan)
                out = self._hold_unseen(grp.id, self._filter(grp.id).update(t, measured[g], var),
                                        total[g] <= 0)
            st = np.where(np.isfinite(out).all(-1),
                          np.maximum(state[g], TrackingState.Inferred), TrackingState.NotTracked)
            if o.bodymodel:
                trusted = (st == TrackingState.Tracked) & (n_tracked[g] >= TRUSTED_SOURCES)
                self.bones.observe(grp.id, out, trusted)
                mobility = np.select([n_tracked[g] >= 2, n_tracked[g] == 1], MOBILITY[:2], MOBILITY[2])
                out = self.bones.enforce(grp.id, out, mobility)
            confidence = np.where(st > 0, np.where(total[g] > 0, 1.0 - np.exp(-evidence[g]), 0.1), 0.0)
            sources = tuple(sorted({views[s].sensor_id for s, _ in grp.members}))
            bodies.append(FusedBody(grp.id, out, st.astype(np.uint8), confidence, sources))
        return FusedFrame(frame, t, bodies)

    def _hold_unseen(self, person: int, joints: np.ndarray, unseen: np.ndarray) -> np.ndarray:
        """joints (25, 3) with each unseen (25,) joint placed at its parent plus its last offset.

        A noisy hand's velocity estimate, coasted alone, can carry it a metre off in ten frames;
        held on its parent it keeps the bone length and follows the body."""
        offsets = self._offsets.setdefault(person, np.full((N_JOINTS, 3), np.nan))
        out = joints.copy()
        if unseen[1:].any():
            for parent, child in BONES:  # parents come before their children
                # only while the filter still coasts the joint (max_coast_s), so holding ends too
                if (unseen[child] and np.isfinite(out[child]).all() and np.isfinite(offsets[child]).all()
                        and np.isfinite(out[parent]).all()):
                    out[child] = out[parent] + offsets[child]
        seen = ~unseen & np.isfinite(out).all(-1)
        seen[0] = False  # the root has no parent
        offsets[seen] = out[seen] - out[PARENT[seen]]
        return out

    def _filter(self, person: int) -> JointKalman:
        if person not in self._filters:
            self._filters[person] = JointKalman(N_JOINTS, self.options.kalman)
        return self._filters[person]

    def _weights(self, groups, views, joints, states, present, back, predicted, up):
        """(S, G, 25) observation weights, the product of the enabled parts but the prediction's,
        and (S, G, 25) the agreement with the prediction (ones when that part is off)."""
        o = self.options
        if o.weight_state:
            w = np.select([states == TrackingState.Tracked, states == TrackingState.Inferred],
                          [1.0, o.inferred_weight], 0.0)
        else:
            w = (states > 0).astype(np.float64)
        w = np.where(present, w, 0.0)
        T_world = np.stack([v.T_world_from_sensor for v in views])
        sensor_pos = T_world[:, :3, 3]
        if o.weight_distance:
            dist = np.linalg.norm(joints - sensor_pos[:, None, None, :], axis=-1)
            w = w / (1.0 + (np.nan_to_num(dist) / o.distance_ref_m) ** 2) ** 2
        if o.weight_angle or o.leftright:
            centre = np.stack([g.centre for g in groups])  # (G, 3)
            to_sensor = planar(sensor_pos[:, None, :] - centre[None], up)
            to_sensor /= np.linalg.norm(to_sensor, axis=-1, keepdims=True)
            facing = np.stack([self._facing(g, joints[:, k], up) for k, g in enumerate(groups)], 1)
            cos = np.abs(np.nan_to_num(np.einsum("sgk,sgk->sg", to_sensor, facing), nan=1.0))
            factor = np.where(back, o.back_weight, 1.0)
            if o.weight_angle:
                factor = factor * (o.angle_floor + (1.0 - o.angle_floor) * cos)
            w = w * factor[..., None]
        if o.weight_border:
            T_sensor_from_world = invert(T_world)
            w = w * border_weight(joints, T_sensor_from_world,
                                  [self._intrinsics(v.name) for v in views], o.border_px)
        agree = np.ones_like(w)
        if o.weight_prediction and o.filter:
            err = np.linalg.norm(joints - predicted[None], axis=-1)
            agree = np.where(np.isfinite(err),
                             np.exp(-0.5 * (err / o.prediction_sigma_m) ** 2) + PREDICTION_FLOOR, 1.0)
        return np.where(present, w, 0.0), agree

    def _facing(self, group, joints: np.ndarray, up: np.ndarray) -> np.ndarray:
        """(S, 3) facing of one person as each sensor should weigh it: the tracked facing if known,
        else each sensor's own torso normal."""
        known = self.leftright.facing(group.id) if self.options.leftright else None
        if known is not None:
            return np.broadcast_to(known, (len(joints), 3))
        return planar(facing_direction(joints), up)
