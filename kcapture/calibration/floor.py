"""A level world frame from the floor seen in depth: `calibrate-extrinsics --world floor`.

The floor is the largest plane below the sensors whose normal is near their up direction: RANSAC on the
sensors' static depth clouds, all in one world frame, then a least-squares refit on its inliers. The
floor frame has its origin on the floor under the main sensor, +Y up (out of the floor), +Z along the
main sensor's viewing direction projected on the floor, +X = Y x Z (the main sensor's left): the
Kinect's own axes, levelled. BVH files and robots assume this (floor at y = 0, +Y up).

Points are (N, 3) metres in the world frame; transforms (4, 4) float64. `level_with_floor` is the stage
on a session's clouds, cross-checked with each device's own floor plane where the capture saved it
(`<sensor>/extrinsics/floor_plane.yaml`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

from kcapture.errors import CalibrationError
from kcapture.transforms import invert, make_transform

RANSAC_ITERATIONS: Final = 400
INLIER_M: Final = 0.02          # a floor point within 2 cm of the plane (Kinect depth noise at 4 m)
REFIT_INLIER_M: Final = 0.01    # the least-squares refit uses points within 1 cm
MAX_TILT_DEG: Final = 35.0      # the floor's normal within this of the sensors' mean up (tripods upright)
MIN_HEIGHT_M: Final = 0.3       # every sensor at least this far above the floor
MIN_INLIERS: Final = 500
SAMPLE_POINTS: Final = 30000    # points of the merged clouds that RANSAC sees


@dataclass(frozen=True)
class FloorPlane:
    """The floor in the world frame: unit `normal` (3,) pointing up, `offset` with normal . x = offset
    for floor points x; `inliers` (count), `rms_m` of the refit, sensor heights above it (metres)."""

    normal: np.ndarray
    offset: float
    inliers: int
    rms_m: float
    heights_m: dict[str, float]

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Signed height (N,) of points (N, 3) above the floor, metres."""
        return np.asarray(points) @ self.normal - self.offset


def fit_floor(points_world: np.ndarray, up_hint: np.ndarray, sensor_positions: dict[str, np.ndarray],
              rng: np.random.Generator) -> FloorPlane:
    """RANSAC floor plane of `points_world` (N, 3): the plane with most inliers (within INLIER_M)
    whose normal is within MAX_TILT_DEG of `up_hint` (3,) and below every sensor by MIN_HEIGHT_M.

    Raises CalibrationError naming what is missing when no such plane has MIN_INLIERS points.
    """
    pts = np.asarray(points_world, dtype=np.float64)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) > SAMPLE_POINTS:
        pts = pts[rng.choice(len(pts), SAMPLE_POINTS, replace=False)]
    if len(pts) < MIN_INLIERS:
        raise CalibrationError(f"floor: only {len(pts)} depth points, need {MIN_INLIERS}")
    up = np.asarray(up_hint, dtype=np.float64) / np.linalg.norm(up_hint)
    lowest = min(float(p @ up) for p in sensor_positions.values())
    cos_tilt = np.cos(np.radians(MAX_TILT_DEG))
    best_count, best = 0, None
    for _ in range(RANSAC_ITERATIONS):
        a, b, c = pts[rng.choice(len(pts), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n /= norm
        if n @ up < 0:
            n = -n
        if n @ up < cos_tilt:
            continue
        d = float(n @ a)
        if min(float(p @ n) - d for p in sensor_positions.values()) < MIN_HEIGHT_M:
            continue
        count = int(np.count_nonzero(np.abs(pts @ n - d) < INLIER_M))
        if count > best_count:
            best_count, best = count, (n, d)
    if best is None or best_count < MIN_INLIERS:
        raise CalibrationError(f"floor: no plane within {MAX_TILT_DEG:g} deg of level and "
                               f"{MIN_HEIGHT_M:g} m below the sensors has {MIN_INLIERS} depth points "
                               f"(best {best_count}); is the floor in view? (lowest sensor at {lowest:.2f} m "
                               "along the up direction)")
    n, d = best
    for threshold in (INLIER_M, REFIT_INLIER_M):  # least-squares refits on the inliers
        inl = pts[np.abs(pts @ n - d) < threshold]
        centre = inl.mean(axis=0)
        n_new = np.linalg.svd(inl - centre, full_matrices=False)[2][2]
        n = n_new if n_new @ n > 0 else -n_new
        d = float(n @ centre)
    inl = pts[np.abs(pts @ n - d) < REFIT_INLIER_M]
    rms = float(np.sqrt(np.mean((inl @ n - d) ** 2)))
    heights = {k: float(p @ n - d) for k, p in sensor_positions.items()}
    return FloorPlane(n, d, len(inl), rms, heights)


def T_floor_from_world(floor: FloorPlane, T_world_from_main: np.ndarray) -> np.ndarray:
    """(4, 4) the floor frame from the world frame: origin under the main sensor, +Y = floor normal,
    +Z = the main sensor's +Z (viewing direction) projected on the floor, +X = Y x Z."""
    y = floor.normal
    z = T_world_from_main[:3, 2] - (T_world_from_main[:3, 2] @ y) * y
    if np.linalg.norm(z) < 1e-6:  # looking straight down: its +Y (up in the image) serves
        z = T_world_from_main[:3, 1] - (T_world_from_main[:3, 1] @ y) * y
    z /= np.linalg.norm(z)
    x = np.cross(y, z)
    origin = T_world_from_main[:3, 3] - floor.distance(T_world_from_main[:3, 3][None])[0] * y
    T_world_from_floor = make_transform(np.column_stack([x, y, z]), origin)
    return invert(T_world_from_floor)


def floor_frame(clouds_sensor: dict[str, np.ndarray], T_world_from_sensor: dict[str, np.ndarray],
                main: str, seed: int = 0) -> tuple[np.ndarray, FloorPlane]:
    """(T_floor_from_world (4, 4), the floor plane in the world frame) from the sensors' depth clouds.

    clouds_sensor : name -> (N, 3) Kinect sensor-frame metres; T_world_from_sensor : name -> (4, 4).
    The up hint is the mean of the sensors' +Y (Kinect Y is up on an upright tripod).
    """
    rng = np.random.default_rng(seed)
    names = list(clouds_sensor)
    per = max(1, SAMPLE_POINTS // max(len(names), 1))
    parts = []
    for n in names:
        c = np.asarray(clouds_sensor[n])
        if len(c) > per:
            c = c[rng.choice(len(c), per, replace=False)]
        T = T_world_from_sensor[n]
        parts.append(c @ T[:3, :3].T + T[:3, 3])
    up = np.mean([T_world_from_sensor[n][:3, 1] for n in names], axis=0)
    positions = {n: T_world_from_sensor[n][:3, 3] for n in names}
    plane = fit_floor(np.concatenate(parts), up, positions, rng)
    return T_floor_from_world(plane, T_world_from_sensor[main]), plane


def floor_from_device(plane_sensor: Sequence[float],
                      T_world_from_sensor: np.ndarray) -> tuple[np.ndarray, float]:
    """The device's floor clip plane (a, b, c, d) in Kinect sensor space (a x + b y + c z + d = 0, the
    normal up) as (unit normal (3,), offset) in the world frame, for cross-checking `FloorPlane`."""
    a, b, c, d = (float(v) for v in plane_sensor)
    n_s = np.array([a, b, c])
    scale = np.linalg.norm(n_s)
    n_s, d = n_s / scale, d / scale
    n_w = T_world_from_sensor[:3, :3] @ n_s
    # points x_s with n_s . x_s = -d map to x_w = R x_s + t: n_w . x_w = -d + n_w . t
    return n_w, float(-d + n_w @ T_world_from_sensor[:3, 3])


DEVICE_FLOOR_FILE: Final = "floor_plane.yaml"  # optional: the device's floor plane at capture time
FLOOR_AGREE_DEG: Final = 2.0   # the device's floor plane and the depth's disagree beyond these ...
FLOOR_AGREE_M: Final = 0.05    # ... (the SDK's plane comes from its body tracker, a few cm and a degree)


def read_device_floor(path: Path) -> np.ndarray:
    """`<sensor>/extrinsics/floor_plane.yaml`: `floor_clip_plane: [a, b, c, d]`, the device's floor in its
    Kinect sensor frame (a x + b y + c z + d = 0, normal up, metres) as (4,); FormatError naming the file."""
    from kcapture.formats.fileio import Keys, load_yaml_mapping

    k = Keys(load_yaml_mapping(path), f"{path}:", allowed={"floor_clip_plane"})
    plane = k.require("floor_clip_plane")
    if (not isinstance(plane, list) or len(plane) != 4
            or not all(isinstance(v, (int, float)) and np.isfinite(v) for v in plane)
            or np.linalg.norm(plane[:3]) < 1e-6):
        raise k.error("floor_clip_plane", f"expected [a, b, c, d] with a nonzero normal, got {plane!r}")
    return np.array(plane, dtype=np.float64)


def level_with_floor(clouds: dict[str, np.ndarray], T_world_from_sensor: dict[str, np.ndarray], main: str,
                     log: Callable[[str], None] = lambda s: None, device_planes: dict | None = None):
    """(T_floor_from_world (4, 4), FloorPlane) from the sensors' depth clouds (`--world floor`), cross-
    checked with each device's own floor plane where given (name -> (4,) sensor frame): a disagreement
    beyond FLOOR_AGREE_DEG or FLOOR_AGREE_M is logged as a warning."""
    T, plane = floor_frame(clouds, T_world_from_sensor, main)
    heights = ", ".join(f"{n} {h:.2f} m" for n, h in plane.heights_m.items())
    log(f"floor: {plane.inliers} depth points within 1 cm of the plane (RMS {plane.rms_m * 1000:.1f} mm); "
        f"sensor heights {heights}")
    for n, device in (device_planes or {}).items():
        normal, offset = floor_from_device(device, T_world_from_sensor[n])
        deg = float(np.degrees(np.arccos(np.clip(normal @ plane.normal, -1.0, 1.0))))
        height_m = abs(float(plane.distance(T_world_from_sensor[n][:3, 3][None])[0])
                       - float(normal @ T_world_from_sensor[n][:3, 3] - offset))
        verdict = "agrees" if deg <= FLOOR_AGREE_DEG and height_m <= FLOOR_AGREE_M else "warning: disagrees"
        log(f"floor: {n}'s device floor plane {verdict} ({deg:.2f} deg, sensor height "
            f"{height_m * 1000:.0f} mm apart; limits {FLOOR_AGREE_DEG:g} deg, {FLOOR_AGREE_M * 1000:.0f} mm)")
    return T, plane


__all__ = ["FloorPlane", "fit_floor", "T_floor_from_world", "floor_frame", "floor_from_device",
           "level_with_floor", "read_device_floor", "DEVICE_FLOOR_FILE"]
