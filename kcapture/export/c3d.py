"""C3D export, written by hand: the header, a parameter section with the POINT and ANALOG groups,
and 3D points as 32-bit floats (Intel byte order), for the small subset a marker file needs.

One point per Kinect joint, labelled with its name, in millimetres (C3D's usual unit), world axes
unrotated, on a uniform grid at the export rate. A missing joint is stored as C3D marks an invalid
point: coordinates 0 and residual -1. No analog channels, no events.
Reference: the C3D file format user guide (c3d.org), sections on the header, parameters, 3D data.
"""

from __future__ import annotations

import os
import struct
from typing import Final

import numpy as np

from kcapture.export import Track, resample
from kcapture.formats.fileio import atomic_write_bytes
from kcapture.skeleton import JOINT_NAMES

BLOCK: Final = 512  # C3D files are organised in 512-byte blocks
KEY: Final = 0x50  # the C3D signature byte in the header and the parameter section
PROCESSOR_INTEL: Final = 84
MM_PER_M: Final = 1000.0
MAX_FRAMES: Final = 65535  # the header stores the last frame as a 16-bit word
_CHAR, _INT16, _FLOAT = -1, 2, 4  # parameter data types (bytes per element, -1 for characters)


def _param(group_id: int, name: str, dtype: int, dims: tuple[int, ...], data: bytes) -> bytes:
    body = struct.pack("<bB", dtype, len(dims)) + bytes(dims) + data + b"\x00"  # no description
    return struct.pack("<bb", len(name), group_id) + name.encode() + struct.pack("<h", 2 + len(body)) + body


def _group(group_id: int, name: str) -> bytes:
    return struct.pack("<bb", len(name), -group_id) + name.encode() + struct.pack("<hB", 3, 0)


def _strings(values: list[str]) -> tuple[tuple[int, ...], bytes]:
    width = max(len(v) for v in values)
    return (width, len(values)), b"".join(v.ljust(width).encode() for v in values)


def c3d_bytes(points_m: np.ndarray, fps: float, labels: list[str]) -> bytes:
    """A C3D file of points (F, M, 3) metres, NaN where missing, sampled at `fps`."""
    F, M, _ = points_m.shape
    if F > MAX_FRAMES:
        raise ValueError(f"C3D holds at most {MAX_FRAMES} frames, got {F}; export a shorter take")
    if F == 0:
        raise ValueError("no frames to write")

    def params(data_start: int) -> bytes:
        label_dims, label_bytes = _strings(labels)
        desc_dims, desc_bytes = _strings(["Kinect v2 joint"] * M)
        p = [_group(1, "POINT"),
             _param(1, "USED", _INT16, (), struct.pack("<h", M)),
             _param(1, "FRAMES", _INT16, (), struct.pack("<H", F)),
             _param(1, "DATA_START", _INT16, (), struct.pack("<h", data_start)),
             _param(1, "SCALE", _FLOAT, (), struct.pack("<f", -1.0)),
             _param(1, "RATE", _FLOAT, (), struct.pack("<f", fps)),
             _param(1, "UNITS", _CHAR, (2,), b"mm"),
             _param(1, "LABELS", _CHAR, label_dims, label_bytes),
             _param(1, "DESCRIPTIONS", _CHAR, desc_dims, desc_bytes),
             _group(2, "ANALOG"),
             _param(2, "USED", _INT16, (), struct.pack("<h", 0)),
             _param(2, "RATE", _FLOAT, (), struct.pack("<f", 0.0))]
        section = b"".join(p) + b"\x00\x00"  # a zero-length name ends the section
        n_blocks = -(-(4 + len(section)) // BLOCK)
        raw = struct.pack("<BBBB", 1, KEY, n_blocks, PROCESSOR_INTEL) + section
        return raw.ljust(n_blocks * BLOCK, b"\x00")

    n_param_blocks = len(params(0)) // BLOCK
    data_start = 2 + n_param_blocks  # blocks are numbered from 1; the header is block 1
    header = struct.pack("<BBHHHHHfHHf274sHHH164s44s", 2, KEY, M, 0, 1, F, 0, -1.0, data_start, 0,
                         fps, b"", 0, 0, 0, b"", b"")
    data = np.zeros((F, M, 4), "<f4")
    valid = np.isfinite(points_m).all(-1)
    data[..., :3] = np.where(valid[..., None], points_m * MM_PER_M, 0.0)
    data[..., 3] = np.where(valid, 0.0, -1.0)  # residual: 0 valid, -1 invalid
    raw = data.tobytes()
    return header + params(data_start) + raw.ljust(-(-len(raw) // BLOCK) * BLOCK, b"\x00")


def write_c3d(path: str | os.PathLike, track: Track, fps: float) -> int:
    """Resample a track to `fps` (gaps stay invalid) and write it as C3D; returns the frame count."""
    grid, _ = resample(track, fps, fill_gaps=False)
    atomic_write_bytes(path, c3d_bytes(grid.joints, fps, list(JOINT_NAMES)))
    return len(grid.t)
