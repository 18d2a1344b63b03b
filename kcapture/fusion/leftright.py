"""Left/right correction: which sensors see a person from behind (and so report the skeleton with
left and right swapped), decided per person and sensor, across all sensors.

The Kinect tracker assumes the person faces it, so a skeleton seen from behind comes with the
labels swapped, and its torso normal (`skeleton.facing_direction`, from shoulders and hips) then
points back at the sensor: one sensor alone cannot tell. kcapture keeps one facing direction and
yaw rate per person in the floor plane, predicted forward each tick and updated from the sensors'
torso normals (Tracked shoulder and hip pairs count fully, pairs with an Inferred joint little),
their signs resolved by continuity, and from the one label-free cue, the feet (each foot joint lies
ahead of its ankle, whatever the labels). Sensor n is then a back view when its raw normal points
against the facing (label test, decided when |cos| > hysteresis); when its normal is unusable or
ambiguous (side-on, occluded torso) the geometry decides by its sign (the facing against the
direction to the sensor), since the tracker itself swaps its labels the moment the person turns
past side-on; only without a facing the last decision stands. The feet also set a new
person's facing and flip it when it persistently points backwards; a new person without usable
feet is taken as facing the sensor that tracks most of its joints.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from kcapture.fusion.arrays import finite_points, squared_norm
from kcapture.fusion.association import planar
from kcapture.fusion.people import PersonTable
from kcapture.skeleton import MIRROR_INDEX, Joint, TrackingState

HYSTERESIS: Final = 0.3  # |cos| under which the label test is ambiguous and the geometry decides
FACING_GAIN: Final = 0.5  # weight of this tick's normals in the facing update
YAW_RATE_GAIN: Final = 0.3  # weight of this tick's turn in the yaw-rate estimate
MAX_YAW_RATE: Final = 6.0  # rad/s, a fast pirouette
FEET_MIN_M: Final = 0.04  # mean foot-ahead-of-ankle length (floor plane) that counts as a cue
FEET_FLIP_SCORE: Final = 4.0  # accumulated disagreement with the feet that flips the facing
FEET_DECAY: Final = 0.9
FEET_WEIGHT: Final = 0.5  # weight of each foot's forward direction in the facing update
INFERRED_PAIR_WEIGHT: Final = 0.2  # a shoulder or hip pair with an Inferred joint, in the normal
YAW_RATE_DECAY: Final = 0.8  # per tick without any facing measurement


MIN_NORM: Final = 1e-9  # a shorter vector has no direction
_TORSO: Final = [Joint.ShoulderLeft, Joint.ShoulderRight, Joint.HipLeft, Joint.HipRight]
_FEET_JOINTS: Final = [Joint.AnkleLeft, Joint.FootLeft, Joint.AnkleRight, Joint.FootRight]
_PAIR_WEIGHT: Final = np.zeros(256)  # by the lower state of a pair: Tracked 1, Inferred a little
_PAIR_WEIGHT[TrackingState.Tracked], _PAIR_WEIGHT[TrackingState.Inferred] = 1.0, INFERRED_PAIR_WEIGHT


def _skew(u: np.ndarray) -> np.ndarray:
    """(3, 3) K with a @ K = a x u for row vectors a (..., 3)."""
    return np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.sqrt(squared_norm(v))[..., None]
    return np.divide(v, n, out=np.full(v.shape, np.nan), where=n > MIN_NORM)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot products over the last axis (..., 3) x (..., 3) -> (...), broadcasting."""
    return (a * b).sum(-1)


def torso_normals(joints: np.ndarray, states: np.ndarray, up: np.ndarray):
    """Torso normal per body as labelled, in the floor plane, and its weight.

    The left-to-right axes of the shoulders and of the hips (weight 1 for a pair both Tracked,
    INFERRED_PAIR_WEIGHT for one with an Inferred joint, 0 for a missing one), averaged and crossed
    with up, the convention of `skeleton.facing_direction`. joints (..., 25, 3), states (..., 25) ->
    normals (..., 3) unit, NaN without a usable pair; weight (...) in [0, 2]."""
    torso = joints[..., _TORSO, :]  # (..., 4, 3)
    lateral = torso[..., 0::2, :] - torso[..., 1::2, :]  # (..., 2, 3) shoulders, hips
    st = states[..., _TORSO]
    w = _PAIR_WEIGHT[np.minimum(st[..., 0::2], st[..., 1::2])]  # (..., 2)
    finite = finite_points(lateral)
    w = np.where(finite, w, 0.0)
    total = w.sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = (np.where(finite[..., None], lateral, 0.0) * w[..., None]).sum(-2) / total[..., None]
    return _unit(mean @ _skew(up)), total  # mean x up lies in the floor plane


def feet_direction(joints: np.ndarray, states: np.ndarray, up: np.ndarray):
    """Label-free forward cue: sum over sensors of (foot - ankle), both sides, floor plane.

    joints (S, ..., 25, 3), states (S, ..., 25) -> the mean per contributing foot (..., 3) m, NaN
    if none, and the number of feet that contributed (...)."""
    feet = joints[..., _FEET_JOINTS, :]
    step = feet[..., 1::2, :] - feet[..., 0::2, :]  # (S, ..., 2, 3) foot - ankle, left and right
    st = states[..., _FEET_JOINTS]
    ok = (np.minimum(st[..., 0::2], st[..., 1::2]) == TrackingState.Tracked) & finite_points(step)
    total = planar(np.where(ok[..., None], step, 0.0).sum((0, -2)), up)
    n = ok.sum((0, -1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where((n > 0)[..., None], total / np.maximum(n, 1)[..., None], np.nan), n


class LeftRight:
    """Per-person facing and per-sensor front/back decision; `correct` swaps back views, of one
    person, `correct_many` of all the people of a tick at once."""

    def __init__(self, hysteresis: float = HYSTERESIS, use_feet: bool = True):
        self.hysteresis = hysteresis
        self.use_feet = use_feet
        # back: per sensor column (see _columns), 1 seen from behind, 0 from the front, NaN unknown
        self.table = PersonTable(facing=((3,), np.nan), t=((), np.nan), yaw_rate=((), 0.0),
                                 feet_score=((), 0.0), back=((0,), np.nan))
        self._column: dict[int, int] = {}
        self._last_columns: tuple = ((), np.zeros(0, np.int64))

    def facing(self, person: int) -> np.ndarray | None:
        """The person's facing direction (3,) in the floor plane, or None if unknown."""
        r = self.table.row(person)
        return None if r is None else self.table.facing[r].copy()

    def facings(self, people) -> np.ndarray:
        """Facing directions (G, 3) of people (G ids), NaN rows for the unknown."""
        rows = self.table.find(people)
        return np.where((rows >= 0)[:, None], self.table.facing[np.maximum(rows, 0)], np.nan)

    def forget(self, keep: set[int]) -> None:
        """Drop the people not in `keep`."""
        self.table.forget(keep)

    def correct(self, person: int, t: float, sensor_ids: list[int], sensor_pos: np.ndarray,
                joints: np.ndarray, states: np.ndarray, up: np.ndarray):
        """Swap the labels of the sensors that see `person` from behind at world time t (s).

        sensor_pos (S, 3) world; joints (S, 25, 3) world metres, NaN rows for sensors that do not
        see the person; states (S, 25). Returns joints, states (swapped copies) and back (S,) bool.
        """
        j, s, back = self.correct_many([person], t, sensor_ids, sensor_pos, joints[:, None],
                                       states[:, None], up)
        return j[:, 0], s[:, 0], back[:, 0]

    def _columns(self, sensor_ids: list[int]) -> np.ndarray:
        """Column of each sensor id in the `back` table, adding columns for new sensors."""
        key = tuple(sensor_ids)
        if key == self._last_columns[0]:
            return self._last_columns[1]
        for sid in sensor_ids:
            if sid not in self._column:
                self._column[sid] = len(self._column)
        if self.table.back.shape[1] < len(self._column):
            self.table.widen("back", (len(self._column),))
        self._last_columns = (key, np.array([self._column[sid] for sid in sensor_ids], np.int64))
        return self._last_columns[1]

    def correct_many(self, people, t: float, sensor_ids: list[int], sensor_pos: np.ndarray,
                     joints: np.ndarray, states: np.ndarray, up: np.ndarray,
                     present: np.ndarray | None = None):
        """`correct` for G people (ids) at once: joints (S, G, 25, 3), states (S, G, 25), present
        (S, G, 25) the joints with a position if known -> joints, states (swapped copies, or the
        inputs when no view is swapped) and back (S, G) bool."""
        S, G = joints.shape[:2]
        cols = self._columns(sensor_ids)
        tab = self.table
        if present is None:
            present = np.isfinite(joints).all(-1)
        seen = present.any(-1)  # (S, G)
        normals, weight = torso_normals(joints, states, up)  # (S, G, 3), (S, G)
        if self.use_feet:  # (a sensor that does not see a person has no joint positions for them)
            feet, n_feet = feet_direction(joints, states, up)
            feet_ok = (feet * feet).sum(-1) > FEET_MIN_M**2  # False where NaN (no foot)
        else:
            feet, n_feet, feet_ok = np.full((G, 3), np.nan), np.zeros(G, np.int64), np.zeros(G, bool)
        feet_unit = np.where(feet_ok[:, None], _unit(feet), np.nan)
        found = tab.find(people)
        old = found >= 0
        facing = tab.facing[np.maximum(found, 0)]
        if old.all():
            active, rows = old, found
        else:
            new_facing = self._new_facing(normals, states, feet_unit)  # NaN where no usable normal
            facing[~old] = new_facing[~old]
            active = old | np.isfinite(new_facing).all(-1)
            rows = np.full(G, -1, np.int64)
            rows[active] = tab.rows([p for p, a in zip(people, active) if a])
        if old.any():
            r = rows[old]
            facing[old], tab.yaw_rate[r] = _update_facing(
                facing[old], t - tab.t[r], tab.yaw_rate[r], normals[:, old], weight[:, old],
                feet_unit[old], np.minimum(n_feet[old], 2) * FEET_WEIGHT, up)
        a_rows = rows[active]
        tab.t[a_rows] = t
        dots = _dot(normals, facing[None])  # (S, G)
        n_pts = present.sum((0, 2))
        centre = np.where(present[..., None], joints, 0.0).sum((0, 2)) / np.maximum(n_pts, 1)[:, None]
        geo = _dot(_unit(planar(sensor_pos[:, None] - centre[None], up)), facing[None])  # (S, G)
        h = self.hysteresis
        decided = tab.back[a_rows][:, cols]  # (A, S), NaN unknown
        last = np.full((S, G), np.nan)
        last[:, active] = decided.T
        fallback = np.where(np.isnan(last), geo < 0, last > 0.5)
        back = np.where(np.abs(dots) > h, dots < 0, np.where(np.isfinite(geo), geo < 0, fallback))
        back &= seen & active[None]
        tab.back[a_rows[:, None], cols[None]] = np.where(seen[:, active].T, back[:, active].T, decided)
        # the feet flip a facing that persistently points backwards
        facing = facing[active]
        if feet_ok.any():
            agree = _dot(facing, np.where(feet_ok[:, None], feet_unit, 0.0)[active])
            score = np.where(feet_ok[active], FEET_DECAY * tab.feet_score[a_rows] - agree,
                             tab.feet_score[a_rows])
            flip = score > FEET_FLIP_SCORE
            facing = np.where(flip[:, None], -facing, facing)
            tab.back[a_rows[flip]] = 1.0 - tab.back[a_rows[flip]]  # NaN (unknown) stays NaN
            tab.feet_score[a_rows] = np.where(flip, 0.0, score)
        tab.facing[a_rows] = facing
        if back.any():
            joints, states = joints.copy(), states.copy()
            joints[back] = joints[back][:, MIRROR_INDEX]
            states[back] = states[back][:, MIRROR_INDEX]
        return joints, states, back

    @staticmethod
    def _new_facing(normals: np.ndarray, states: np.ndarray, feet_unit: np.ndarray) -> np.ndarray:
        """A new person's facing (G, 3): the normals (S, G, 3) sign-resolved against the feet
        (G, 3) unit, NaN where unusable, or else against the sensor that tracks most joints; NaN
        where no sensor has a usable normal."""
        ok = np.isfinite(normals).all(-1)  # (S, G)
        tracked = np.where(ok, (states == TrackingState.Tracked).sum(-1), -1)
        best = normals[np.argmax(tracked, axis=0), np.arange(normals.shape[1])]  # (G, 3)
        ref = np.where(np.isfinite(feet_unit).all(-1)[:, None], feet_unit, best)
        signs = np.where(_dot(normals, ref[None]) >= 0, 1.0, -1.0)
        facing = _unit(np.where(ok[..., None], normals * signs[..., None], 0.0).sum(0))
        facing = np.where(np.isfinite(facing).all(-1)[:, None], facing, ref)
        return np.where(ok.any(0)[:, None], facing, np.nan)


def _update_facing(facing: np.ndarray, dt: np.ndarray, yaw_rate: np.ndarray, normals: np.ndarray,
                   weight: np.ndarray, feet: np.ndarray, feet_weight: np.ndarray, up: np.ndarray):
    """Predict G facings (G, 3) with their yaw rates (G,) over dt (G,) s, then blend in the
    sign-resolved normals (S, G, 3) of weight (S, G) and the feet's forward direction (G, 3) unit
    (NaN where none) of weight (G,). Returns the new facings (G, 3) and yaw rates (G,)."""
    dt = np.maximum(dt, 0.0)
    predicted = _rotate(facing, up, yaw_rate * dt)
    ok = np.isfinite(normals).all(-1) & (weight > 0)
    signs = np.where(_dot(normals, predicted[None]) >= 0, 1.0, -1.0)
    total = np.where(ok[..., None], normals * (signs * weight)[..., None], 0.0).sum(0)
    has_feet = np.isfinite(feet).all(-1)[:, None]
    total = total + np.where(has_feet, feet_weight[:, None] * np.where(has_feet, feet, 0.0), 0.0)
    measured = _unit(total)
    has = np.isfinite(measured).all(-1)
    new = _unit((1 - FACING_GAIN) * predicted + FACING_GAIN * np.where(has[:, None], measured, 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        turn = np.arctan2(_dot(facing, new @ _skew(up)), _dot(facing, new)) / dt  # (f x n) . up
    rate = np.clip((1 - YAW_RATE_GAIN) * yaw_rate + YAW_RATE_GAIN * turn, -MAX_YAW_RATE, MAX_YAW_RATE)
    rate = np.where(dt > 0, rate, yaw_rate)
    return (np.where(has[:, None], new, predicted),
            np.where(has, rate, yaw_rate * YAW_RATE_DECAY))


def _rotate(v: np.ndarray, up: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """v (..., 3) turned by angle (...) rad about the unit axis up (3,) (Rodrigues)."""
    c, s = np.cos(angle)[..., None], np.sin(angle)[..., None]
    return v * c - (v @ _skew(up)) * s + up * (v @ up)[..., None] * (1 - c)  # up x v = -(v x up)
