"""The collector over real UDP on 127.0.0.1: loss, reordering, duplicates, garbage, a silent sensor,
a clock jump, unknown ids, the address allowlist, and the sinks.

Times are scaled where the behaviour is about time (90 or 150 Hz streams, shorter silences), so the
suite stays fast; the aligner's own tests cover the 30 Hz numbers.
"""

from __future__ import annotations

import json
import socket
import struct
import threading
import time

import numpy as np
import pytest
from test_alignment import make_rig, make_streams, truth_joints

from kcapture.formats.fused import frame_from_json
from kcapture.formats.protocol import FUSED_SENSOR_ID, Frame, decode, encode
from kcapture.formats.recording import read_recording
from kcapture.fusion import make_fuser
from kcapture.live.alignment import AlignerConfig
from kcapture.live.collector import Collector, open_socket, serve
from kcapture.live.sinks import JsonlSink, ListSink, PacketRecorder, UdpSink


class Live:
    """A collector serving on 127.0.0.1 in a thread; `play` sends a schedule of datagrams."""

    def __init__(self, rig, config, sinks=(), recorder=None, fusion="mean"):
        self.sink = ListSink()
        self.collector = Collector(rig, make_fuser(fusion, rig), [self.sink, *sinks], config,
                                   clock=time.monotonic, recorder=recorder)
        self.sock = open_socket("127.0.0.1", 0)
        self.address = self.sock.getsockname()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=serve, args=(self.collector, self.sock, self.stop))
        self.thread.start()

    def play(self, schedule, sources=None, settle=0.3):
        """schedule: [(send time s, datagram, source name)], sources: name -> bound socket."""
        sources = sources or {}
        default = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        start = time.monotonic()
        for t, data, src in sorted(schedule, key=lambda x: x[0]):
            wait = start + t - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            sources.get(src, default).sendto(data, self.address)
        default.close()
        time.sleep(settle)

    def close(self):
        self.stop.set()
        self.thread.join()
        self.sock.close()
        self.collector.flush()
        for s in self.collector.sinks:
            s.close()
        return self.collector.stats()


def schedule_of(streams, t0=None, drop=None):
    """Send times from the streams' arrival times, relative to the first."""
    items = [(a, encode(f), name, f) for name, fs in streams.items() for a, f, _ in fs
             if drop is None or not drop(name, f)]
    t0 = min(a for a, *_ in items) if t0 is None else t0
    return [(a - t0, data, name) for a, data, name, _ in items]


def main_times_inside(streams, fps):
    """The main sensor's frame times, without the first and last (start-up and end effects)."""
    t = np.array([t for _, _, t in streams["k0"]])
    return t[1:-1], (t[1] - 0.5 / fps, t[-2] + 0.5 / fps)


def check_fused_against_truth(frames, rig, t_range, tol=0.01, sources=None, allow_empty=False):
    """Every fused frame in t_range has one body within tol (m, mean over joints) of the truth
    (or none, when allowed: every sensor's frame for it was lost). Returns the frames checked."""
    checked = 0
    for fr in frames:
        if not t_range[0] <= fr.t <= t_range[1]:
            continue
        if allow_empty and not fr.bodies:
            continue
        assert len(fr.bodies) == 1, (fr.frame, fr.t)
        b = fr.bodies[0]
        err = np.linalg.norm(b.joints - truth_joints(np.array(fr.t))[0], axis=-1)
        assert np.nanmean(err) < tol, (fr.frame, np.nanmean(err))
        if sources is not None:
            assert set(b.sources) == set(sources(fr.t)), (fr.t, b.sources)
        checked += 1
    return checked


def test_loss_reordering_and_duplicates(tmp_path):
    fps = 90.0
    rig = make_rig(3)
    streams = make_streams(rig, duration=2.0, fps=fps, jitter=0.004, seed=1)
    rng = np.random.default_rng(0)
    schedule = schedule_of(streams, drop=lambda name, f: rng.random() < 0.2)
    dups = [(t + rng.uniform(0.001, 0.03), data, name) for t, data, name in schedule if rng.random() < 0.1]
    sent = {name: sum(1 for *_, n in schedule if n == name) for name in rig.sensors}
    live = Live(rig, AlignerConfig(fps=fps, latency_s=0.3), sinks=[JsonlSink(tmp_path / "out.jsonl")])
    live.play(schedule + dups)
    stats = live.close()
    for name in rig.sensors:
        r = stats.sensors[name]
        n_dup = sum(1 for *_, n in dups if n == name)
        assert r.received == sent[name] + n_dup
        assert r.dropped["duplicate"] == n_dup
    assert stats.malformed == {} and stats.unknown_sensor == {}
    frames = live.sink.frames
    main_t, t_range = main_times_inside(streams, fps)
    # A tick is empty only when all three frames for it were lost (0.2^3 of the ticks).
    assert check_fused_against_truth(frames, rig, t_range, allow_empty=True) > 0.97 * len(main_t)
    # Ticks follow the main sensor's 90 Hz grid, lost main frames included.
    times = np.array([f.t for f in frames if t_range[0] <= f.t <= t_range[1]])
    assert np.allclose(times, main_t, atol=1e-5)
    lines = (tmp_path / "out.jsonl").read_text().splitlines()
    assert len(lines) == len(frames)
    for line in lines:
        json.loads(line)  # strict JSON, no NaN
        frame_from_json(line)


def _garbage(rng, valid: bytes) -> list[tuple[bytes, str | None]]:
    """Malformed datagrams with the reason each must be counted under (None: random bytes)."""
    nan = bytearray(valid)
    struct.pack_into("<f", nan, 24 + 8, float("nan"))
    bad_state = bytearray(valid)
    bad_state[-1] = 7
    bad_version = bytearray(valid)
    bad_version[4] = 9
    bad_kind = bytearray(valid)
    bad_kind[5] = 5
    many = bytearray(valid)
    many[20] = 7
    return [(bytes(rng.integers(0, 256, rng.integers(1, 400), dtype=np.uint8)), "bad_magic_or_length"),
            (valid[:rng.integers(1, len(valid) - 1)], "bad_length"), (bytes(nan), "non_finite"),
            (bytes(bad_state), "bad_state"), (bytes(bad_version), "bad_version"),
            (bytes(bad_kind), "bad_kind"), (bytes(many), "too_many_bodies"), (b"KCAP", "bad_length")]


def test_flood_of_garbage_between_valid_packets():
    fps = 90.0
    rig = make_rig(2)
    streams = make_streams(rig, duration=1.5, fps=fps, seed=2)
    schedule = schedule_of(streams)
    rng = np.random.default_rng(3)
    junk, expected = [], {}
    for t, data, name in schedule:
        for g, reason in _garbage(rng, data):
            if reason == "bad_magic_or_length" and g[:4] == b"KCAP":
                continue
            junk.append((t + rng.uniform(0, 1 / fps), g, name))
            if reason == "bad_magic_or_length":
                reason = "bad_length" if len(g) < 24 else "bad_magic"
            expected[reason] = expected.get(reason, 0) + 1
    live = Live(rig, AlignerConfig(fps=fps, latency_s=0.3))
    live.play(schedule + junk)
    stats = live.close()
    assert stats.malformed == expected
    assert stats.datagrams == len(schedule) + len(junk)
    assert all(stats.sensors[n].received == len(streams[n]) for n in rig.sensors)
    main_t, t_range = main_times_inside(streams, fps)
    checked = check_fused_against_truth(live.sink.frames, rig, t_range, sources=lambda t: (0, 1))
    assert checked == len(main_t)


def test_sensor_stops_for_3s_scaled_and_returns():
    # 150 Hz and a 0.2 s inactivity timeout: five times faster than 30 Hz and 1 s.
    fps, scale = 150.0, 5.0
    rig = make_rig(2)
    streams = make_streams(rig, duration=6.0 / scale, fps=fps, seed=4)
    gap = (100.0 + 1.0 / scale, 100.0 + 4.0 / scale)
    live = Live(rig, AlignerConfig(fps=fps, latency_s=0.05, inactive_after_s=1.0 / scale))
    live.play(schedule_of(streams, drop=lambda name, f: name == "k1" and gap[0] <= f.timestamp_us * 1e-6
                          + rig.sensors["k1"].time_offset < gap[1]))
    stats = live.close()
    frames = live.sink.frames
    during = [f for f in frames if gap[0] + 0.02 < f.t < gap[1] - 0.02]
    assert len(during) == pytest.approx((gap[1] - gap[0] - 0.04) * fps, abs=3)
    assert all(f.bodies and f.bodies[0].sources == (0,) for f in during)
    after = [f for f in frames if gap[1] + 0.02 < f.t < 100.0 + 6.0 / scale - 0.02]
    assert after and all(f.bodies[0].sources == (0, 1) for f in after)
    assert stats.ticks_by_reason["deadline"] > 0 and stats.sensors["k1"].used > 0


def test_clock_jump_of_5s_on_one_sensor():
    fps = 90.0
    rig = make_rig(2)
    streams = make_streams(rig, duration=1.5, fps=fps, seed=5)
    jumped = [(a, Frame(f.sensor_id, f.seq, f.timestamp_us + (5_000_000 if f.seq >= 1050 else 0),
                        f.kind, f.tracking_ids, f.positions, f.states), t) for a, f, t in streams["k1"]]
    live = Live(rig, AlignerConfig(fps=fps, latency_s=0.3))
    live.play(schedule_of({**streams, "k1": jumped}))
    stats = live.close()
    assert stats.sensors["k1"].resyncs == 1
    main_t, t_range = main_times_inside(streams, fps)
    checked = check_fused_against_truth(live.sink.frames, rig, t_range, sources=lambda t: (0, 1))
    assert checked == len(main_t)


def _second_loopback():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.2", 0))
    except OSError:
        s.close()
        pytest.skip("127.0.0.2 is not usable as a source address here")
    return s


def test_unknown_sensor_and_address_allowlist(tmp_path):
    fps = 90.0
    rig = make_rig(2, address={"k0": ["127.0.0.1"], "k1": ["127.0.0.1"]})
    streams = make_streams(rig, duration=1.0, fps=fps, seed=6)
    stranger = [(a, Frame(7, f.seq, f.timestamp_us, f.kind, f.tracking_ids, f.positions, f.states), t)
                for a, f, t in streams["k1"]]
    schedule = schedule_of({**streams, "stranger": stranger})
    other = _second_loopback()
    recorder = PacketRecorder(tmp_path / "rx.kcrec")
    live = Live(rig, AlignerConfig(fps=fps, latency_s=0.3), recorder=recorder)
    live.play(schedule, sources={"k1": other})  # k1's frames come from 127.0.0.2: not allowed
    stats = live.close()
    recorder.close()
    other.close()
    n = len(streams["k1"])
    assert stats.unknown_sensor == {7: n}
    assert stats.address == {"127.0.0.2": n}
    assert stats.sensors["k1"].dropped["address"] == n and stats.sensors["k1"].used == 0
    assert all(b.sources == (0,) for f in live.sink.frames for b in f.bodies)
    # The recording holds every datagram from an allowed address (the unknown id's included).
    records = list(read_recording(tmp_path / "rx.kcrec"))
    assert len(records) == len(streams["k0"]) + n
    assert sorted({decode(d).sensor_id for _, d in records}) == [0, 7]


def test_udp_sink_streams_fused_datagrams():
    fps = 90.0
    rig = make_rig(2)
    streams = make_streams(rig, duration=0.5, fps=fps, seed=7)
    sub = open_socket("127.0.0.1", 0)
    sub.settimeout(2.0)
    live = Live(rig, AlignerConfig(fps=fps, latency_s=0.3), sinks=[UdpSink(*sub.getsockname())])
    live.play(schedule_of(streams))
    live.close()
    frames = live.sink.frames
    got = []
    for _ in frames:
        got.append(decode(sub.recv(4096)))
    sub.close()
    assert [g.seq for g in got] == [f.frame for f in frames]
    for g, f in zip(got, frames):
        assert g.sensor_id == FUSED_SENSOR_ID and g.timestamp_us == round(f.t * 1e6)
        if f.bodies:
            ok = f.bodies[0].state > 0
            assert np.allclose(g.positions[0][ok], f.bodies[0].joints[ok], atol=1e-6)
            assert np.array_equal(g.states[0], f.bodies[0].state)
