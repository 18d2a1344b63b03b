"""Left/right correction: which sensors see a person from behind (and so report the skeleton with
left and right swapped), decided per person and sensor, with hysteresis, across all sensors.

The Kinect tracker assumes the person faces it, so a skeleton seen from behind comes with the
labels swapped, and its torso normal (`skeleton.facing_direction`, from shoulders and hips) then
points back at the sensor: one sensor alone cannot tell. kcapture keeps one facing direction and
yaw rate per person in the floor plane, predicted forward each tick and updated from the sensors'
torso normals (Tracked shoulder and hip pairs count fully, pairs with an Inferred joint little),
their signs resolved by continuity, and from the one label-free cue, the feet (each foot joint lies
ahead of its ankle, whatever the labels). Sensor n is then a back view when its raw normal points
against the facing (label test, decided when |cos| > hysteresis); when its normal is unusable or
ambiguous (side-on, occluded torso) the geometry decides (the facing against the direction to the
sensor, when |cos| > hysteresis); otherwise the last decision stands. The feet also set a new
person's facing and flip it when it persistently points backwards; a new person without usable
feet is taken as facing the sensor that tracks most of its joints.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final

import numpy as np

from kcapture.fusion.association import planar
from kcapture.skeleton import MIRROR_INDEX, Joint, TrackingState

HYSTERESIS: Final = 0.3  # |cos| under which a test is ambiguous: label test, then geometry, then last
FACING_GAIN: Final = 0.5  # weight of this tick's normals in the facing update
YAW_RATE_GAIN: Final = 0.3  # weight of this tick's turn in the yaw-rate estimate
MAX_YAW_RATE: Final = 6.0  # rad/s, a fast pirouette
FEET_MIN_M: Final = 0.04  # mean foot-ahead-of-ankle length (floor plane) that counts as a cue
FEET_FLIP_SCORE: Final = 4.0  # accumulated disagreement with the feet that flips the facing
FEET_DECAY: Final = 0.9
FEET_WEIGHT: Final = 0.5  # weight of each foot's forward direction in the facing update
INFERRED_PAIR_WEIGHT: Final = 0.2  # a shoulder or hip pair with an Inferred joint, in the normal
YAW_RATE_DECAY: Final = 0.8  # per tick without any facing measurement
_FEET: Final = ((Joint.AnkleLeft, Joint.FootLeft), (Joint.AnkleRight, Joint.FootRight))


@dataclass(eq=False)
class _Person:
    facing: np.ndarray  # (3,) unit, floor plane
    t: float
    yaw_rate: float = 0.0  # rad/s about up
    back: dict[int, bool] = field(default_factory=dict)  # sensor id -> seen from behind
    feet_score: float = 0.0


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 1e-9, v / n, np.nan)


def torso_normals(joints: np.ndarray, states: np.ndarray, up: np.ndarray):
    """Torso normal per sensor as labelled, in the floor plane, and its weight.

    The left-to-right axes of the shoulders and of the hips (weight 1 for a pair both Tracked,
    INFERRED_PAIR_WEIGHT for one with an Inferred joint, 0 for a missing one), averaged and crossed
    with up, the convention of `skeleton.facing_direction`. joints (S, 25, 3), states (S, 25) ->
    normals (S, 3) unit, NaN without a usable pair; weight (S,) in [0, 2]."""
    pairs = ((Joint.ShoulderLeft, Joint.ShoulderRight), (Joint.HipLeft, Joint.HipRight))
    lateral = np.stack([joints[:, a] - joints[:, b] for a, b in pairs])  # (2, S, 3)
    st = np.stack([np.minimum(states[:, a], states[:, b]) for a, b in pairs])  # (2, S)
    w = np.select([st == TrackingState.Tracked, st == TrackingState.Inferred],
                  [1.0, INFERRED_PAIR_WEIGHT], 0.0)
    w = np.where(np.isfinite(lateral).all(-1), w, 0.0)
    total = w.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(w[..., None] > 0, lateral * w[..., None], 0.0).sum(0) / total[:, None]
    return _unit(planar(np.cross(mean, up), up)), total


def feet_direction(joints: np.ndarray, states: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Label-free forward cue: sum over sensors of (foot - ankle), both sides, floor plane.

    joints (S, 25, 3), states (S, 25) -> the mean per contributing foot (3,) m, NaN if none, and the
    number of feet that contributed."""
    total, n = np.zeros(3), 0
    for ankle, foot in _FEET:
        ok = (states[:, ankle] == TrackingState.Tracked) & (states[:, foot] == TrackingState.Tracked)
        if ok.any():
            total += planar(joints[ok, foot] - joints[ok, ankle], up).sum(0)
            n += int(ok.sum())
    return (total / n if n else np.full(3, np.nan)), n


class LeftRight:
    """Per-person facing and per-sensor front/back decision; `correct` swaps back views."""

    def __init__(self, hysteresis: float = HYSTERESIS, use_feet: bool = True):
        self.hysteresis = hysteresis
        self.use_feet = use_feet
        self._people: dict[int, _Person] = {}

    def facing(self, person: int) -> np.ndarray | None:
        """The person's facing direction (3,) in the floor plane, or None if unknown."""
        p = self._people.get(person)
        return None if p is None else p.facing

    def forget(self, keep: set[int]) -> None:
        """Drop the people not in `keep`."""
        self._people = {k: p for k, p in self._people.items() if k in keep}

    def correct(self, person: int, t: float, sensor_ids: list[int], sensor_pos: np.ndarray,
                joints: np.ndarray, states: np.ndarray, up: np.ndarray):
        """Swap the labels of the sensors that see `person` from behind at world time t (s).

        sensor_pos (S, 3) world; joints (S, 25, 3) world metres, NaN rows for sensors that do not
        see the person; states (S, 25). Returns joints, states (swapped copies) and back (S,) bool.
        """
        S = len(sensor_ids)
        seen = np.isfinite(joints).all(-1).any(-1)
        normals, weight = torso_normals(joints, states, up)
        feet, n_feet = (feet_direction(joints[seen], states[seen], up) if self.use_feet
                        else (np.full(3, np.nan), 0))
        feet_ok = bool(np.linalg.norm(feet) > FEET_MIN_M) if n_feet else False
        feet_unit = _unit(feet) if feet_ok else None
        p = self._people.get(person)
        if p is None:
            p = self._new_person(normals, states, feet if feet_ok else None, t)
            if p is None:
                return joints, states, np.zeros(S, bool)
            self._people[person] = p
        else:
            self._update_facing(p, t, normals, weight, feet_unit, min(n_feet, 2) * FEET_WEIGHT, up)
        dots = normals @ p.facing
        centre = np.nanmean(joints[seen], axis=(0, 1)) if seen.any() else np.zeros(3)
        geo = _unit(planar(sensor_pos - centre, up)) @ p.facing
        h = self.hysteresis
        last = np.array([p.back.get(sid, np.nan) for sid in sensor_ids], np.float64)
        with np.errstate(invalid="ignore"):
            fallback = np.where(np.isnan(last), geo < 0, last > 0.5)
            back = np.where(np.abs(dots) > h, dots < 0, np.where(np.abs(geo) > h, geo < 0, fallback))
        back &= seen
        p.back.update({sid: bool(b) for sid, b, ok in zip(sensor_ids, back, seen) if ok})
        if feet_unit is not None:
            agree = float(p.facing @ feet_unit)
            p.feet_score = FEET_DECAY * p.feet_score - agree
            if p.feet_score > FEET_FLIP_SCORE:
                p.facing = -p.facing
                p.back = {sid: not b for sid, b in p.back.items()}
                p.feet_score = 0.0
        joints = np.where(back[:, None, None], joints[:, MIRROR_INDEX], joints)
        states = np.where(back[:, None], states[:, MIRROR_INDEX], states)
        return joints, states, back

    @staticmethod
    def _update_facing(p: _Person, t: float, normals: np.ndarray, weight: np.ndarray,
                       feet: np.ndarray | None, feet_weight: float, up: np.ndarray) -> None:
        """Predict the facing with the yaw rate, then blend in the sign-resolved normals and the
        feet's forward direction."""
        dt = max(t - p.t, 0.0)
        predicted = _rotate(p.facing, up, p.yaw_rate * dt)
        p.t = t
        ok = np.isfinite(normals).all(-1) & (weight > 0)
        signs = np.where(normals[ok] @ predicted >= 0, 1.0, -1.0)
        total = (normals[ok] * (signs * weight[ok])[:, None]).sum(0)
        if feet is not None:
            total = total + feet_weight * feet
        measured = _unit(total)
        if not np.isfinite(measured).all():
            p.facing = predicted
            p.yaw_rate *= YAW_RATE_DECAY
            return
        new = _unit((1 - FACING_GAIN) * predicted + FACING_GAIN * measured)
        if dt > 0:
            turn = float(np.arctan2(np.cross(p.facing, new) @ up, p.facing @ new)) / dt
            p.yaw_rate = float(np.clip((1 - YAW_RATE_GAIN) * p.yaw_rate + YAW_RATE_GAIN * turn,
                                       -MAX_YAW_RATE, MAX_YAW_RATE))
        p.facing = new

    @staticmethod
    def _new_person(normals: np.ndarray, states: np.ndarray, feet: np.ndarray | None,
                    t: float) -> _Person | None:
        ok = np.isfinite(normals).all(-1)
        if not ok.any():
            return None
        if feet is not None:
            ref = _unit(feet)
        else:
            tracked = np.where(ok, (states == TrackingState.Tracked).sum(-1), -1)
            ref = normals[int(np.argmax(tracked))]
        signs = np.where(normals[ok] @ ref >= 0, 1.0, -1.0)
        facing = _unit((normals[ok] * signs[:, None]).sum(0))
        return _Person(facing if np.isfinite(facing).all() else ref, t)


def _rotate(v: np.ndarray, up: np.ndarray, angle: float) -> np.ndarray:
    """v (3,) turned by angle (rad) about the unit axis up (3,) (Rodrigues)."""
    return v * np.cos(angle) + np.cross(up, v) * np.sin(angle) + up * (up @ v) * (1 - np.cos(angle))
