"""The collector: datagrams in, fused frames out (paper sec. 3 and 4.2).

`Collector` is the socket-free pipeline shared by `kcapture run` (live) and `kcapture fuse`
(offline): checks and decodes each datagram, drops and counts the bad ones by reason, aligns the
frames in time (`kcapture.live.alignment`), maps them into the world frame, fuses and writes to the sinks.
`serve` is the thin UDP loop around it: one socket, arrival times from the monotonic clock.

Drop reasons: every `ProtocolError.reason` (malformed), `unknown_sensor`, `address` (source outside
`sensors.<id>.address`), `duplicate` (a seq seen before), and from the aligner `late` and `clock`.
"""

from __future__ import annotations

import logging
import math
import select
import socket
import struct
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Final

import numpy as np

from kcapture.formats.protocol import (
    AUTH_FLAG,
    AUTH_FLAG_OFFSET,
    AUTH_TAG_SIZE,
    MAX_DATAGRAM,
    ProtocolError,
    decode,
    seq_delta,
    split_tag,
    verify_tag,
)
from kcapture.formats.rig import Rig
from kcapture.fusion import Fuser, SensorView
from kcapture.live.alignment import RESTART_S, Aligner, AlignerConfig, Tick
from kcapture.live.clock import ClockHealth
from kcapture.skeleton import TrackingState

log = logging.getLogger(__name__)

RECENT_LATENCIES: Final = 100_000  # latencies kept for the percentiles: the last hour at 30 Hz

DUP_WINDOW = 1024  # seq numbers remembered per sensor for duplicate detection
RCVBUF_BYTES = 8 * 1024 * 1024  # asked of the kernel; absorbs bursts while a tick is being fused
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


def tick_views(tick: Tick, rig: Rig) -> list[SensorView]:
    """The tick's frames as SensorViews in the world frame, in rig order; NotTracked joints are NaN.

    All sensors' bodies are mapped in one batch (B_total, 25, 3): a tick costs a few numpy calls,
    not a few per sensor.
    """
    names = list(tick.frames)
    if not names:
        return []
    frames = [tick.frames[n] for n in names]
    counts = [f.body_count for f in frames]
    T = np.stack([rig.sensors[n].T_world_from_sensor for n in names])
    T = T[np.repeat(np.arange(len(names)), counts)]
    positions = np.concatenate([f.positions for f in frames])
    states = np.concatenate([f.states for f in frames])
    joints = positions @ np.swapaxes(T[:, :3, :3], 1, 2) + T[:, None, :3, 3]  # transforms.apply, batched
    joints[states == TrackingState.NotTracked] = np.nan
    views, k = [], 0
    for name, frame, n in zip(names, frames, counts):
        s = rig.sensors[name]
        view = _new(SensorView)  # SensorView(...) without the frozen dataclass __init__: the same fields
        view.__dict__.update(sensor_id=s.sensor_id, name=name, t=tick.frame_t[name],
                             tracking_ids=frame.tracking_ids, joints=joints[k:k + n], states=frame.states,
                             T_world_from_sensor=s.T_world_from_sensor)
        views.append(view)
        k += n
    return views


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

    def __post_init__(self):
        self.aligner = Aligner(self.rig, self.config)
        self._by_id = {s.sensor_id: s for s in self.rig.sensors.values()}
        self._allowed_any = (set().union(*(s.address for s in self.rig.sensors.values()))
                             if all(s.address for s in self.rig.sensors.values()) else None)
        self._seq = {name: _SeqWindow() for name in self.rig.sensors}
        self._restart_frames = int(RESTART_S * self.config.fps)
        self.datagrams = 0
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
        `source` (None: no address check, as offline) and UDP `port`. Returns the number of fused
        frames written."""
        self.datagrams += 1
        arrival_s = arrival_us * 1e-6
        if len(data) > AUTH_FLAG_OFFSET and data[AUTH_FLAG_OFFSET] & AUTH_FLAG:
            body, tag = split_tag(data)
        else:  # what split_tag returns for an untagged datagram, without the call
            body, tag = data, None
        try:
            frame = decode(body)
        except ProtocolError as e:
            frame, reason = None, e.reason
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
            fused = self.fuser.step(tick.index, tick.t, tick_views(tick, self.rig))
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
                              pct(self.processing, 50), pct(self.processing, 99), self.failed_sinks)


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
    """A bound UDP socket with a large receive buffer; port 0 picks a free port."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
    sock.bind((host, port))
    return sock


# Linux: the kernel stamps each datagram on arrival (CLOCK_REALTIME, struct timespec of two int64).
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC = struct.Struct("qq")


def _enable_kernel_stamps(sock: socket.socket) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


def serve(collector: Collector, sock: socket.socket, stop: threading.Event | None = None,
          frames: int | None = None, duration_s: float | None = None,
          on_status: Callable[[], None] | None = None, status_every_s: float = 0.5,
          poll_s: float = 0.002) -> None:
    """Receive on `sock` until `stop` is set, `frames` fused frames were written or `duration_s`
    passed. `on_status` is called about every `status_every_s` (the status line).

    Arrival times are the kernel's receive stamps where available (Linux), so time spent queued in
    the socket while a tick is being fused counts in the latency; they never go back before an
    earlier arrival or poll, so a replay of the recorded arrivals takes the same decisions.
    Ctrl-C propagates; the caller flushes and closes.
    """
    stop = stop or threading.Event()
    # Non-blocking: the socket is drained datagram after datagram without the poll() that a socket
    # timeout costs before every recv; poll() waits only when it is empty.
    sock.setblocking(False)
    poller = select.poll()
    poller.register(sock, select.POLLIN)
    wait, poll_ms = poller.poll, max(1, round(poll_s * 1000))
    stamps = _enable_kernel_stamps(sock)
    offset_ns = time.time_ns() - time.monotonic_ns()
    start = last_status = time.monotonic()
    floor_us = 0
    size = MAX_DATAGRAM + AUTH_TAG_SIZE + 1
    recvmsg, recvfrom, feed, monotonic, monotonic_ns = (sock.recvmsg, sock.recvfrom, collector.feed,
                                                        time.monotonic, time.monotonic_ns)
    sol, kind_ns, unpack = socket.SOL_SOCKET, _SO_TIMESTAMPNS, _TIMESPEC.unpack_from
    stamp_size = _TIMESPEC.size
    while not stop.is_set():
        try:
            if stamps:
                data, ancillary, _, addr = recvmsg(size, 64)
                arrival = monotonic_ns() // 1000  # now_us()
                for level, kind, payload in ancillary:  # the kernel's stamp, if any
                    if level == sol and kind == kind_ns and len(payload) >= stamp_size:
                        sec, nsec = unpack(payload)
                        arrival = min(arrival, (sec * 1_000_000_000 + nsec - offset_ns) // 1000)
                        break
            else:
                data, addr = recvfrom(size)
                arrival = monotonic_ns() // 1000
            if arrival > floor_us:
                floor_us = arrival
            feed(data, floor_us, addr[0], addr[1])
        except BlockingIOError:
            if not wait(poll_ms):
                floor_us = max(floor_us, int(monotonic() * 1e6))
                collector.poll(floor_us * 1e-6)
        if frames is not None and collector.fused >= frames:
            return
        now = monotonic()
        if duration_s is not None and now - start >= duration_s:
            return
        if now - last_status >= status_every_s:
            last_status = now
            offset_ns = time.time_ns() - time.monotonic_ns()  # follows NTP adjustments
            if on_status is not None:
                on_status()
