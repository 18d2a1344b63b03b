"""The simulated Kinect tracker, clocks and live stream against the simulator's own truth."""

from __future__ import annotations

import socket

import numpy as np
import pytest

from kcapture.formats.protocol import decode, encode
from kcapture.simulator import SimConfig, build_rig, live_stream, simulate_take
from kcapture.simulator.body import blocked_fraction, occluded_joints, occluded_joints_raycast
from kcapture.simulator.clocks import LATENCY_RANGE_S
from kcapture.simulator.motion import Choreography
from kcapture.simulator.tracker import INFERRED_ERROR_M, facing_away, track
from kcapture.skeleton import END_JOINTS, MIRROR_INDEX, N_JOINTS, Joint, TrackingState
from kcapture.transforms import apply, invert

CONFIG = SimConfig(layout="front-back", motions=("calib", "turn"), duration=20.0, seed=0)


@pytest.fixture(scope="module")
def rig():
    return build_rig(CONFIG)


@pytest.fixture(scope="module")
def take(rig):
    return simulate_take(CONFIG, rig)


def _tracked(take, name):
    return take.true_states[name] == TrackingState.Tracked  # (N, P, 25), by true joint


def test_tracking_rates_like_the_paper(take, rig):
    """Paper Table 2: 85.6 % and 84.3 % single; here each in [75, 94] %, end joints lowest, and the
    two together >= 98.5 %: what one sensor loses the one opposite mostly sees."""
    rates = {}
    for name in rig.names:
        per_joint = _tracked(take, name).mean(axis=(0, 1))
        rates[name] = per_joint.mean()
        assert 0.75 <= rates[name] <= 0.94, (name, rates[name])
        assert int(np.argmin(per_joint)) in END_JOINTS
        body = np.delete(per_joint, END_JOINTS)
        assert per_joint[list(END_JOINTS)].mean() < body.mean() - 0.03
    # Union: the other sensor's frame nearest in capture time to each main frame.
    t0, t1 = take.capture_world_t["k0"], take.capture_world_t["k1"]
    nearest = np.clip(np.searchsorted(t1, t0), 0, len(t1) - 1)
    union = _tracked(take, "k0") | _tracked(take, "k1")[nearest]
    assert union.mean() >= 0.985


def test_mirrored_exactly_when_facing_away_and_labels_swapped(take, rig):
    for name in rig.names:
        s = rig.sensor(name)
        truth = apply(invert(s.T_room_from_sensor), take.choreography.joints(take.capture_world_t[name]))
        away = facing_away(truth)
        reported = take.reported[name]
        np.testing.assert_array_equal(take.mirrored[name], away & reported)
        assert 0.1 < take.mirrored[name].mean() < 0.9  # both cases occur for both sensors
        # In a mirrored frame the label HandLeft carries the true right hand.
        frames = take.frames[name]
        for n in np.flatnonzero(take.mirrored[name][:, 0])[::25]:
            f = frames[n]
            label, true_joint = Joint.WristLeft, MIRROR_INDEX[Joint.WristLeft]
            if f.states[0, label] == TrackingState.Tracked:
                assert np.linalg.norm(f.positions[0, label] - truth[n, 0, true_joint]) < 0.15
                assert (np.linalg.norm(f.positions[0, label] - truth[n, 0, label])
                        > np.linalg.norm(f.positions[0, label] - truth[n, 0, true_joint]))


def _errors(take, rig, name):
    """Per frame and joint (true identity): reported position minus truth, and the true states."""
    s = rig.sensor(name)
    truth = apply(invert(s.T_room_from_sensor), take.choreography.joints(take.capture_world_t[name]))
    pos = np.stack([f.positions[0] for f in take.frames[name]])
    mirrored = take.mirrored[name][:, 0]
    pos = np.where(mirrored[:, None, None], pos[:, MIRROR_INDEX], pos)
    return pos - truth[:, 0], take.true_states[name][:, 0], mirrored


def test_noise_and_inferred_errors(take, rig):
    err, states, mirrored = _errors(take, rig, "k0")
    dist = np.linalg.norm(err, axis=-1)
    tracked = states == TrackingState.Tracked
    torso = [Joint.SpineMid, Joint.SpineShoulder, Joint.Neck]
    front = tracked & ~mirrored[:, None]
    torso_rms = np.sqrt(np.mean(dist[:, torso][front[:, torso]] ** 2))
    end_rms = np.sqrt(np.mean(dist[:, list(END_JOINTS)][front[:, list(END_JOINTS)]] ** 2))
    assert 0.005 < torso_rms < 0.03 and end_rms > 1.5 * torso_rms
    back = tracked & mirrored[:, None]
    back_rms = np.sqrt(np.mean(dist[:, torso][back[:, torso]] ** 2))
    assert back_rms > 1.5 * torso_rms  # seen from behind: noisier
    # Temporal correlation of the tracked noise: consecutive errors agree.
    e = err[:, Joint.SpineMid, 0]
    ok = tracked[:-1, Joint.SpineMid] & tracked[1:, Joint.SpineMid]
    assert np.corrcoef(e[:-1][ok], e[1:][ok])[0, 1] > 0.5
    # Inferred guesses are 5-15 cm off (noise-free offsets, so inside the range up to rounding).
    inferred = states == TrackingState.Inferred
    lo, hi = INFERRED_ERROR_M
    assert inferred.sum() > 100
    assert np.all((dist[inferred] > lo - 1e-3) & (dist[inferred] < hi + 1e-3))


def test_out_of_range_hidden_and_lost_bodies():
    choreo = Choreography.random(np.random.default_rng(1), 1, ("arms",), 0.0, 4.0)
    t = np.arange(120) / 30.0
    truth = choreo.joints(t)  # room frame; put a sensor 2.5 m in front, looking back at the person
    T_sensor_from_room = np.diag([-1.0, 1.0, -1.0, 1.0])
    T_sensor_from_room[2, 3] = 2.5
    joints = apply(T_sensor_from_room, truth)
    intr = build_rig(CONFIG).sensors[0].intrinsics
    occluded = occluded_joints(joints, choreo.heights)
    rng = np.random.default_rng(0)
    # Hidden entirely for frames 40-79: not reported, then back with a new TrackingId.
    hidden = occluded.copy()
    hidden[40:80] = True
    out = track(joints, hidden, intr, 1 / 30, rng, id_base=1000)
    assert out.reported[:40].all() and not out.reported[40:80].any() and out.reported[80:].all()
    assert len(set(out.tracking_ids[:40, 0])) == 1 and len(set(out.tracking_ids[80:, 0])) == 1
    assert out.tracking_ids[80, 0] != out.tracking_ids[0, 0]
    # Beyond 4.5 m: NotTracked, the body not reported; positions stay finite throughout.
    far = joints + np.array([0.0, 0.0, 2.5])
    out = track(far, occluded, intr, 1 / 30, rng, id_base=1000)
    assert not out.reported.any() and np.all(out.states[out.reported] == 0)
    assert np.all(np.isfinite(out.positions))
    # Half outside the image: the joints out of view are NotTracked.
    side = joints + np.array([1.45, 0.0, 0.0])
    out = track(side, occluded_joints(side, choreo.heights), intr, 1 / 30, rng, id_base=1000)
    assert out.reported.all()
    slope = side[:, 0, :, 0] / side[:, 0, :, 2]
    outside, inside = slope > 0.75, slope < 0.6  # the half field of view is about 35 deg (0.70)
    assert outside.any() and np.all(out.true_states[:, 0][outside] == TrackingState.NotTracked)
    assert (out.true_states[:, 0][inside] == TrackingState.Tracked).mean() > 0.7


def _standing_side_on() -> tuple[np.ndarray, np.ndarray]:
    """(joints (1, 1, 25, 3) in the sensor frame, heights (1,)): a person 2.5 m away, seen from the left."""
    choreo = Choreography.random(np.random.default_rng(0), 1, ("stand",), 0.0, 1.0)
    room = choreo.joints(np.array([0.5]))[0, 0]  # facing +Z in the room
    T_sensor_from_room = np.eye(4)
    T_sensor_from_room[:3, :3] = [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]
    T_sensor_from_room[:3, 3] = [0.0, -1.0, 2.5]
    return apply(T_sensor_from_room, room)[None, None], choreo.heights


def test_side_view_spine_is_seen_past_the_arm_and_the_far_arm_is_hidden():
    """A Kinect finds the spine of a person seen side-on, arm hanging over it; the far elbow, behind
    the torso, is hidden. The sight lines to the spine are partly blocked (by the near arm)."""
    joints, heights = _standing_side_on()
    assert joints[0, 0, Joint.ElbowLeft, 2] < joints[0, 0, Joint.ElbowRight, 2]  # left side nearer
    occluded = occluded_joints(joints, heights)[0, 0]
    blocked = blocked_fraction(joints, heights)[0, 0]
    for j in (Joint.SpineBase, Joint.SpineMid, Joint.SpineShoulder, Joint.ShoulderLeft, Joint.ElbowLeft):
        assert not occluded[j], Joint(j).name
    assert occluded[Joint.ElbowRight] and occluded[Joint.ShoulderRight]
    assert 0.0 < blocked[Joint.SpineMid] < 0.8


def test_partly_hidden_joints_flicker_more():
    """The same visible joints, in full view or with 60 % of their sight lines blocked: the tracker
    marks the partly hidden ones Inferred more often, never NotTracked."""
    choreo = Choreography.random(np.random.default_rng(1), 1, ("arms",), 0.0, 60.0)
    T_sensor_from_room = np.diag([-1.0, 1.0, -1.0, 1.0])
    T_sensor_from_room[2, 3] = 2.5
    joints = apply(T_sensor_from_room, choreo.joints(np.arange(1800) / 30.0))
    intr = build_rig(CONFIG).sensors[0].intrinsics
    inferred = []
    for share in (0.0, 0.6):
        out = track(joints, np.full(joints.shape[:3], share), intr, 1 / 30, np.random.default_rng(2), 1000)
        visible = out.observable & out.reported[..., None]
        assert visible.sum() > 20000
        assert np.all(out.true_states[visible] > TrackingState.NotTracked)
        inferred.append((out.true_states[visible] == TrackingState.Inferred).mean())
    assert inferred[0] < 0.03 and inferred[1] > 2 * inferred[0]


def test_sustained_occlusion_becomes_not_tracked(take, rig):
    for name in rig.names:
        states, observable = take.true_states[name][:, 0], take.observable[name][:, 0]
        hidden_run = np.zeros(N_JOINTS)
        long_hidden = np.zeros_like(observable)
        for n in range(len(states)):
            hidden_run = np.where(observable[n], 0, hidden_run + 1)
            long_hidden[n] = hidden_run > 1.2 * 30 + 1
        assert long_hidden.any()
        assert np.all(states[long_hidden] == TrackingState.NotTracked)
        brief = ~observable & ~long_hidden
        assert (states[brief] == TrackingState.Inferred).mean() > 0.3


def test_tracking_ids_differ_across_sensors(take, rig):
    ids = [set(np.unique(take.tracking_ids[n][take.reported[n]])) for n in rig.names]
    assert all(ids) and not ids[0] & ids[1]


def test_clocks_offsets_drift_and_phase(take, rig):
    for s in rig.sensors:
        stamps = np.array([f.timestamp_us for f in take.frames[s.name]]) * 1e-6
        t = take.capture_world_t[s.name]
        # world = sensor + time_offset, with the offset drifting at the sensor's rate.
        offsets = np.array([s.time_offset(ti) for ti in t])
        np.testing.assert_allclose(stamps + offsets, t, atol=2e-6)
        np.testing.assert_allclose(np.diff(stamps), 1 / 30, atol=2e-6)  # regular on its own clock
        drift = (offsets[-1] - offsets[0]) / (t[-1] - t[0])
        assert drift == pytest.approx(-s.clock_drift_ppm * 1e-6, abs=1e-7)
        assert abs(s.clock_offset_s) <= 0.5 and abs(s.clock_drift_ppm) <= 50
        seq = np.array([f.seq for f in take.frames[s.name]])
        assert np.all(np.diff(seq) == 1)
        latency = take.arrival_world_t[s.name] - t
        assert LATENCY_RANGE_S[0] <= latency.min() and latency.max() <= LATENCY_RANGE_S[1]
    truth = rig.to_rig(take.t[0])
    other = rig.sensors[1]
    assert truth.sensors[other.name].time_offset == pytest.approx(other.clock_offset_s
                                                                  - other.clock_drift_ppm * 1e-6 * take.t[0])
    assert abs(truth.sensors["k1"].time_offset) > 1e-3  # the sensors' clocks really differ
    np.testing.assert_allclose(truth.sensors["k0"].T_world_from_sensor, np.eye(4), atol=1e-12)


def test_occlusion_matches_open3d_raycasting(take, rig):
    s = rig.sensor("k1")
    t = take.capture_world_t["k1"][::75]
    joints = apply(invert(s.T_room_from_sensor), take.choreography.joints(t))
    analytic = occluded_joints(joints, take.choreography.heights)
    raycast = np.stack([occluded_joints_raycast(j, take.choreography.heights) for j in joints])
    assert analytic.any()
    assert (analytic == raycast).mean() >= 0.98


def test_deterministic_for_a_seed(take, rig):
    # k1 simulated alone (as a sim agent does) gives the frames it gives in the whole rig
    again = simulate_take(CONFIG, build_rig(CONFIG), sensors=("k1",))
    assert set(again.frames) == {"k1"} and len(again.frames["k1"]) == len(take.frames["k1"])
    assert all(a == b for a, b in zip(take.frames["k1"], again.frames["k1"]))
    other = SimConfig(motions=CONFIG.motions, duration=CONFIG.duration, seed=1)
    different = simulate_take(other, build_rig(other))
    assert not np.allclose(different.joints, take.joints)


def test_live_stream_order_loss_and_real_udp(rig):
    config = SimConfig(motions=("walk",), duration=10.0, seed=2, loss=0.2)
    events = list(live_stream(config, build_rig(config)))
    send = np.array([e[0] for e in events])
    assert np.all(np.diff(send) >= 0)
    expected = sum(len(simulate_take(config, build_rig(config)).frames[n]) for n in ("k0", "k1"))
    lost = 1 - len(events) / expected  # 600 datagrams: binomial sd 1.6 %
    assert lost == pytest.approx(0.2, abs=0.065)
    # Through a real socket on 127.0.0.1, frames arrive as sent.
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(2.0)
        for _, _, frame in events[:40]:
            tx.sendto(encode(frame), rx.getsockname())
        received = [decode(rx.recv(4096)) for _ in range(40)]
    finally:
        rx.close()
        tx.close()
    assert received == [e[2] for e in events[:40]]


@pytest.mark.parametrize("layout, n", [("front-back", 2), ("front-back", 4), ("ring", 5), ("arc", 3)])
def test_layouts_see_the_capture_area(layout, n):
    from kcapture.simulator.tracker import in_view

    config = SimConfig(layout=layout, n_sensors=n, motions=("arms",), duration=1.0, seed=5)
    rig = build_rig(config)
    standing = Choreography.random(np.random.default_rng(0), 1, ("arms",), 0.0, 1.0).joints([0.0])
    positions = np.array([s.T_room_from_sensor[:3, 3] for s in rig.sensors])
    assert len({s.sensor_id for s in rig.sensors}) == n
    distance = np.hypot(positions[:, 0], positions[:, 2])  # from the capture area's centre
    assert np.all((distance > 2.4) & (distance < 3.0))
    for s in rig.sensors:
        joints = apply(invert(s.T_room_from_sensor), standing)
        assert in_view(s.intrinsics, joints).all(), s.name  # a person at the centre, head to toe
        assert abs(s.intrinsics.fx - 365.5) < 10 and s.intrinsics.image_size == (512, 424)
    fx = [s.intrinsics.fx for s in rig.sensors]
    assert len(set(fx)) == n  # every unit has its own factory calibration


def test_three_people_in_a_ring_of_four():
    """People hide each other from single sensors; a ring of four still sees nearly everyone."""
    config = SimConfig(layout="ring", n_sensors=4, n_people=3, motions=("pass",), duration=10.0, seed=2)
    rig = build_rig(config)
    take = simulate_take(config, rig)
    t0 = take.capture_world_t["k0"]
    union = np.zeros(take.true_states["k0"].shape, dtype=bool)
    seen = np.zeros(take.reported["k0"].shape, dtype=bool)
    for name in rig.names:
        idx = np.clip(np.searchsorted(take.capture_world_t[name], t0), 0, len(t0) - 1)
        tracked = take.true_states[name] == TrackingState.Tracked
        assert tracked.mean() < 0.8  # each sensor alone loses a lot to the others' bodies
        union |= tracked[idx]
        seen |= take.reported[name][idx]
        frames = take.frames[name]
        assert max(f.body_count for f in frames) == 3
        for f in frames:  # one TrackingId per body in a frame
            assert len(set(f.tracking_ids.tolist())) == f.body_count
    assert union.mean() >= 0.95 and seen.mean() >= 0.99
