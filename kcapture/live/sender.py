"""Sending datagrams to a collector in real time: a recording replayed, or a simulated live sensor.

The schedule functions are pure (records in, (send time s, datagram) out); `send_paced` is the thin
socket layer that sleeps until each send time.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections.abc import Callable, Iterable, Iterator

from kcapture.formats.protocol import HEADER_SIZE, MAGIC, encode, seq_delta

_SENSOR_ID = struct.Struct("<H")  # header offset 6
_SEQ_TS = struct.Struct("<IQ")  # header offset 8: seq u32, timestamp_us u64


def _is_frame(data: bytes) -> bool:
    return len(data) >= HEADER_SIZE and data[:4] == MAGIC


def rewrite_header(data: bytes, sensor_id: int | None = None, seq_add: int = 0, ts_add_us: int = 0) -> bytes:
    """A datagram with its sensor_id replaced and seq/timestamp shifted; non-KCAP bytes unchanged."""
    if not _is_frame(data) or (sensor_id is None and not seq_add and not ts_add_us):
        return data
    out = bytearray(data)
    if sensor_id is not None:
        _SENSOR_ID.pack_into(out, 6, sensor_id)
    seq, ts = _SEQ_TS.unpack_from(out, 8)
    _SEQ_TS.pack_into(out, 8, (seq + seq_add) % 2**32, max(0, ts + ts_add_us))
    return bytes(out)


def replay_schedule(records: list[tuple[int, bytes]], sensor_id: int | None = None,
                    rate: float | None = None, speed: float = 1.0, loop: bool = False,
                    ) -> Iterator[tuple[float, bytes]]:
    """(send time s from the start, datagram) for a recording's (arrival_us, datagram) records.

    Paced by the recorded arrival times (divided by `speed`), or at a steady `rate` Hz when given.
    With `loop`, each pass shifts seq and timestamp_us past the previous one so the collector sees a
    continuous stream (no duplicates, no clock jump).
    """
    if not records:
        return
    if speed <= 0 or (rate is not None and rate <= 0):
        raise ValueError(f"speed and rate must be positive, got speed {speed}, rate {rate}")
    t0 = records[0][0]
    if rate is None:
        offsets = [max(0.0, (a - t0) * 1e-6) / speed for a, _ in records]
        period = (offsets[-1] / max(1, len(records) - 1)) if len(records) > 1 else 1 / 30
    else:
        period = 1.0 / (rate * speed)
        offsets = [i * period for i in range(len(records))]
    spans = _loop_spans(records)
    lap = 0
    while True:
        base = lap * (offsets[-1] + period)
        for off, (_, data) in zip(offsets, records):
            if lap and _is_frame(data):
                seq_span, ts_span = spans[_SENSOR_ID.unpack_from(data, 6)[0]]
                data = rewrite_header(data, sensor_id, lap * seq_span, lap * ts_span)
            elif sensor_id is not None:
                data = rewrite_header(data, sensor_id)
            yield base + off, data
        if not loop:
            return
        lap += 1


def _loop_spans(records: list[tuple[int, bytes]]) -> dict[int, tuple[int, int]]:
    """Per sensor id in the recording: (seq span, timestamp span in us) of one pass, so that the next
    pass continues one frame after the last (a recording of `run --record` holds several sensors)."""
    by_sensor: dict[int, list[tuple[int, int]]] = {}
    for _, d in records:
        if _is_frame(d):
            by_sensor.setdefault(_SENSOR_ID.unpack_from(d, 6)[0], []).append(_SEQ_TS.unpack_from(d, 8))
    spans = {}
    for sid, frames in by_sensor.items():
        first = frames[0][0]
        seq_span = max(seq_delta(seq, first) for seq, _ in frames) + 1
        ts = [t for _, t in frames]
        step_us = (max(ts) - min(ts)) / max(1, seq_span - 1)
        spans[sid] = (seq_span, round(max(ts) - min(ts) + step_us) if seq_span > 1 else 33_333)
    return spans


def send_paced(schedule: Iterable[tuple[float, bytes]], address: tuple[str, int],
               stop: threading.Event | None = None, sock: socket.socket | None = None,
               clock: Callable[[], float] = time.monotonic, start: float | None = None) -> int:
    """Send each datagram at its time (s after `start`, default now on `clock`) to `address`.
    Returns the count sent. A send time already past is sent at once (the schedule catches up)."""
    own = sock is None
    sock = sock or socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    start = clock() if start is None else start
    sent = 0
    try:
        for t, data in schedule:
            if stop is not None and stop.is_set():
                break
            wait = start + t - clock()
            if wait > 0:
                time.sleep(wait)
            try:
                sock.sendto(data, address)
                sent += 1
            except ConnectionRefusedError:  # an ICMP port-unreachable from an earlier datagram
                continue
    finally:
        if own:
            sock.close()
    return sent


class SimulatedSensors:
    """The simulator's virtual sensors sending their live stream (latency jitter, loss) over UDP,
    one background thread per sensor. `rig` is the simulator's TRUE rig. `faults`: what real senders
    do to the stream (`kcapture.simulator.live.Pause`, `ClockJump`, `Restart`)."""

    def __init__(self, config, duration: float | None = None, faults=()):
        from kcapture.simulator import build_rig, live_stream
        from kcapture.simulator.live import apply_faults

        self.sim_rig = build_rig(config)
        self.rig = self.sim_rig.to_rig()
        events = apply_faults(live_stream(config, self.sim_rig, duration), faults)
        self.events = events  # (send world s, name, Frame), what is sent
        t0 = events[0][0] if events else 0.0
        self.schedules = {name: [(t - t0, encode(f)) for t, n, f in events if n == name]
                          for name in self.sim_rig.names}
        self.sent: dict[str, int] = {}
        self._threads: list[threading.Thread] = []

    def start(self, address: tuple[str, int], stop: threading.Event, tail_s: float = 1.5) -> None:
        """Start sending to `address`; `stop` is set `tail_s` after the last datagram (or earlier by
        the caller, which stops the senders)."""
        start = time.monotonic() + 0.05

        def send(name):
            self.sent[name] = send_paced(self.schedules[name], address, stop, start=start)

        senders = [threading.Thread(target=send, args=(n,), name=f"sim-{n}", daemon=True)
                   for n in self.schedules]
        for th in senders:
            th.start()

        def watch():
            for th in senders:
                th.join()
            if not stop.wait(tail_s):
                stop.set()

        watcher = threading.Thread(target=watch, name="sim-watch", daemon=True)
        watcher.start()
        self._threads = [*senders, watcher]

    def join(self) -> None:
        for th in self._threads:
            th.join()
