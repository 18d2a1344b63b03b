"""Exports of fused motion to other programs' formats, and live integrations.

Input is always fused JSON lines (formats.md section 5). Files: BVH (`bvh`), CSV and TRC (`tables`),
C3D (`c3d`), humanoid-robot joint angles (`robot`); live sinks: OSC (`osc.OscSink`) and robot angles
as JSON datagrams (`robot.RobotSink`); the rig as an anipose calibration.toml (`anipose`).

This module holds what the file formats share: picking one person's track out of the fused frames
and resampling it onto the uniform time grid that BVH, TRC and C3D need.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from kcapture.errors import KcaptureError
from kcapture.fused import FusedFrame, read_fused, to_arrays
from kcapture.skeleton import N_JOINTS


@dataclass(frozen=True, eq=False)
class Track:
    """One person's fused motion: t (F,) world s, joints (F, 25, 3) world m, NaN where missing,
    state (F, 25) uint8 (0 where missing or where the person is absent from a frame)."""

    body_id: int
    t: np.ndarray
    joints: np.ndarray
    state: np.ndarray


def body_ids(frames: list[FusedFrame]) -> list[int]:
    """The distinct body ids of fused frames, in order of first appearance."""
    seen: dict[int, None] = {}
    for fr in frames:
        for b in fr.bodies:
            seen.setdefault(int(b.id), None)
    return list(seen)


def select_track(frames: list[FusedFrame], person: int | None = None) -> Track:
    """The track of body `person`, or of the first body seen when None; every fused frame gives one
    sample (NaN and state 0 where the person is absent). Raises KcaptureError naming the ids present."""
    if not frames:
        raise KcaptureError("no fused frames to export")
    ids = body_ids(frames)
    if not ids:
        raise KcaptureError(f"none of the {len(frames)} fused frames holds a body")
    if person is None:
        person = ids[0]
    elif person not in ids:
        raise KcaptureError(f"person {person} is not in the fused file "
                            f"(ids present: {', '.join(map(str, sorted(ids)))})")
    t, joints, state = to_arrays(frames, person)
    if np.any(np.diff(t) <= 0):
        raise KcaptureError("fused frames are not in strictly increasing time order")
    joints = np.where((state > 0)[..., None], joints, np.nan)
    return Track(person, t, joints, np.where(np.isfinite(joints).all(-1), state, 0).astype(np.uint8))


def load_track(path: str | os.PathLike, person: int | None = None) -> Track:
    """Read a fused JSON lines file and select one person (see `select_track`)."""
    return select_track(list(read_fused(path)), person)


def check_fps(fps: float) -> float:
    """A frame rate in frames per second, finite and > 0, else ValueError."""
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"frame rate must be a positive number of frames per second, got {fps}")
    return float(fps)


def uniform_times(t: np.ndarray, fps: float) -> np.ndarray:
    """Times t[0] + k / fps up to t[-1] (1 % of a frame of slack): (G,) seconds."""
    fps = check_fps(fps)
    n = int(np.floor((t[-1] - t[0]) * fps + 0.01)) + 1
    return t[0] + np.arange(n) / fps


def resample(track: Track, fps: float, fill_gaps: bool) -> tuple[Track, np.ndarray]:
    """The track on the uniform grid `uniform_times(track.t, fps)`, linearly interpolated per joint.

    A grid sample between two valid samples is interpolated. With fill_gaps, samples in a gap are
    interpolated across it (held constant before the first and after the last valid sample) and
    keep the state of the nearer neighbour; without, they stay NaN with state 0.
    Returns the resampled track and filled (G, 25) bool: samples that lay in a gap and were filled.
    A joint never observed stays NaN in both cases.
    """
    grid = uniform_times(track.t, fps)
    G = len(grid)
    valid = np.isfinite(track.joints).all(-1)  # (F, 25)
    # Bracketing samples of each grid time; a hit (within 1 % of a frame: fused times are rounded
    # to microseconds) has lo == hi.
    tol = 0.01 / fps
    hi = np.clip(np.searchsorted(track.t, grid - tol), 0, len(track.t) - 1)
    lo = np.where(np.abs(track.t[hi] - grid) <= tol, hi, np.maximum(hi - 1, 0))
    in_gap = ~(valid[lo] & valid[hi])
    nearer = np.where(np.abs(track.t[lo] - grid)[:, None] <= np.abs(track.t[hi] - grid)[:, None],
                      lo[:, None], hi[:, None])  # (G, 1)
    joints = np.full((G, N_JOINTS, 3), np.nan)
    state = np.zeros((G, N_JOINTS), np.uint8)
    filled = np.zeros((G, N_JOINTS), bool)
    for j in range(N_JOINTS):
        v = valid[:, j]
        if not v.any():
            continue
        tv = track.t[v]
        for axis in range(3):
            joints[:, j, axis] = np.interp(grid, tv, track.joints[v, j, axis])
        # State: the nearer bracketing sample's, or for a filled sample the nearest valid one's.
        near_valid = np.flatnonzero(v)[np.clip(np.searchsorted(tv, grid), 0, len(tv) - 1)]
        prev_valid = np.flatnonzero(v)[np.clip(np.searchsorted(tv, grid) - 1, 0, len(tv) - 1)]
        pick = np.where(np.abs(track.t[prev_valid] - grid) <= np.abs(track.t[near_valid] - grid),
                        prev_valid, near_valid)
        state[:, j] = np.where(in_gap[:, j], track.state[pick, j],
                               track.state[nearer[:, 0], j])
        filled[:, j] = in_gap[:, j]
    if not fill_gaps:
        joints[filled] = np.nan
        state[filled] = 0
        filled[:] = False
    return Track(track.body_id, grid, joints, state), filled
