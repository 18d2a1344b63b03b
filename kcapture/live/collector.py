"""The collector: datagrams in, fused frames out (paper sec. 3 and 4.2).

`Collector` is the socket-free pipeline shared by `kcapture run` (live) and `kcapture fuse`
(offline): checks and decodes each datagram, drops and counts the bad ones by reason, aligns the
frames in time (`kcapture.live.alignment`), maps them into the world frame, fuses and writes to the sinks.
`serve` is the thin UDP loop around it: one socket, arrival times from the monotonic clock.

Drop reasons: every `ProtocolError.reason` (malformed), `unknown_sensor`, `address` (source outside
`sensors.<id>.address`), `duplicate` (a seq seen before), and from the aligner `late` and `clock`.
"""

from __future__ import annotations

import errno
import logging
import math
import os
import select
import socket
import struct
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Final

import numpy as np

from kcapture.formats.protocol import (
    AUTH_FLAG,
    AUTH_FLAG_OFFSET,
    AUTH_TAG_SIZE,
    MAX_DATAGRAM,
    SLOT_SIZE,
    ProtocolError,
    decode,
    decode_rows,
    seq_delta,
    split_tag,
    verify_tag,
)
from kcapture.formats.rig import Rig
from kcapture.fusion import Fuser, SensorView
from kcapture.live.alignment import RESTART_S, Aligner, AlignerConfig, Tick
from kcapture.live.clock import ClockHealth
from kcapture.skeleton import MAX_BODIES, N_JOINTS, TrackingState

log = logging.getLogger(__name__)

RECENT_LATENCIES: Final = 100_000  # latencies kept for the percentiles: the last hour at 30 Hz

DUP_WINDOW = 1024  # seq numbers remembered per sensor for duplicate detection
# Asked of the kernel (the kernel doubles it, for its bookkeeping): absorbs bursts while a tick is
# fused or the collector is descheduled. Granted whole with CAP_NET_ADMIN (64 MB: 15,000 datagrams
# of 2 kB, 0.25 s at 60,000/s), else up to net.core.rmem_max.
RCVBUF_BYTES = 32 * 1024 * 1024
RING_SLOTS = 128  # datagrams read from the socket per receive at most, and fed as one batch
# Per-source counters are bounded: a flood from forged source addresses (or sensor ids) counts the
# first MAX_COUNTED_KEYS by name and the rest in one "other" bucket; a report line names at most
# REPORT_KEYS of them.
MAX_COUNTED_KEYS = 64
# Refused datagrams (malformed, unknown sensor, duplicate) the recorder keeps, for the diagnosis of
# a sender; beyond them a flood is counted but not written.
MAX_RECORDED_REFUSED = 10_000
REPORT_KEYS = 8
OTHER_ADDRESSES = "other addresses"
OTHER_IDS = -1  # the unknown_sensor key of the ids beyond MAX_COUNTED_KEYS


def count_capped(counter: Counter, key, other) -> None:
    """`counter[key] += 1`, or `counter[other] += 1` once the counter holds MAX_COUNTED_KEYS keys."""
    if key in counter or len(counter) < MAX_COUNTED_KEYS:
        counter[key] += 1
    else:
        counter[other] += 1


def _capped_items(items: dict, other, name_other: str) -> str:
    """`key (count)` for the REPORT_KEYS largest counts, then the rest summed."""
    named = sorted(((k, v) for k, v in items.items() if k != other), key=lambda kv: (-kv[1], str(kv[0])))
    rest = sum(v for _, v in named[REPORT_KEYS:]) + items.get(other, 0)
    text = ", ".join(f"{k} ({v})" for k, v in named[:REPORT_KEYS])
    return text + f"{', ' if text else ''}{name_other} ({rest})" if rest else text


def tick_views(tick: Tick, rig: Rig, poses: RigPoses | None = None) -> list[SensorView]:
    """The tick's frames as SensorViews in the world frame, in rig order; NotTracked joints are NaN.

    Frames decoded by `Collector.feed_batch` carry their world-frame joints already (mapped for the
    whole batch at once); the others are mapped here with the same arithmetic (`RigPoses.to_world`).
    `poses`: `RigPoses(rig)`, computed once by a caller that maps many ticks.
    """
    frames = tick.frames
    if not frames:
        return []
    poses = poses or RigPoses(rig)
    views = []
    frame_t, sensors = tick.frame_t, poses.sensors
    for name, frame in frames.items():
        joints = frame.__dict__.get(_WORLD)
        if joints is None:
            joints = poses.frame_world(name, frame)
        s = sensors[name]
        view = _new(SensorView)  # SensorView(...) without the frozen dataclass __init__: the same fields
        view.__dict__.update(sensor_id=s.sensor_id, name=name, t=frame_t[name],
                             tracking_ids=frame.tracking_ids, joints=joints, states=frame.states,
                             T_world_from_sensor=s.T_world_from_sensor)
        views.append(view)
    return views


_WORLD: Final = "_joints_world"  # the Frame attribute (outside its fields) of its world-frame joints


class RigPoses:
    """The rig's sensor poses for mapping joints to the world frame: `index` name -> row in rig order,
    `sensors` name -> SensorCalib, `by_id` sensor_id -> row, and per row the rotation's transpose
    and the translation."""

    def __init__(self, rig: Rig):
        self.sensors = dict(rig.sensors)
        self.index = {name: i for i, name in enumerate(self.sensors)}
        T = np.stack([s.T_world_from_sensor for s in self.sensors.values()])
        self.RT = np.ascontiguousarray(np.swapaxes(T[:, :3, :3], 1, 2))  # (S, 3, 3): x_world = x @ RT + t
        # (S, 6 * 25 * 3): the translation once per coordinate of a datagram's six body slots, so
        # that it is added with long rows (a (3,) broadcast per joint is slow in numpy)
        self.t_slots = np.tile(T[:, :3, 3], MAX_BODIES * N_JOINTS)
        self.by_id = np.zeros(65536, np.intp)  # sensor_id -> row (0 for ids not in the rig)
        for name, s in self.sensors.items():
            self.by_id[s.sensor_id] = self.index[name]

    def to_world(self, positions: np.ndarray, states: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """positions (N, 6, 25, 3) sensor metres, the six body slots of N datagrams of sensors `rows`
        (N,) -> world metres (N, 6, 25, 3), NaN where `states` (N, 6, 25) is NotTracked.

        One (150, 3) x (3, 3) product per datagram (a stacked matmul), then the translation
        elementwise: a datagram's result is its own product's, whatever else is in the batch, so
        the joints do not depend on the batch boundaries (tests/test_collector.py checks it).
        """
        n = len(rows)
        with np.errstate(all="ignore"):  # the unused body slots hold stale bytes
            joints = positions.reshape(n, -1, 3) @ self.RT[rows]
            joints = (joints.reshape(n, -1) + self.t_slots[rows]).reshape(positions.shape)
        joints[states == TrackingState.NotTracked] = np.nan
        return joints

    def attach(self, frames: list, positions: np.ndarray, states: np.ndarray, sensor_ids: np.ndarray) -> None:
        """Map a `decode_rows` batch to the world frame (`to_world`) and give each of its frames
        (None: a refused row) its joints, read-only: a frame's views share them, a fuser must not
        write into them."""
        world = self.to_world(positions, states, self.by_id[sensor_ids])
        world.flags.writeable = False
        for frame, w in zip(frames, world):
            if frame is not None:
                frame.__dict__[_WORLD] = w[:len(frame.tracking_ids)]

    def frame_world(self, name: str, frame) -> np.ndarray:
        """One Frame's world-frame joints (B, 25, 3), as `to_world` maps them in a batch."""
        n = len(frame.tracking_ids)
        positions = np.zeros((1, MAX_BODIES, N_JOINTS, 3))
        states = np.zeros((1, MAX_BODIES, N_JOINTS), np.uint8)
        positions[0, :n], states[0, :n] = frame.positions, frame.states
        return self.to_world(positions, states, np.array([self.index[name]]))[0, :n]

    def attach_one(self, name: str, frame) -> None:
        """`attach` for one frame of sensor `name` (decoded alone)."""
        joints = self.frame_world(name, frame)
        joints.flags.writeable = False
        frame.__dict__[_WORLD] = joints


_new = object.__new__


@dataclass(frozen=True)
class SensorReport:
    """What happened to one sensor's datagrams."""

    received: int  # decoded frames with this sensor id (duplicates and late ones included)
    dropped: dict[str, int]  # reason -> count: address, duplicate, late, clock, implausible
    used: int  # frames that went into a fused tick
    resyncs: int
    active: bool
    clock: ClockHealth | None = None  # the aligner's view of the sensor's clock (kcapture.live.clock)


@dataclass(frozen=True)
class CollectorStats:
    """A snapshot of the collector's counters; latencies in seconds (NaN when none), over the last
    RECENT_LATENCIES fused frames."""

    datagrams: int
    malformed: dict[str, int]  # ProtocolError.reason -> count
    unknown_sensor: dict[int, int]  # sensor id -> count
    address: dict[str, int]  # source address -> count (dropped by the allowlist)
    sensors: dict[str, SensorReport]
    fused: int
    ticks_by_reason: dict[str, int]
    latency_p50_s: float
    latency_p99_s: float
    processing_p50_s: float  # from the moment a tick was due to its output (beyond the alignment wait)
    processing_p99_s: float
    failed_sinks: dict[str, str] = field(default_factory=dict)  # sink -> the error that disabled it
    overflow: int = 0  # datagrams the kernel dropped before the collector read them (socket buffer full)

    @property
    def dropped_total(self) -> int:
        return (sum(self.malformed.values()) + sum(self.unknown_sensor.values()) + sum(self.address.values())
                + sum(sum(r.dropped.values()) for r in self.sensors.values()))

    def report(self) -> str:
        """A few lines for stderr."""
        lines = [f"datagrams {self.datagrams}, fused frames {self.fused} "
                 f"({', '.join(f'{k} {v}' for k, v in sorted(self.ticks_by_reason.items())) or 'none'})"]
        for name, r in self.sensors.items():
            drops = ", ".join(f"{k} {v}" for k, v in sorted(r.dropped.items()) if v) or "none"
            lines.append(f"  {name}: received {r.received}, used {r.used}, dropped: {drops}"
                         + (f", clock re-syncs {r.resyncs}" if r.resyncs else "")
                         + (f", clock: {r.clock.summary()}" if r.clock and r.clock.summary() else ""))
        if self.malformed:
            lines.append("  malformed: " + ", ".join(f"{k} {v}" for k, v in sorted(self.malformed.items())))
        if self.unknown_sensor:
            lines.append("  unknown sensor ids: "
                         + _capped_items(self.unknown_sensor, OTHER_IDS, "other ids"))
        if self.address:
            lines.append("  outside the address allowlist: "
                         + _capped_items(self.address, OTHER_ADDRESSES, OTHER_ADDRESSES))
        if self.overflow:
            lines.append(f"  socket buffer full: {self.overflow} datagrams dropped by the kernel before "
                         "the collector read them")
        if self.failed_sinks:
            lines.append("  sinks disabled after an error: " + "; ".join(
                f"{k}: {v}" for k, v in self.failed_sinks.items()))
        if math.isnan(self.latency_p50_s):
            return "\n".join(lines)
        lines.append(f"  latency p50 {self.latency_p50_s * 1e3:.1f} ms, "
                     f"p99 {self.latency_p99_s * 1e3:.1f} ms "
                     f"(from the last packet a tick needed); beyond the alignment wait p50 "
                     f"{self.processing_p50_s * 1e3:.2f} ms, p99 {self.processing_p99_s * 1e3:.2f} ms")
        return "\n".join(lines)


class _SeqWindow:
    """The (seq, timestamp_us) pairs seen recently by one sensor, to tell duplicates from new frames:
    a duplicate repeats both (a sender that restarted reuses seq numbers with a new clock, and a
    forged seq must not make the real frame with that seq a "duplicate")."""

    def __init__(self):
        self.newest: int | None = None
        self.seen: set[tuple[int, int]] = set()

    def is_duplicate(self, seq: int, restart_frames: int, timestamp_us: int = 0) -> bool:
        key = (seq, timestamp_us)
        if self.newest is None or abs(seq_delta(seq, self.newest)) > restart_frames:
            self.newest, self.seen = seq, {key}
            return False
        if key in self.seen:
            return True
        self.seen.add(key)
        if seq_delta(seq, self.newest) > 0:
            self.newest = seq
        if len(self.seen) > 2 * DUP_WINDOW:  # bounded, even under a flood of forged timestamps
            self.seen = {k for k in self.seen if 0 <= seq_delta(self.newest, k[0]) < DUP_WINDOW // 2}
            if len(self.seen) > DUP_WINDOW:
                self.seen = {key}
        return False


@dataclass
class Collector:
    """Datagrams -> checks -> alignment -> world frame -> fusion -> sinks.

    clock: seconds on the same clock as the arrival times, read when a fused frame has been written
    (for latency); None offline, where latencies are not measured. recorder: called with
    (arrival_us, datagram) for every datagram from an allowed address (malformed ones included).
    The address allowlist of a sensor applies to its decoded frames; a malformed datagram or an
    unknown id is dropped by address only when every sensor has an allowlist (their union).
    """

    rig: Rig
    fuser: Fuser
    sinks: Sequence = ()
    config: AlignerConfig = field(default_factory=AlignerConfig)
    clock: Callable[[], float] | None = None
    recorder: Callable[[int, bytes], None] | None = None  # every accepted datagram, refused ones capped
    max_frames: int | None = None  # write no more fused frames than this
    # Studio checks (kcapture run --studio): with a key, only datagrams with a valid auth tag and a
    # seq not older than DUP_WINDOW frames count ("auth", "replay"); `agents` maps an agent's
    # (source IP, source port) to its sensor id, another id from there is refused ("agent").
    auth_key: bytes | None = None
    agents: dict[tuple[str, int], int] | None = None
    on_tick: Callable[[Tick], None] | None = None  # a probe: called with every tick before it is fused

    def __post_init__(self):
        self.aligner = Aligner(self.rig, self.config)
        self._poses = RigPoses(self.rig)
        self._by_id = {s.sensor_id: s for s in self.rig.sensors.values()}
        self._allowed_any = (set().union(*(s.address for s in self.rig.sensors.values()))
                             if all(s.address for s in self.rig.sensors.values()) else None)
        self._seq = {name: _SeqWindow() for name in self.rig.sensors}
        self._restart_frames = int(RESTART_S * self.config.fps)
        self.datagrams = 0
        self.overflow = 0  # set by serve from the kernel's drop count (SO_RXQ_OVFL)
        self.malformed: Counter = Counter()
        self.unknown: Counter = Counter()
        self.address: Counter = Counter()
        self.received: Counter = Counter()
        self.dropped: dict[str, Counter] = {name: Counter() for name in self.rig.sensors}
        self.ticks_by_reason: Counter = Counter()
        self.fused = 0
        self._failed_sinks: dict[int, tuple[str, str]] = {}
        self.refused_recorded = 0
        self.refused_not_recorded = 0  # refused datagrams left out of the recording (over the cap)
        self.latencies = RecentValues()
        self.processing = RecentValues()

    def feed(self, data: bytes, arrival_us: int, source: str | None = None, port: int | None = None) -> int:
        """One datagram that arrived at `arrival_us` (collector clock, microseconds) from address
        `source` (None: no address check, as offline) and UDP `port`: the decisions `feed_batch`
        takes for it in a batch. Returns the number of fused frames written."""
        return self._feed_one(data, arrival_us, source, port)

    def _feed_one(self, data: bytes, arrival_us: int, source: str | None, port: int | None) -> int:
        """One datagram decoded alone (`decode` names the reason of a malformed one), its joints
        mapped to the world frame as `feed_batch` maps a batch's."""
        if len(data) > AUTH_FLAG_OFFSET and data[AUTH_FLAG_OFFSET] & AUTH_FLAG:
            body, tag = split_tag(data)
        else:  # what split_tag returns for an untagged datagram, without the call
            body, tag = data, None
        try:
            frame, reason = decode(body), None
        except ProtocolError as e:
            frame, reason = None, e.reason
        if frame is not None and frame.sensor_id in self._by_id:
            self._poses.attach_one(self._by_id[frame.sensor_id].name, frame)
        return self._accept(frame, reason, data, tag, arrival_us, source, port)

    def feed_batch(self, rows: np.ndarray, lengths: Sequence[int], arrivals_us: Sequence[int],
                   sources: Sequence[str] | None = None, ports: Sequence[int] | None = None) -> int:
        """Datagrams in arrival order, row k of `rows` (N, SLOT_SIZE) uint8 holding `lengths[k]` bytes
        that arrived at `arrivals_us[k]` from `sources[k]`, `ports[k]` (None: no address check):
        the same decisions as `feed` on each in turn, whatever the batch boundaries, with the decoding
        done for the whole batch at once (`decode_rows`, then the world frame); a row it refuses, or of
        an id not in the rig, goes through `decode`, which names the reason. Returns the number of
        fused frames written."""
        count = len(lengths)
        if not count:
            return 0
        rows = rows[:count]
        frames, tagged, sensor_ids, positions, states = decode_rows(rows, lengths)
        # every row's bodies in the world frame at once (the rows refused or of unknown ids are not used)
        self._poses.attach(frames, positions, states, sensor_ids)
        lengths = list(lengths)
        arrivals = [int(a) for a in arrivals_us]
        need_data = self.recorder is not None or bool(self.agents) or self.auth_key is not None
        accept, by_id, written = self._accept, self._by_id, 0
        for k, frame in enumerate(frames):
            source = sources[k] if sources is not None else None
            port = ports[k] if ports is not None else None
            if frame is None or frame.sensor_id not in by_id:  # malformed or unknown: the general path
                written += self._feed_one(rows[k, :lengths[k]].tobytes(), arrivals[k], source, port)
                continue
            if need_data:
                data = rows[k, :lengths[k]].tobytes()
                tag = data[-AUTH_TAG_SIZE:] if tagged[k] else None
            else:
                data = tag = None
            written += accept(frame, None, data, tag, arrivals[k], source, port)
        return written

    def _accept(self, frame, reason: str | None, data: bytes | None, tag: bytes | None, arrival_us: int,
                source: str | None, port: int | None) -> int:
        """The checks after decoding (`frame`, or None and the malformed `reason`), then the aligner.
        `data` (the datagram, for the recorder and the studio checks) may be None when neither is on."""
        self.datagrams += 1
        arrival_s = arrival_us * 1e-6
        sensor = self._by_id.get(frame.sensor_id) if frame is not None else None
        if source is not None and (sensor.address if sensor is not None else self._allowed_any):
            allowed = sensor.address if sensor is not None else self._allowed_any
            if source not in allowed:
                count_capped(self.address, source, OTHER_ADDRESSES)
                if sensor is not None:
                    self.dropped[sensor.name]["address"] += 1
                return self._advance(arrival_s)
        if frame is None:
            self._record(arrival_us, data, refused=True)
            self.malformed[reason] += 1
            return self._advance(arrival_s)
        if sensor is None:
            self._record(arrival_us, data, refused=True)
            count_capped(self.unknown, frame.sensor_id, OTHER_IDS)
            return self._advance(arrival_s)
        name = sensor.name
        if self.agents or self.auth_key is not None:
            refusal = self._studio_refusal(data, tag, frame, name, source, port)
            if refusal is not None:
                self._record(arrival_us, data, refused=True)
                self.dropped[name][refusal] += 1
                return self._advance(arrival_s)
        self.received[name] += 1
        if self._seq[name].is_duplicate(frame.seq, self._restart_frames, frame.timestamp_us):
            self._record(arrival_us, data, refused=True)
            self.dropped[name]["duplicate"] += 1
            return self._advance(arrival_s)
        if self.recorder is not None:
            self._record(arrival_us, data, refused=False)
        ticks = self.aligner.push(name, frame, arrival_s)
        return self._handle(ticks) if ticks else 0

    def feed_records(self, records: Iterable[tuple[int, bytes]], batch: int = 256) -> int | None:
        """`feed` every (arrival_us, datagram) of `records` in order, `batch` at a time through
        `feed_batch` (the same decisions); returns the last arrival_us (None when there was none)."""
        rows = np.empty((batch, SLOT_SIZE), np.uint8)
        lengths: list[int] = []
        arrivals: list[int] = []
        last = None
        for arrival_us, data in records:
            last = arrival_us
            size = len(data)
            if size > SLOT_SIZE:  # longer than any datagram a live receive reads: the general path
                self.feed_batch(rows, lengths, arrivals)
                lengths, arrivals = [], []
                self._feed_one(data, arrival_us, None, None)
                continue
            rows[len(lengths), :size] = np.frombuffer(data, np.uint8)
            lengths.append(size)
            arrivals.append(arrival_us)
            if len(lengths) == batch:
                self.feed_batch(rows, lengths, arrivals)
                lengths, arrivals = [], []
        self.feed_batch(rows, lengths, arrivals)
        return last

    def _advance(self, arrival_s: float) -> int:
        ticks = self.aligner.advance(arrival_s)
        return self._handle(ticks) if ticks else 0

    def _studio_refusal(self, data: bytes, tag: bytes | None, frame, name: str, source: str | None,
                        port: int | None) -> str | None:
        """Why a decoded datagram of sensor `name` fails the studio checks ("agent", "auth",
        "replay"), or None (also when the collector has no key and no agents)."""
        if self.agents and source is not None:
            expected = self.agents.get((source, port))
            if expected is not None and expected != frame.sensor_id:
                return "agent"
        if self.auth_key is None:
            return None
        if tag is None or not verify_tag(data, self.auth_key):
            return "auth"
        newest = self._seq[name].newest
        if newest is not None and seq_delta(frame.seq, newest) < -DUP_WINDOW:
            return "replay"
        return None

    def _record(self, arrival_us: int, data: bytes, refused: bool) -> None:
        """To the recorder: every accepted datagram, and the first MAX_RECORDED_REFUSED refused
        ones (malformed, unknown sensor, duplicate), so a flood cannot fill the disk."""
        if self.recorder is None:
            return
        if refused:
            if self.refused_recorded >= MAX_RECORDED_REFUSED:
                self.refused_not_recorded += 1
                return
            self.refused_recorded += 1
        self.recorder(arrival_us, bytes(data))

    def poll(self, now_s: float) -> int:
        """Emit the ticks whose deadline has passed by `now_s` (no packet came)."""
        return self._handle(self.aligner.advance(now_s))

    def flush(self) -> int:
        """End of input: emit every tick still pending."""
        return self._handle(self.aligner.flush())

    def _handle(self, ticks: list[Tick]) -> int:
        if self.max_frames is not None:
            ticks = ticks[:max(0, self.max_frames - self.fused)]
        for tick in ticks:
            if self.on_tick is not None:
                self.on_tick(tick)
            fused = self.fuser.step(tick.index, tick.t, tick_views(tick, self.rig, self._poses))
            self._write(fused)
            self.fused += 1
            self.ticks_by_reason[tick.reason] += 1
            if self.clock is not None and tick.reason in ("complete", "deadline"):
                out = self.clock()
                needed = tick.ready_s if tick.reason == "complete" else tick.last_arrival_s
                if math.isfinite(needed):
                    self.latencies.append(out - needed)
                self.processing.append(out - tick.ready_s)
        return len(ticks)

    def _write(self, fused) -> None:
        """Every sink gets the frame; one that raises is disabled with a warning, the others go on."""
        for sink in self.sinks:
            if id(sink) in self._failed_sinks:
                continue
            try:
                sink.write(fused)
            except Exception as e:  # a sink's own bug or its network: not a reason to stop capturing
                name = getattr(sink, "name", None) or type(sink).__name__
                self._failed_sinks[id(sink)] = (name, f"{type(e).__name__}: {str(e)[:200]}")
                log.warning("sink %s failed at fused frame %d (%s: %s); it is disabled, the run goes on",
                            name, fused.frame, type(e).__name__, str(e)[:200])

    @property
    def failed_sinks(self) -> dict[str, str]:
        """The sinks disabled after an error: name -> the error."""
        return dict(self._failed_sinks.values())

    def stats(self) -> CollectorStats:
        track = self.aligner.stats()
        sensors = {}
        for name in self.rig.sensors:
            tr = track[name]
            dropped = {"address": self.dropped[name]["address"], "duplicate": self.dropped[name]["duplicate"],
                       "late": tr.late, "clock": tr.clock_dropped, "implausible": tr.implausible,
                       **{k: self.dropped[name][k] for k in ("auth", "replay", "agent")
                          if self.dropped[name][k]}}
            sensors[name] = SensorReport(self.received[name], dropped, tr.used, tr.resyncs, tr.active,
                                         tr.clock)

        def pct(recent: RecentValues, q):
            values = recent.values()
            return float(np.percentile(values, q)) if values else math.nan

        return CollectorStats(self.datagrams, dict(self.malformed), dict(self.unknown), dict(self.address),
                              sensors, self.fused, dict(self.ticks_by_reason),
                              pct(self.latencies, 50), pct(self.latencies, 99),
                              pct(self.processing, 50), pct(self.processing, 99), self.failed_sinks,
                              self.overflow)


class RecentValues:
    """The last `keep` values of a stream (latencies of a run that may last days) and how many were
    ever added, so that a reader can take the ones since its last look: memory stays bounded."""

    def __init__(self, keep: int = RECENT_LATENCIES):
        self.keep = keep
        self.count = 0
        self._values: list[float] = []

    def append(self, value: float) -> None:
        self._values.append(value)
        self.count += 1
        if len(self._values) > 2 * self.keep:
            del self._values[:-self.keep]

    def values(self) -> list[float]:
        """The last `keep` values (fewer at the start)."""
        return self._values[-self.keep:]

    def since(self, count: int) -> list[float]:
        """The values added after the first `count` (as many of them as are kept)."""
        n = min(self.count - count, len(self._values))
        return self._values[-n:] if n > 0 else []


def now_us() -> int:
    """The collector clock: monotonic microseconds (what recordings store as arrival_us)."""
    return time.monotonic_ns() // 1000


def open_socket(host: str, port: int) -> socket.socket:
    """A bound UDP socket with a large receive buffer (RCVBUF_BYTES where the kernel allows it: beyond
    net.core.rmem_max only with CAP_NET_ADMIN); port 0 picks a free port."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_RCVBUFFORCE, RCVBUF_BYTES)
    except OSError:  # unprivileged: the kernel caps the request at rmem_max
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
    sock.bind((host, port))
    return sock


# Linux: the kernel stamps each datagram on arrival (CLOCK_REALTIME, struct timespec of two int64),
# and with SO_RXQ_OVFL tells how many datagrams the socket dropped so far (its buffer full; u32).
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)
_SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
_TIMESPEC = struct.Struct("qq")
_CMSG_HEADER = 16  # cmsghdr on LP64: size_t cmsg_len, int level, int type
_CONTROL = 64  # control bytes per datagram: a timespec cmsg (32) and a drop-count cmsg (24)
_MSG_DONTWAIT = getattr(socket, "MSG_DONTWAIT", 0x40)


_SO_MEMINFO = getattr(socket, "SO_MEMINFO", 55)
_MEMINFO = struct.Struct("9I")  # Linux's sk_meminfo; the last: the datagrams the socket dropped


def _kernel_drops(sock: socket.socket) -> int:
    """The datagrams the kernel dropped for this socket so far (its buffer full), -1 where not told."""
    if not sys.platform.startswith("linux"):
        return -1
    try:
        return _MEMINFO.unpack(sock.getsockopt(socket.SOL_SOCKET, _SO_MEMINFO, _MEMINFO.size))[-1]
    except (OSError, struct.error):
        return -1


def _enable_kernel_stamps(sock: socket.socket) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_RXQ_OVFL, 1)
    except OSError:
        pass
    return True


class _Received:
    """What one `receive()` read: `count` datagrams in `rows[:count]` (a preallocated ring of
    RING_SLOTS rows, reused by the next receive), their lengths, kernel stamps (CLOCK_REALTIME ns, or
    -1 where none), source addresses and ports, and the socket's drop count (-1: not told)."""

    def __init__(self, slots: int):
        self.rows = np.empty((slots, SLOT_SIZE), np.uint8)
        self.size = MAX_DATAGRAM + AUTH_TAG_SIZE + 1  # one byte more than the largest valid datagram
        self.count = 0
        self.lengths: list[int] = []
        self.stamps_ns = np.full(slots, -1, np.int64)
        self.sources: list[str] = []
        self.ports: list[int] = []
        self.overflow = -1


    def arrivals(self, now_us: int, offset_ns: int, floor_us: int) -> list[int]:
        """The arrival times (collector clock, us) of what the last receive read, at `now_us` just
        after it: each the kernel's stamp (realtime, `offset_ns` = realtime - monotonic) where there
        is one and not after now, else now; never before `floor_us` or an earlier arrival."""
        if self.count <= SMALL_BATCH:
            out = []
            for stamp in self.stamps_ns[:self.count].tolist():
                arrival = now_us if stamp < 0 else min((stamp - offset_ns) // 1000, now_us)
                floor_us = arrival if arrival > floor_us else floor_us
                out.append(floor_us)
            return out
        stamps = self.stamps_ns[:self.count]
        arrivals = np.where(stamps >= 0, np.minimum((stamps - offset_ns) // 1000, now_us), now_us)
        arrivals[0] = max(arrivals[0], floor_us)
        return np.maximum.accumulate(arrivals).tolist()


class _LoopReceiver(_Received):
    """Any platform: `recvmsg_into` datagram after datagram into the ring, until the socket is empty."""

    def __init__(self, sock: socket.socket, slots: int, stamps: bool):
        super().__init__(slots)
        self._recv = sock.recvmsg_into
        self._views = [memoryview(row)[:self.size] for row in self.rows]
        self._ancillary = 64 if stamps else 0

    def receive(self) -> int:
        lengths, sources, ports, stamps = [], [], [], self.stamps_ns
        recv, ancillary, sol = self._recv, self._ancillary, socket.SOL_SOCKET
        for view in self._views:
            try:
                nbytes, anc, _, addr = recv([view], ancillary)
            except BlockingIOError:
                break
            stamp = -1
            for level, kind, payload in anc:
                if level != sol:
                    continue
                if kind == _SO_TIMESTAMPNS and len(payload) >= _TIMESPEC.size:
                    sec, nsec = _TIMESPEC.unpack_from(payload)
                    stamp = sec * 1_000_000_000 + nsec
                elif kind == _SO_RXQ_OVFL and len(payload) >= 4:
                    self.overflow = max(self.overflow, int.from_bytes(payload[:4], sys.byteorder))
            stamps[len(lengths)] = stamp
            lengths.append(nbytes)
            sources.append(addr[0])
            ports.append(addr[1])
        self.count, self.lengths, self.sources, self.ports = len(lengths), lengths, sources, ports
        return self.count


class _MmsgReceiver(_Received):
    """Linux, IPv4: one `recvmmsg` system call reads up to RING_SLOTS datagrams into the ring (no Python
    per datagram); lengths, stamps, drop counts and addresses are read with numpy from the message
    headers, control buffers and sockaddr_in buffers."""

    def __init__(self, sock: socket.socket, slots: int):
        import ctypes

        super().__init__(slots)
        c = ctypes

        class IoVec(c.Structure):
            _fields_ = [("iov_base", c.c_void_p), ("iov_len", c.c_size_t)]

        class MsgHdr(c.Structure):
            _fields_ = [("msg_name", c.c_void_p), ("msg_namelen", c.c_uint32), ("msg_iov", c.c_void_p),
                        ("msg_iovlen", c.c_size_t), ("msg_control", c.c_void_p),
                        ("msg_controllen", c.c_size_t), ("msg_flags", c.c_int)]

        class MMsgHdr(c.Structure):
            _fields_ = [("msg_hdr", MsgHdr), ("msg_len", c.c_uint)]

        libc = c.CDLL(None, use_errno=True)
        self._fn = libc.recvmmsg
        self._fn.argtypes = [c.c_int, c.c_void_p, c.c_uint, c.c_int, c.c_void_p]
        self._fn.restype = c.c_int
        self._errno = c.get_errno
        self._fd, self._slots = sock.fileno(), slots
        self._names = np.zeros((slots, 16), np.uint8)  # struct sockaddr_in
        self._control = np.zeros((slots, _CONTROL), np.uint8)
        self._iov = (IoVec * slots)()
        self._msgs = (MMsgHdr * slots)()
        for i in range(slots):
            self._iov[i].iov_base = self.rows.ctypes.data + i * SLOT_SIZE
            self._iov[i].iov_len = self.size
            h = self._msgs[i].msg_hdr
            h.msg_name = self._names.ctypes.data + 16 * i
            h.msg_iov = c.addressof(self._iov) + i * c.sizeof(IoVec)
            h.msg_iovlen = 1
            h.msg_control = self._control.ctypes.data + _CONTROL * i
        hdr = MMsgHdr.msg_hdr.offset
        fields = np.dtype({"names": ["namelen", "controllen", "len"],
                           "formats": ["u4", np.dtype(f"u{c.sizeof(c.c_size_t)}"), "u4"],
                           "offsets": [hdr + MsgHdr.msg_namelen.offset, hdr + MsgHdr.msg_controllen.offset,
                                       MMsgHdr.msg_len.offset], "itemsize": c.sizeof(MMsgHdr)})
        self._fields = np.frombuffer(self._msgs, fields)
        self._fields["namelen"] = 16
        self._fields["controllen"] = _CONTROL
        self._address_names: dict[int, str] = {}
        # the few-datagram case, read with struct (numpy's per-call cost dominates there)
        self._raw = memoryview(self._msgs).cast("B")
        self._msg_size = c.sizeof(MMsgHdr)
        self._len_at = (MMsgHdr.msg_len.offset, hdr + MsgHdr.msg_controllen.offset)
        self._reset_at = (hdr + MsgHdr.msg_namelen.offset, hdr + MsgHdr.msg_controllen.offset)
        self._size_t = struct.Struct("I" if c.sizeof(c.c_size_t) == 4 else "Q")
        self._cmsg = struct.Struct(self._size_t.format + "ii")
        self._control_raw = memoryview(self._control).cast("B")
        self._names_raw = memoryview(self._names).cast("B")

    def receive(self) -> int:
        f, dirty = self._fields, self.count  # the headers the last call filled: reset their lengths
        if dirty > SMALL_BATCH:
            f["namelen"][:dirty] = 16
            f["controllen"][:dirty] = _CONTROL
        else:
            raw, size, (name_at, ctl_at) = self._raw, self._msg_size, self._reset_at
            pack = self._size_t.pack_into
            for k in range(dirty):
                _U32.pack_into(raw, k * size + name_at, 16)
                pack(raw, k * size + ctl_at, _CONTROL)
        r = self._fn(self._fd, self._msgs, self._slots, _MSG_DONTWAIT, None)
        if r < 0:
            err = self._errno()
            if err in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR):
                r = 0
            else:
                raise OSError(err, os.strerror(err))
        self.count = r
        if not r:
            self.lengths, self.sources, self.ports = [], [], []
            return 0
        if r <= SMALL_BATCH:
            return self._receive_few(r)
        self.lengths = f["len"][:r].tolist()
        ctl = self._control[:r]
        filled = f["controllen"][:r].astype(np.int64)
        stamps = np.full(r, -1, np.int64)
        for at in (0, 32):  # the kernel writes the stamp (32 bytes) first, then the drop count
            head = ctl[:, at:at + _CMSG_HEADER].copy().view(np.int32)  # (r, 4): len (2 ints), level, type
            here = (filled >= at + _CMSG_HEADER + 4) & (head[:, 2] == socket.SOL_SOCKET)
            is_stamp = here & (head[:, 3] == _SO_TIMESTAMPNS) & (filled >= at + 32)
            if is_stamp.any():
                ts = ctl[:, at + 16:at + 32].copy().view(np.int64)
                stamps = np.where(is_stamp, ts[:, 0] * 1_000_000_000 + ts[:, 1], stamps)
            is_drops = here & (head[:, 3] == _SO_RXQ_OVFL)
            if is_drops.any():
                drops = ctl[:, at + 16:at + 20].copy().view(np.uint32)[:, 0]
                self.overflow = max(self.overflow, int(drops[is_drops].max()))
        self.stamps_ns[:r] = stamps
        names = self._names[:r]
        self.ports = (names[:, 2].astype(np.int64) * 256 + names[:, 3]).tolist()
        known, new_name = self._address_names, self._address_name
        self.sources = [known.get(a) or new_name(a) for a in names[:, 4:8].copy().view(">u4")[:, 0].tolist()]
        return r

    def _address_name(self, address: int) -> str:
        """The dotted name of an IPv4 address (host order int), remembered for the first
        ADDRESS_NAMES addresses (bounded under a flood of forged source addresses)."""
        name = socket.inet_ntoa(address.to_bytes(4, "big"))
        if len(self._address_names) < ADDRESS_NAMES:
            self._address_names[address] = name
        return name


    def _receive_few(self, r: int) -> int:
        """What `receive` reads from the headers, for a few datagrams: the same, with struct."""
        raw, ctl, names = self._raw, self._control_raw, self._names_raw
        size, (len_at, ctl_at) = self._msg_size, self._len_at
        size_t, cmsg = self._size_t.unpack_from, self._cmsg.unpack_from
        known, new_name = self._address_names, self._address_name
        sol, lengths, sources, ports = socket.SOL_SOCKET, [], [], []
        for k in range(r):
            lengths.append(_U32.unpack_from(raw, k * size + len_at)[0])
            filled, base, at, stamp = size_t(raw, k * size + ctl_at)[0], k * _CONTROL, 0, -1
            while at + _CMSG_HEADER <= filled:
                length, level, kind = cmsg(ctl, base + at)
                if length < _CMSG_HEADER:
                    break
                if level == sol and kind == _SO_TIMESTAMPNS and length >= _CMSG_HEADER + 16:
                    sec, nsec = _TIMESPEC.unpack_from(ctl, base + at + _CMSG_HEADER)
                    stamp = sec * 1_000_000_000 + nsec
                elif level == sol and kind == _SO_RXQ_OVFL and length >= _CMSG_HEADER + 4:
                    self.overflow = max(self.overflow, _U32.unpack_from(ctl, base + at + _CMSG_HEADER)[0])
                at += (length + 7) & ~7
            self.stamps_ns[k] = stamp
            port, address = _SOCKADDR_IN.unpack_from(names, 16 * k + 2)
            ports.append(port)
            sources.append(known.get(address) or new_name(address))
        self.lengths, self.sources, self.ports = lengths, sources, ports
        return r


_U32 = struct.Struct("I")
_SOCKADDR_IN = struct.Struct(">HI")  # sin_port, sin_addr (network order), after sin_family
SMALL_BATCH = 8  # at most this many datagrams: the headers are read with struct, not numpy
ADDRESS_NAMES = 4096  # source addresses whose dotted names the receiver remembers


def _receiver(sock: socket.socket, stamps: bool, slots: int = RING_SLOTS) -> _Received:
    if sys.platform.startswith("linux") and sock.family == socket.AF_INET:
        try:
            return _MmsgReceiver(sock, slots)
        except (OSError, AttributeError):  # no recvmmsg in this libc
            pass
    return _LoopReceiver(sock, slots, stamps)


def serve(collector: Collector, sock: socket.socket, stop: threading.Event | None = None,
          frames: int | None = None, duration_s: float | None = None,
          on_status: Callable[[], None] | None = None, status_every_s: float = 0.5,
          poll_s: float = 0.002) -> None:
    """Receive on `sock` until `stop` is set, `frames` fused frames were written or `duration_s`
    passed. `on_status` is called about every `status_every_s` (the status line).

    The socket is drained in batches: whatever it holds, up to RING_SLOTS datagrams, is read into a
    preallocated ring (one `recvmmsg` call on Linux) and fed with `Collector.feed_batch`; `poll()`
    waits only when the socket is empty. Arrival times are the kernel's receive stamps where available
    (Linux), so time spent queued in the socket while a tick is being fused counts in the latency;
    they never go back before an earlier arrival or poll, so a replay of the recorded arrivals takes
    the same decisions. Datagrams the kernel dropped because the socket buffer was full are counted
    (`CollectorStats.overflow`, Linux: from each datagram's `SO_RXQ_OVFL` count and, whenever the
    socket is empty, `SO_MEMINFO`). Ctrl-C propagates; the caller flushes and closes.
    """
    stop = stop or threading.Event()
    sock.setblocking(False)
    poller = select.poll()
    poller.register(sock, select.POLLIN)
    wait, poll_ms = poller.poll, max(1, round(poll_s * 1000))
    rx = _receiver(sock, _enable_kernel_stamps(sock))
    offset_ns = time.time_ns() - time.monotonic_ns()
    start = last_status = time.monotonic()
    floor_us = 0
    receive, feed_batch = rx.receive, collector.feed_batch
    monotonic, monotonic_ns = time.monotonic, time.monotonic_ns
    while not stop.is_set():
        n = receive()
        if n:
            arrivals = rx.arrivals(monotonic_ns() // 1000, offset_ns, floor_us)
            floor_us = arrivals[-1]
            if rx.overflow > collector.overflow:
                collector.overflow = rx.overflow
            feed_batch(rx.rows, rx.lengths, arrivals, rx.sources, rx.ports)
        else:  # the socket is empty: the kernel's drop count, then wait
            drops = _kernel_drops(sock)
            if drops > collector.overflow:
                collector.overflow = drops
            if not wait(poll_ms):
                floor_us = max(floor_us, int(monotonic() * 1e6))
                collector.poll(floor_us * 1e-6)
        if frames is not None and collector.fused >= frames:
            return
        now_s = monotonic()
        if duration_s is not None and now_s - start >= duration_s:
            return
        if now_s - last_status >= status_every_s:
            last_status = now_s
            offset_ns = time.time_ns() - time.monotonic_ns()  # follows NTP adjustments
            if on_status is not None:
                on_status()
