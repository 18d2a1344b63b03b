"""The project's recording format: the datagrams a sensor sent (or the collector received), as-is.

A `.kcrec` file is the magic line `KCREC1\\n`, then records of
`u64 arrival_us (little-endian, the recorder's monotonic clock) | u16 length | datagram bytes`.
Keeping raw datagrams means a replay feeds the collector exactly the packets of the original run,
malformed ones included, so `kcapture fuse` of a recording equals the live output.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Final

from kcapture.errors import FormatError
from kcapture.formats.fileio import atomic_write
from kcapture.formats.protocol import Frame, ProtocolError, decode

RECORDING_MAGIC: Final = b"KCREC1\n"
RECORDING_SUFFIX: Final = ".kcrec"
_RECORD = struct.Struct("<QH")


def encode_records(records: Iterable[tuple[int, bytes]]) -> bytes:
    """Bytes of a recording from (arrival_us, datagram) pairs."""
    out = [RECORDING_MAGIC]
    for arrival_us, data in records:
        if len(data) > 0xFFFF:
            raise ValueError(f"datagram of {len(data)} bytes is too long to record")
        out.append(_RECORD.pack(arrival_us, len(data)))
        out.append(bytes(data))
    return b"".join(out)


def write_recording(path: str | os.PathLike, records: Iterable[tuple[int, bytes]]) -> None:
    """Write a whole recording atomically."""
    data = encode_records(records)
    atomic_write(path, lambda f: f.write(data), binary=True)


class RecordingWriter:
    """Append records to a recording as they arrive (the collector's `--record`).

    Writes go to `<path>.part`, renamed to `path` on close, so a crash leaves no half file named
    like a finished one.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._part = self.path.with_name(self.path.name + ".part")
        self._f = open(self._part, "wb")
        self._f.write(RECORDING_MAGIC)

    def write(self, arrival_us: int, data: bytes) -> None:
        self._f.write(_RECORD.pack(arrival_us, len(data)))
        self._f.write(data)

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()
            os.replace(self._part, self.path)

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_recording(path: str | os.PathLike) -> Iterator[tuple[int, bytes]]:
    """Yield (arrival_us, datagram) from a recording; a truncated or foreign file raises FormatError."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise FormatError(f"{path}: cannot read recording ({e.strerror})") from e
    if not data.startswith(RECORDING_MAGIC):
        raise FormatError(f"{path}: not a kcapture recording (no KCREC1 header)")
    pos = len(RECORDING_MAGIC)
    index = 0
    while pos < len(data):
        if pos + _RECORD.size > len(data):
            raise FormatError(f"{path}: record {index} is truncated")
        arrival_us, length = _RECORD.unpack_from(data, pos)
        pos += _RECORD.size
        if pos + length > len(data):
            raise FormatError(f"{path}: record {index} is truncated ({length} bytes announced)")
        yield arrival_us, data[pos:pos + length]
        pos += length
        index += 1


def decode_recording(path: str | os.PathLike) -> tuple[list[Frame], list[float], dict[str, int]]:
    """The valid frames of a recording, their arrival times (seconds), and the count of datagrams
    by outcome: "ok", or the ProtocolError reason of each malformed one (which is skipped)."""
    frames, arrivals, counts = [], [], {"ok": 0}
    for arrival_us, data in read_recording(path):
        try:
            frames.append(decode(data))
        except ProtocolError as e:
            counts[e.reason] = counts.get(e.reason, 0) + 1
            continue
        arrivals.append(arrival_us * 1e-6)
        counts["ok"] += 1
    return frames, arrivals, counts
