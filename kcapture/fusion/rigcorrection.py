"""Online rig correction: each sensor's pose error estimated from the skeletons and undone before fusion.

A rig a few centimetres off makes every sensor's world-mapped skeleton disagree with the others by
that much. `RigCorrected` wraps any fuser: it maps each non-main sensor's views by a correction
`T_world_from_world_seen` (4, 4) before fusing them, and refits that correction every few ticks
from a sliding window of point pairs: the sensor's uncorrected world-mapped points against the same
person's points as the main sensor saw them (the main sensor fixes the world), or as fused where the
main sensor did not track them. The points are label-free (`invariant_points` of the boardless
extrinsics: the midline joints and the midpoints of the left/right pairs), so a sensor seeing the
person from behind, whose labels the tracker mirrors, needs no label correction. The fit is a
robust, regularised rigid fit (`regularised_fit`) over pairs forgotten exponentially.

A correction is bounded (`max_angle_deg`, `max_shift_m`): beyond, it is clamped and a warning names
the sensor, because the rig then needs recalibrating rather than correcting.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field
from typing import Final

import numpy as np
from scipy.spatial.transform import Rotation

from kcapture.calibration.skeleton_extrinsics import invariant_points
from kcapture.formats.fused import FusedFrame
from kcapture.formats.rig import Rig
from kcapture.fusion import SensorView
from kcapture.skeleton import TrackingState
from kcapture.transforms import apply, make_transform

log = logging.getLogger(__name__)

WINDOW_TAUS: Final = 3.0  # pairs older than 3 time constants weigh under 5 %: dropped
WARN_EVERY_S: Final = 30.0  # a sensor's "moved" warning at most this often (every restart is counted)
GAUSS_NEWTON_STEPS: Final = 2  # corrections are a few degrees: two steps converge


@dataclass(frozen=True)
class RigCorrectionOptions:
    """window_s: the time constant of the pairs' exponential forgetting; update_every: ticks between
    refits; min_pairs: label-free point pairs in the window before a sensor is corrected; inlier_m:
    the Huber scale of a pair's residual; match_m: the largest distance between a view's body and a
    fused body of the same person (their centres); max_angle_deg, max_shift_m: the bound of a
    correction (beyond: clamped, and a warning); prior_spread_m: the prior that holds a rotation the
    points do not determine (a spread of points smaller than this lets the prior win); recent_s: the
    pairs that tell whether a sensor has just moved, by more than moved_m where the people are (then
    the correction restarts from them); the bound's shift is the sensor's own displacement."""

    window_s: float = 4.0
    update_every: int = 10
    min_pairs: int = 120
    inlier_m: float = 0.08
    match_m: float = 0.5
    max_angle_deg: float = 5.0
    max_shift_m: float = 0.2
    prior_spread_m: float = 0.1
    recent_s: float = 1.0
    moved_m: float = 0.05


@dataclass
class SensorCorrection:
    """One sensor's current correction: T (4, 4) world from the world the sensor's rig pose implies;
    angle_deg and shift_m its size; pairs used in the last fit; clamped when the fit exceeded the bound."""

    T: np.ndarray = field(default_factory=lambda: np.eye(4))
    angle_deg: float = 0.0
    shift_m: float = 0.0
    pairs: int = 0
    updates: int = 0
    restarts: int = 0
    clamped: bool = False


def correction_size(T: np.ndarray, at: np.ndarray | None = None) -> tuple[float, float]:
    """(angle in degrees, shift in metres of the point `at` (3,), default the world origin) of a
    rigid correction (4, 4). At the sensor's own position the shift is the sensor's displacement."""
    at = np.zeros(3) if at is None else np.asarray(at, float)
    return (float(np.degrees(Rotation.from_matrix(T[:3, :3]).magnitude())),
            float(np.linalg.norm(apply(T, at) - at)))


def clamp_correction(T: np.ndarray, max_angle_deg: float, max_shift_m: float,
                     at: np.ndarray | None = None) -> tuple[np.ndarray, bool]:
    """T with its rotation angle and its shift of the point `at` (the sensor) scaled down to the
    bound; whether it had to be."""
    at = np.zeros(3) if at is None else np.asarray(at, float)
    rotvec = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    angle = np.degrees(np.linalg.norm(rotvec))
    clamped = angle > max_angle_deg
    if clamped:
        rotvec = rotvec * (max_angle_deg / angle)
    R = Rotation.from_rotvec(rotvec).as_matrix()
    shift = apply(T, at) - at
    if np.linalg.norm(shift) > max_shift_m:
        shift, clamped = shift * (max_shift_m / np.linalg.norm(shift)), True
    return make_transform(R, at + shift - R @ at), clamped


def regularised_fit(src: np.ndarray, dst: np.ndarray, weights: np.ndarray, T_start: np.ndarray,
                    options: RigCorrectionOptions) -> np.ndarray:
    """The correction T (4, 4) with T src ~ dst: Gauss-Newton from T_start on Huber-weighted pairs
    (scale inlier_m), rotations about the points' centroid, and a prior that holds the rotation at
    none with the weight of a spread of `prior_spread_m` over the window. A person standing still
    gives points on a vertical line, which leave the rotation about that line undetermined: the
    prior keeps it near zero there instead of letting the noise turn the sensor by degrees."""
    T = T_start.copy()
    for _ in range(GAUSS_NEWTON_STEPS):
        p = apply(T, src)
        r = dst - p
        d = np.linalg.norm(r, axis=1)
        w = weights * np.minimum(1.0, options.inlier_m / np.maximum(d, 1e-12))  # Huber
        W = w.sum()
        centre = w @ p / W
        q = p - centre
        # Normal equations of p + omega x q + tau = dst: with q about the weighted centroid the
        # rotation and translation blocks decouple (sum w [q]x = 0).
        A_rot = (w @ np.sum(q * q, axis=1)) * np.eye(3) - (q * w[:, None]).T @ q
        b_rot = w @ np.cross(q, r)
        prior = W * options.prior_spread_m ** 2
        rot_now = Rotation.from_matrix(T[:3, :3]).as_rotvec()  # the prior is on the whole correction
        omega = np.linalg.solve(A_rot + prior * np.eye(3), b_rot - prior * rot_now)
        tau = w @ r / W
        R = Rotation.from_rotvec(omega).as_matrix()
        T = make_transform(R, centre - R @ centre + tau) @ T
    return T


def _centres(points: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """(B, 3) mean of each body's usable label-free points (NaN where none)."""
    w = ok[..., None].astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.nansum(np.where(ok[..., None], points, 0.0), axis=1) / w.sum(axis=1)


class RigCorrected:
    """A fuser (`kcapture.fusion.Fuser`) that corrects each non-main sensor's pose before fusing."""

    def __init__(self, fuser, rig: Rig, options: RigCorrectionOptions | None = None):
        self.fuser = fuser
        self.options = options or RigCorrectionOptions()
        self.main = rig.world if rig.world in rig.sensors else next(iter(rig.sensors))
        self.corrections = {name: SensorCorrection() for name in rig.sensors if name != self.main}
        self._position = {name: s.T_world_from_sensor[:3, 3] for name, s in rig.sensors.items()}
        self._pairs: dict[str, deque] = {name: deque() for name in self.corrections}
        self._ticks = 0
        self.history: list[tuple[float, str, np.ndarray]] = []  # (world time, sensor, T) of every refit
        self._warned: dict[str, float] = {}  # sensor -> world time of its last "moved" warning
        self._t = 0.0

    def step(self, frame: int, t: float, views: list[SensorView]) -> FusedFrame:
        corrected = [self._corrected(v) for v in views]
        fused = self.fuser.step(frame, t, corrected)
        self._observe(t, views, fused)
        self._ticks += 1
        if self._ticks % self.options.update_every == 0:
            self._refit(t)
        return fused

    def _corrected(self, view: SensorView) -> SensorView:
        c = self.corrections.get(view.name)
        if c is None or c.updates == 0:
            return view
        return SensorView(view.sensor_id, view.name, view.t, view.tracking_ids, apply(c.T, view.joints),
                          view.states, c.T @ view.T_world_from_sensor)

    def _observe(self, t: float, views: list[SensorView], fused: FusedFrame) -> None:
        """Pairs of this tick: each non-main view body's raw label-free points against the main
        sensor's (or else the fused) points of the fused person it is matched to. The points are
        means of joints, so a view's corrected points are its raw points under its correction."""
        if not fused.bodies:
            return
        f_joints = np.array([b.joints for b in fused.bodies])
        f_tracked = np.array([b.state for b in fused.bodies]) == TrackingState.Tracked
        f_points, f_ok = invariant_points(f_joints, f_tracked)[:2]
        f_centres = _centres(f_points, f_ok)
        main_points = np.full_like(f_points, np.nan)
        main_ok = np.zeros_like(f_ok)
        matched = {}
        for view in views:
            if len(view.tracking_ids) == 0:
                continue
            points, ok = invariant_points(view.joints, view.states == TrackingState.Tracked)[:2]
            c = self.corrections.get(view.name)
            corrected = apply(c.T, points) if c is not None and c.updates else points
            person = self._match(_centres(corrected, ok), f_centres)
            if view.name == self.main:
                for b, p in enumerate(person):
                    if p >= 0:
                        main_points[p], main_ok[p] = corrected[b], ok[b]
            elif c is not None:
                matched[view.name] = ((points, ok), person)
        target = np.where(main_ok[..., None], main_points, f_points)
        target_ok = main_ok | f_ok
        for name, ((points, ok), person) in matched.items():
            for b, p in enumerate(person):
                if p < 0:
                    continue
                use = ok[b] & target_ok[p]
                if use.any():
                    self._pairs[name].append((t, points[b][use], target[p][use]))

    def _match(self, centres: np.ndarray, fused_centres: np.ndarray) -> np.ndarray:
        """(B,) index of the fused body nearest each body's centre within match_m, else -1."""
        d = np.linalg.norm(centres[:, None] - fused_centres[None], axis=-1)
        d = np.where(np.isfinite(d), d, np.inf)
        nearest = np.argmin(d, axis=1)
        return np.where(d[np.arange(len(d)), nearest] <= self.options.match_m, nearest, -1)

    def _refit(self, t: float) -> None:
        o = self.options
        self._t = t
        for name, pairs in self._pairs.items():
            while pairs and pairs[0][0] < t - WINDOW_TAUS * o.window_s:
                pairs.popleft()
            n = sum(len(p[1]) for p in pairs)
            if n < o.min_pairs:
                continue
            src = np.concatenate([p[1] for p in pairs])
            dst = np.concatenate([p[2] for p in pairs])
            age = t - np.concatenate([np.full(len(p[1]), p[0]) for p in pairs])
            c = self.corrections[name]
            if c.updates and self._moved(name, src, dst, age, c.T):
                while pairs and pairs[0][0] < t - o.recent_s:
                    pairs.popleft()
                keep = age <= o.recent_s
                src, dst, age = src[keep], dst[keep], age[keep]
            at = self._position[name]
            T, clamped = clamp_correction(regularised_fit(src, dst, np.exp(-age / o.window_s), c.T, o),
                                          o.max_angle_deg, o.max_shift_m, at)
            if clamped and not c.clamped:
                angle, shift = correction_size(T, at)
                log.warning("%s: its skeletons disagree with the rig by more than %.0f deg / %.0f mm; "
                            "the rig needs recalibrating (correction clamped at %.1f deg, %.0f mm)", name,
                            o.max_angle_deg, o.max_shift_m * 1e3, angle, shift * 1e3)
            c.T, c.clamped, c.pairs, c.updates = T, clamped, n, c.updates + 1
            c.angle_deg, c.shift_m = correction_size(T, at)
            self.history.append((t, name, T))

    def _moved(self, name: str, src, dst, age, T) -> bool:
        """Whether the sensor seems to have moved within the last `recent_s`: a fit of its recent
        pairs alone puts the people more than `moved_m` away from where the current correction does.
        Then the older pairs are dropped and the correction restarts from the recent ones."""
        o = self.options
        recent = age <= o.recent_s
        if recent.sum() < o.min_pairs:
            return False
        T_recent = regularised_fit(src[recent], dst[recent], np.ones(int(recent.sum())), T, o)
        people = src[recent].mean(axis=0)
        moved = float(np.linalg.norm(apply(T_recent, people) - apply(T, people)))
        if moved <= o.moved_m:
            return False
        c = self.corrections[name]
        c.restarts += 1
        if self._t - self._warned.get(name, -np.inf) >= WARN_EVERY_S:
            self._warned[name] = self._t
            log.warning("%s: its skeletons moved by about %.0f mm against the others in the last %.1f s: "
                        "the sensor seems to have moved; its correction restarts (%d so far)", name,
                        moved * 1e3, o.recent_s, c.restarts)
        return True

    def report(self) -> str:
        """One line per corrected sensor."""
        return "\n".join(
            f"  {name}: rig correction {c.angle_deg:.2f} deg, {c.shift_m * 1e3:.0f} mm "
            f"({c.pairs} point pairs{f', {c.restarts} restarts' if c.restarts else ''}"
            f"{', CLAMPED: recalibrate' if c.clamped else ''})"
            for name, c in self.corrections.items())
