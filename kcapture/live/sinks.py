"""Where fused frames go. A sink has `write(frame: FusedFrame) -> None` and `close() -> None`.

- `JsonlSink`: JSON lines (formats.md section 5) to a file (written to `<path>.part`, renamed on
  close) or to stdout (`"-"`, flushed per line for live piping).
- `UdpSink`: datagrams (formats.md section 1) with sensor_id 65535, seq the fused frame number,
  timestamp_us the world time, positions in the world frame; a missing joint is sent NotTracked at 0.
- `ListSink`: keeps the frames in memory (offline fusion, tests).
- `PacketRecorder`: the recording of every datagram received, through `RecordingWriter`.
"""

from __future__ import annotations

import logging
import os
import socket
import sys
from pathlib import Path
from typing import Protocol

import numpy as np

from kcapture.formats.fused import FusedFrame, frame_to_json
from kcapture.formats.protocol import FUSED_SENSOR_ID, Frame, encode
from kcapture.formats.recording import RecordingWriter
from kcapture.skeleton import MAX_BODIES, N_JOINTS

log = logging.getLogger(__name__)


class Sink(Protocol):
    def write(self, frame: FusedFrame) -> None: ...

    def close(self) -> None: ...


class ListSink:
    """Collects the fused frames in `frames`."""

    def __init__(self):
        self.frames: list[FusedFrame] = []

    def write(self, frame: FusedFrame) -> None:
        self.frames.append(frame)

    def close(self) -> None:
        pass


class JsonlSink:
    """JSON lines to `path`, or to stdout when `path` is "-". A closed stdout (a pipe whose reader
    quit) stops the output with a warning instead of an error."""

    def __init__(self, path: str | os.PathLike):
        self.stdout = str(path) == "-"
        if self.stdout:
            self._f = sys.stdout
            self._part = None
        else:
            self.path = Path(path)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._part = self.path.with_name(self.path.name + ".part")
            self._f = open(self._part, "w", encoding="utf-8")
        self.lines = 0
        self.broken = False  # stdout was closed by its reader

    def write(self, frame: FusedFrame) -> None:
        if self.broken:
            return
        try:
            self._f.write(frame_to_json(frame) + "\n")
            if self.stdout:
                self._f.flush()
        except BrokenPipeError:
            self.broken = True
            log.warning("jsonl: stdout closed, no more output")
            return
        self.lines += 1

    def close(self) -> None:
        if self.stdout:
            if not self.broken:
                try:
                    self._f.flush()
                except BrokenPipeError:
                    self.broken = True
            return
        if not self._f.closed:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()
            os.replace(self._part, self.path)


def fused_to_frame(frame: FusedFrame) -> Frame:
    """A fused frame as a protocol Frame (sensor_id 65535); at most 6 bodies, missing joints at 0."""
    bodies = frame.bodies[:MAX_BODIES]
    if len(frame.bodies) > MAX_BODIES:
        log.warning("udp sink: frame %d has %d bodies, sending the first %d", frame.frame,
                    len(frame.bodies), MAX_BODIES)
    n = len(bodies)
    ids = np.array([b.id for b in bodies], np.uint64)
    positions = np.zeros((n, N_JOINTS, 3))
    states = np.zeros((n, N_JOINTS), np.uint8)
    for k, b in enumerate(bodies):
        ok = np.all(np.isfinite(b.joints), axis=-1) & (np.asarray(b.state) > 0)
        positions[k][ok] = b.joints[ok]
        states[k] = np.where(ok, b.state, 0)
    return Frame(FUSED_SENSOR_ID, frame.frame, max(0, round(frame.t * 1e6)), tracking_ids=ids,
                 positions=positions, states=states)


class UdpSink:
    """Fused frames as datagrams to (host, port)."""

    def __init__(self, host: str, port: int):
        self.address = (host, port)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sent = 0
        self.errors = 0

    def write(self, frame: FusedFrame) -> None:
        try:
            self._sock.sendto(encode(fused_to_frame(frame)), self.address)
            self.sent += 1
        except OSError as e:  # e.g. ECONNREFUSED from an earlier ICMP: a subscriber not listening
            self.errors += 1
            if self.errors == 1:
                log.warning("udp sink %s:%d: %s", *self.address, e)

    def close(self) -> None:
        self._sock.close()


class PacketRecorder:
    """Records (arrival_us, datagram) pairs to a `.kcrec` file; callable as the collector's recorder."""

    def __init__(self, path: str | os.PathLike):
        self._writer = RecordingWriter(path)
        self.records = 0

    def __call__(self, arrival_us: int, data: bytes) -> None:
        self._writer.write(arrival_us, data)
        self.records += 1

    def close(self) -> None:
        self._writer.close()
