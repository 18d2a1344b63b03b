"""Metrics of skeleton streams against ground truth, or against each other: pure functions on arrays.

A source (the fused output, or one sensor mapped to world) is given as frames of bodies:
t (F,) world seconds; ids (F, B) body ids (-1 where a frame has fewer than B bodies);
joints (F, B, 25, 3) world metres (NaN where missing); states (F, B, 25) uint8.
Truth: truth_t (T,) seconds; truth_joints (T, P, 25, 3) metres; truth_present (T, P) bool.

Metrics (the paper's Table 2 and the failure cases it names):
- tracking: joints with state Tracked, and lost (any other state, or no body), over the frames in
  which the truth person is present; rate = tracked / (tracked + lost);
- MPJPE: mean distance to the truth interpolated to the source's times, overall, per joint, end joints;
- left/right swap rate: frames whose lateral joints lie closer to the mirrored truth than to the truth;
- jitter: mean magnitude of the joints' acceleration (second difference over time), m/s^2;
- bone-length variation: standard deviation of each bone's length over time, m.
Without truth (`view_stats`, `view_distance`): the Tracked share, jitter and bone-length variation of
each source, and the mean distance between two sources' matched bodies.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np
from scipy.optimize import linear_sum_assignment

from kcapture.formats.fused import FusedFrame
from kcapture.skeleton import BONES, END_JOINTS, MIRROR_INDEX, MIRROR_PAIRS, N_JOINTS, TrackingState
from kcapture.transforms import check_shape

MATCH_GATE_M: Final = 0.5  # a body farther than this (mean joint distance) from a person is not them
MIN_SWAP_PAIRS: Final = 4  # lateral pairs a frame needs to be judged swapped or not
_LATERAL: Final = np.array([j for pair in MIRROR_PAIRS for j in pair])
_BONES: Final = np.array(BONES)


def fused_arrays(frames: Sequence[FusedFrame]):
    """Fused frames as arrays: t (F,), ids (F, B) (-1 = none), joints (F, B, 25, 3), states (F, B, 25)."""
    b_max = max([len(f.bodies) for f in frames] + [1])
    n = len(frames)
    ids = np.full((n, b_max), -1, np.int64)
    joints = np.full((n, b_max, N_JOINTS, 3), np.nan)
    states = np.zeros((n, b_max, N_JOINTS), np.uint8)
    for i, f in enumerate(frames):
        for b, body in enumerate(f.bodies):
            ids[i, b] = body.id
            joints[i, b] = np.where((body.state > 0)[:, None], body.joints, np.nan)
            states[i, b] = body.state
    return np.array([f.t for f in frames], np.float64), ids, joints, states


def interpolate_truth(truth_t: np.ndarray, truth_joints: np.ndarray, truth_present: np.ndarray,
                      t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Truth linearly interpolated to times t (F,): joints (F, P, 25, 3) and present (F, P); a person
    is present only where both neighbouring truth samples have them (outside the truth: absent)."""
    truth_t = check_shape(truth_t, (None,), "truth_t")
    truth_joints = check_shape(truth_joints, (len(truth_t), None, N_JOINTS, 3), "truth_joints")
    truth_present = np.asarray(truth_present, bool)
    check_shape(truth_present, truth_joints.shape[:2], "truth_present")
    t = np.asarray(t, np.float64)
    hi = np.clip(np.searchsorted(truth_t, t), 1, len(truth_t) - 1)
    lo = hi - 1
    w = np.clip((t - truth_t[lo]) / (truth_t[hi] - truth_t[lo]), 0.0, 1.0)[:, None, None, None]
    joints = (1 - w) * truth_joints[lo] + w * truth_joints[hi]
    inside = (t >= truth_t[0]) & (t <= truth_t[-1])
    present = truth_present[lo] & truth_present[hi] & inside[:, None]
    return np.where(present[..., None, None], joints, np.nan), present


@dataclass(frozen=True, eq=False)
class Matching:
    """Which body of each frame is which truth person: body (F, P) index into B or -1;
    body_id (F, P) the body's id or -1; id_switches (P,): changes of the matched id per person."""

    body: np.ndarray
    body_id: np.ndarray
    id_switches: np.ndarray


_MATCH_CHUNK = 1024  # frames per block of match_bodies' distances: memory flat in the take's length


def match_bodies(ids: np.ndarray, joints: np.ndarray, truth_joints: np.ndarray, truth_present: np.ndarray,
                 gate_m: float = MATCH_GATE_M) -> Matching:
    """Per frame, Hungarian assignment of bodies (F, B) to truth persons (F, P, 25, 3) on the mean
    distance of the joints a body has, gated at `gate_m`."""
    n, b_max = ids.shape
    p_max = truth_joints.shape[1]
    cost = np.empty((n, b_max, p_max))
    for s in range(0, n, _MATCH_CHUNK):  # in blocks of frames: the (F, B, P, 25) distances of a long take
        diff = np.linalg.norm(joints[s:s + _MATCH_CHUNK, :, None] - truth_joints[s:s + _MATCH_CHUNK, None],
                              axis=-1)  # (chunk, B, P, 25)
        ok = np.isfinite(diff)
        with np.errstate(invalid="ignore", divide="ignore"):
            cost[s:s + _MATCH_CHUNK] = np.where(ok, diff, 0.0).sum(-1) / ok.sum(-1)
    cost = np.where((ids >= 0)[:, :, None] & truth_present[:, None, :] & np.isfinite(cost), cost, np.inf)
    body = np.full((n, p_max), -1, np.int64)
    for i in range(n):
        ok = np.isfinite(cost[i])
        if not ok.any():
            continue
        rows, cols = linear_sum_assignment(np.where(ok, cost[i], 1e9))
        keep = cost[i, rows, cols] <= gate_m
        body[i, cols[keep]] = rows[keep]
    body_id = np.where(body >= 0, np.take_along_axis(ids, np.maximum(body, 0), 1), -1)
    switches = np.zeros(p_max, np.int64)
    for p in range(p_max):
        seen = body_id[:, p][body_id[:, p] >= 0]
        switches[p] = int(np.count_nonzero(np.diff(seen)))
    return Matching(body, body_id, switches)


def person_tracks(matching: Matching, joints: np.ndarray, states: np.ndarray):
    """Gather the matched body of each person: joints (F, P, 25, 3) NaN and states (F, P, 25) 0 where
    the person has no body in a frame."""
    idx = np.maximum(matching.body, 0)
    has = matching.body >= 0
    pj = np.take_along_axis(joints, idx[:, :, None, None], 1)
    ps = np.take_along_axis(states, idx[:, :, None], 1)
    return np.where(has[..., None, None], pj, np.nan), np.where(has[..., None], ps, 0).astype(np.uint8)


@dataclass(frozen=True)
class TrackingCount:
    """The paper's Table 2 row: joints Tracked and lost over the frames the person is present."""

    tracked: int
    lost: int

    @property
    def rate(self) -> float:
        total = self.tracked + self.lost
        return self.tracked / total if total else float("nan")


def tracking_count(states: np.ndarray, present: np.ndarray) -> TrackingCount:
    """states (..., 25) uint8 (0 where no body), present (...) bool: the truth person is there."""
    present = np.asarray(present, bool)
    states = np.asarray(states)
    check_shape(states, present.shape + (N_JOINTS,), "states")
    tracked = int(np.count_nonzero((states == TrackingState.Tracked) & present[..., None]))
    return TrackingCount(tracked, int(present.sum()) * N_JOINTS - tracked)


@dataclass(frozen=True, eq=False)
class Mpjpe:
    """Mean per-joint position error (m): overall, per_joint (25,) (NaN if never seen), over the end
    joints; count: joint observations compared."""

    overall: float
    per_joint: np.ndarray
    end_joints: float
    count: int


def mpjpe(joints: np.ndarray, truth: np.ndarray) -> Mpjpe:
    """joints, truth (..., 25, 3) metres; compares where both are finite."""
    joints = check_shape(joints, (..., N_JOINTS, 3), "joints")
    check_shape(truth, joints.shape, "truth")
    err = np.linalg.norm(joints - truth, axis=-1).reshape(-1, N_JOINTS)
    ok = np.isfinite(err)
    counts = ok.sum(0)
    with np.errstate(invalid="ignore"):
        per_joint = np.where(ok, err, 0.0).sum(0) / counts
    end = list(END_JOINTS)
    return Mpjpe(overall=float(err[ok].mean()) if ok.any() else float("nan"), per_joint=per_joint,
                 end_joints=float(err[:, end][ok[:, end]].mean()) if ok[:, end].any() else float("nan"),
                 count=int(ok.sum()))


def swapped_frames(joints: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left/right swaps: joints, truth (F, 25, 3). Returns swapped (F,) bool, the frames whose lateral
    joints are closer to the mirrored truth than to the truth, and judged (F,) bool, the frames with
    at least MIN_SWAP_PAIRS complete lateral pairs."""
    plain = np.linalg.norm(joints[:, _LATERAL] - truth[:, _LATERAL], axis=-1)
    mirrored = np.linalg.norm(joints[:, _LATERAL] - truth[:, MIRROR_INDEX][:, _LATERAL], axis=-1)
    ok = np.isfinite(plain) & np.isfinite(mirrored)
    pair_ok = ok.reshape(len(joints), -1, 2).all(-1)  # (F, 10)
    ok = np.repeat(pair_ok, 2, axis=1)
    judged = pair_ok.sum(1) >= MIN_SWAP_PAIRS
    swapped = judged & (np.where(ok, mirrored, 0).sum(1) < np.where(ok, plain, 0).sum(1))
    return swapped, judged


def jitter(t: np.ndarray, joints: np.ndarray, max_gap_factor: float = 2.5) -> float:
    """Mean acceleration magnitude (m/s^2) of joints (F, 25, 3) at times t (F,), over the triples of
    consecutive frames where the joint is finite and no step exceeds max_gap_factor x the median step."""
    t = check_shape(t, (None,), "t")
    joints = check_shape(joints, (len(t), N_JOINTS, 3), "joints")
    if len(t) < 3:
        return float("nan")
    dt = np.diff(t)
    d0, d1 = dt[:-1, None, None], dt[1:, None, None]
    acc = 2 * ((joints[2:] - joints[1:-1]) / d1 - (joints[1:-1] - joints[:-2]) / d0) / (d0 + d1)
    mag = np.linalg.norm(acc, axis=-1)
    step_ok = (np.maximum(dt[:-1], dt[1:]) <= max_gap_factor * np.median(dt))[:, None]
    ok = np.isfinite(mag) & step_ok
    return float(mag[ok].mean()) if ok.any() else float("nan")


def bone_length_std(joints: np.ndarray) -> np.ndarray:
    """Standard deviation over time of each of the 24 BONES' lengths (m): joints (F, 25, 3) -> (24,)."""
    joints = check_shape(joints, (None, N_JOINTS, 3), "joints")
    lengths = np.linalg.norm(joints[:, _BONES[:, 1]] - joints[:, _BONES[:, 0]], axis=-1)
    ok = np.isfinite(lengths)
    counts = ok.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(ok, lengths, 0).sum(0) / counts
        var = np.where(ok, (lengths - mean) ** 2, 0).sum(0) / counts
    return np.where(counts >= 2, np.sqrt(var), np.nan)


@dataclass(frozen=True, eq=False)
class SourceReport:
    """Every metric of one source against the truth (all persons pooled). Units: m, m/s^2."""

    name: str
    frames: int
    tracking: TrackingCount
    mpjpe: Mpjpe
    swap_rate: float  # fraction of judged person-frames that are left/right swapped
    swaps: int
    jitter: float  # mean acceleration magnitude, m/s^2
    truth_jitter: float  # the same of the truth at the source's times (the motion's own share)
    bone_std: float  # mean over the bones of the std of their length, m
    id_switches: int
    persons: int  # truth persons present in the source's time span
    duration_s: float  # the source's time span, s

    @property
    def id_switches_per_person_minute(self) -> float:
        if not (self.persons and self.duration_s > 0):
            return float("nan")
        return self.id_switches / self.persons / (self.duration_s / 60.0)


def evaluate(name: str, t: np.ndarray, ids: np.ndarray, joints: np.ndarray, states: np.ndarray,
             truth_t: np.ndarray, truth_joints: np.ndarray, truth_present: np.ndarray) -> SourceReport:
    """All metrics of one source (shapes as in the module docstring) against the truth."""
    t = check_shape(t, (None,), "t")
    joints = check_shape(joints, (len(t), None, N_JOINTS, 3), "joints")
    check_shape(ids, joints.shape[:2], "ids")
    check_shape(states, joints.shape[:3], "states")
    truth, present = interpolate_truth(truth_t, truth_joints, truth_present, t)
    matching = match_bodies(ids, joints, truth, present)
    pj, ps = person_tracks(matching, joints, states)
    pj = np.where((ps > 0)[..., None], pj, np.nan)
    err = mpjpe(pj[present], truth[present])
    swaps, judged, jit, truth_jit, bone = 0, 0, [], [], []
    for p in range(truth.shape[1]):
        s, j = swapped_frames(pj[:, p], truth[:, p])
        swaps, judged = swaps + int(s.sum()), judged + int(j.sum())
        if present[:, p].any():
            jit.append(jitter(t, pj[:, p]))
            truth_jit.append(jitter(t, truth[:, p]))
            bone.append(_finite_mean(bone_length_std(pj[:, p])))
    return SourceReport(
        name=name, frames=len(t), tracking=tracking_count(ps, present), mpjpe=err,
        swap_rate=swaps / judged if judged else float("nan"), swaps=swaps,
        jitter=_finite_mean(jit), truth_jitter=_finite_mean(truth_jit), bone_std=_finite_mean(bone),
        id_switches=int(matching.id_switches.sum()), persons=int(present.any(0).sum()),
        duration_s=float(t[-1] - t[0]) if len(t) else 0.0)


def _finite_mean(values) -> float:
    a = np.asarray(values, np.float64)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else float("nan")


@dataclass(frozen=True, eq=False)
class ViewStats:
    """Figures of one source that need no truth: frames, mean bodies per frame, the Tracked share of the
    reported bodies' joints, jitter (m/s^2) and bone-length std (m), both averaged over body ids."""

    name: str
    frames: int
    bodies_per_frame: float
    tracked_share: float
    jitter: float
    bone_std: float


def view_stats(name: str, t: np.ndarray, ids: np.ndarray, joints: np.ndarray,
               states: np.ndarray) -> ViewStats:
    """ViewStats of a source (shapes as in the module docstring); joints not Tracked are left out of
    jitter and bone lengths."""
    t = check_shape(t, (None,), "t")
    joints = check_shape(joints, (len(t), None, N_JOINTS, 3), "joints")
    has = ids >= 0
    tracked = np.where((states == TrackingState.Tracked)[..., None], joints, np.nan)
    jit, bone = [], []
    for body_id in np.unique(ids[has]):
        rows, cols = np.nonzero(ids == body_id)
        track = np.full((len(t), N_JOINTS, 3), np.nan)
        track[rows] = tracked[rows, cols]
        jit.append(jitter(t, track))
        bone.append(_finite_mean(bone_length_std(track)))
    reported = int(has.sum())
    share = float((states[has] == TrackingState.Tracked).mean()) if reported else float("nan")
    return ViewStats(name, len(t), reported / len(t) if len(t) else 0.0, share, _finite_mean(jit),
                     _finite_mean(bone))


def view_distance(a: tuple, b: tuple, period: float, gate_m: float = MATCH_GATE_M) -> tuple[float, int]:
    """Mean per-joint distance (m) between two sources, each (t, ids, joints, states): every frame of a
    paired with b's frame nearest in time (within half a `period`), bodies matched per frame
    (Hungarian, gated), over the joints both track. Returns (distance, body pairs compared)."""
    t_a, ids_a, joints_a, states_a = a
    t_b, ids_b, joints_b, states_b = b
    if len(t_a) == 0 or len(t_b) == 0:
        return float("nan"), 0
    i = _nearest(t_b, t_a)
    ok = np.abs(t_b[i] - t_a) <= 0.5 * period
    ja = np.where((states_a == TrackingState.Tracked)[..., None], joints_a, np.nan)[ok]
    jb = np.where((states_b == TrackingState.Tracked)[..., None], joints_b, np.nan)[i[ok]]
    present = ids_b[i[ok]] >= 0
    matching = match_bodies(ids_a[ok], ja, np.where(present[..., None, None], jb, np.nan), present, gate_m)
    pa, _ = person_tracks(matching, ja, states_a[ok])
    d = np.linalg.norm(pa - jb, axis=-1)
    finite = np.isfinite(d)
    return (float(d[finite].mean()) if finite.any() else float("nan")), int((matching.body >= 0).sum())


def _nearest(t_sorted: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index of the entry of t_sorted (N,) nearest to each of t (M,)."""
    if len(t_sorted) == 1:
        return np.zeros(len(t), np.int64)
    i = np.clip(np.searchsorted(t_sorted, t), 1, len(t_sorted) - 1)
    return np.where(np.abs(t_sorted[i - 1] - t) <= np.abs(t_sorted[i] - t), i - 1, i)


def bone_length_cv(joints: np.ndarray) -> float:
    """Mean over the bones of the coefficient of variation of the bone's length over the frames of
    joints (F, 25, 3) (NaN skipped): lower is steadier (a person's bones do not change length)."""
    lengths = np.stack([np.linalg.norm(joints[:, c] - joints[:, p], axis=-1) for p, c in BONES], axis=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(np.nanmean(np.nanstd(lengths, axis=0) / np.nanmean(lengths, axis=0)))


def frame_jitter_mm(joints: np.ndarray) -> float:
    """Mean |second difference| of joints (F, 25, 3) over the finite triples, in mm per frame^2 (a
    jitter that needs no time stamps: the real logs' ticks are irregular)."""
    acc = np.linalg.norm(joints[2:] - 2 * joints[1:-1] + joints[:-2], axis=-1)
    return float(np.nanmean(acc) * 1e3)
