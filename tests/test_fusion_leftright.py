"""Left/right against the simulator's ground truth for the tracker's mirroring (kcapture.simulator
.tracker swaps a view's labels when the body's chest points away from the sensor)."""

from __future__ import annotations

import numpy as np
import pytest

from kcapture.evaluation.metrics import evaluate, fused_arrays, interpolate_truth
from kcapture.formats.protocol import encode
from kcapture.fusion.association import rig_up
from kcapture.fusion.leftright import LeftRight
from kcapture.live.offline import fuse_records
from kcapture.simulator import SimConfig, build_rig, live_stream, simulate_take
from kcapture.skeleton import N_JOINTS, TrackingState
from kcapture.transforms import apply

# Two people walking back and forth between two facing sensors, side-on to both: the tracker's
# mirror decision flips with the sign of the small component of their heading towards a sensor,
# and each view sees one side of the torso only (the far shoulder and hip hidden).
PASSING = SimConfig("front-back", 2, 2, ("pass", "turn"), duration=12.0, seed=2)


@pytest.fixture(scope="module")
def passing():
    sim_rig = build_rig(PASSING)
    return sim_rig, simulate_take(PASSING, sim_rig)


def _views_by_person(take, sim_rig, n: int, t: float):
    """The views of main frame n as arrays by true person: joints (S, P, 25, 3) world, NaN where
    NotTracked or unreported, states (S, P, 25), mirrored (S, P) and reported (S, P) truth."""
    rig = sim_rig.to_rig()
    S, P = len(sim_rig.names), take.joints.shape[1]
    joints, states = np.full((S, P, N_JOINTS, 3), np.nan), np.zeros((S, P, N_JOINTS), np.uint8)
    mirrored, reported = np.zeros((S, P), bool), np.zeros((S, P), bool)
    for s, name in enumerate(sim_rig.names):
        cap = take.capture_world_t[name]
        k = n if name == sim_rig.main else int(np.argmin(np.abs(cap - t)))
        frame = take.frames[name][k]
        for b, tid in enumerate(frame.tracking_ids):
            p = int(np.flatnonzero(take.tracking_ids[name][k] == tid)[0])
            pos = apply(rig.sensors[name].T_world_from_sensor, frame.positions[b])
            joints[s, p] = np.where((frame.states[b] > 0)[:, None], pos, np.nan)
            states[s, p] = frame.states[b]
            mirrored[s, p], reported[s, p] = take.mirrored[name][k, p], True
    return joints, states, mirrored, reported


def test_side_on_views_get_the_trackers_mirroring(passing):
    """Regression: a view seeing a side-on body, its far shoulder and hip hidden, had no torso
    pair, so the geometry's sign (facing against the direction to the sensor, both nearly
    perpendicular) decided it, and got it wrong for runs of frames (20 of these 1440 decisions, each
    leaving that view's Tracked side unused). The half pairs to the spine joints give such a view
    its label test: every decision matches the tracker's."""
    sim_rig, take = passing
    rig = sim_rig.to_rig()
    T_world = np.stack([rig.sensors[name].T_world_from_sensor for name in sim_rig.names])
    up, sensor_pos = rig_up(T_world), T_world[:, :3, 3]
    lr = LeftRight()
    wrong = judged = 0
    for n, t in enumerate(take.capture_world_t[sim_rig.main]):
        joints, states, mirrored, reported = _views_by_person(take, sim_rig, n, float(t))
        people = np.flatnonzero(reported.any(0))
        _, _, back = lr.correct_many(people.tolist(), float(t), [0, 1], sensor_pos, joints[:, people],
                                     states[:, people], up)
        seen = reported[:, people]
        wrong += int((back != mirrored[:, people])[seen].sum())
        judged += int(seen.sum())
    assert judged > 1200
    assert wrong <= 0.002 * judged, (wrong, judged)


def test_side_on_passing_fused_as_tracked_as_the_union(passing):
    """Through the live path, the fused skeletons are Tracked nearly wherever a sensor tracks the
    joint (the union, by true joint, so a back view's swapped labels are corrected); the old rule
    left them 0.6 points under it (98.05 % against 98.67 %)."""
    sim_rig, take = passing
    records = [(round(t * 1e6), encode(f)) for t, _, f in live_stream(PASSING, sim_rig)]
    frames, _ = fuse_records(records, sim_rig.to_rig(), "robust")
    t, ids, joints, states = fused_arrays(frames)
    report = evaluate("robust", t, ids, joints, states, take.t, take.joints, take.present)
    _, present = interpolate_truth(take.t, take.joints, take.present, t)
    union = np.zeros(present.shape + (N_JOINTS,), bool)
    for name in sim_rig.names:
        cap = take.capture_world_t[name]
        k = np.clip(np.searchsorted(cap, t), 1, len(cap) - 1)
        k = np.where(np.abs(cap[k - 1] - t) <= np.abs(cap[k] - t), k - 1, k)
        union |= take.true_states[name][k] == TrackingState.Tracked
    union_rate = union[present].mean()
    assert report.swap_rate < 0.005
    assert report.tracking.rate >= union_rate - 0.002, (report.tracking.rate, union_rate)
