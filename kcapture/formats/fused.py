"""Fused output as JSON lines (formats.md section 5): one line per fused frame, no NaN.

A missing joint is NaN in memory and `null` on the line, with state 0 and confidence 0.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kcapture.errors import FormatError
from kcapture.formats.fileio import atomic_write
from kcapture.skeleton import N_JOINTS


@dataclass(frozen=True, eq=False)
class FusedBody:
    """One fused person. joints (25, 3) world metres, NaN where missing; state (25,) uint8;
    confidence (25,) in [0, 1]; sources: the sensor ids that contributed; rotations (25, 4) local
    joint rotations as unit quaternions x, y, z, w (the BVH export's hierarchy and rest pose), NaN
    where unknown, or None when not computed (`kcapture run --rotations`)."""

    id: int
    joints: np.ndarray
    state: np.ndarray
    confidence: np.ndarray
    sources: tuple[int, ...] = ()
    rotations: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class FusedFrame:
    frame: int
    t: float  # world seconds
    bodies: list[FusedBody] = field(default_factory=list)


def _round(v: float, digits: int) -> float | None:
    return None if not math.isfinite(v) else round(float(v), digits)


def frame_to_json(frame: FusedFrame) -> str:
    """One JSON line (without the newline) for a fused frame."""
    bodies = []
    for b in frame.bodies:
        joints = []
        for i in range(N_JOINTS):
            p = b.joints[i]
            joints.append(None if not np.all(np.isfinite(p)) or b.state[i] == 0
                          else [round(float(p[0]), 5), round(float(p[1]), 5), round(float(p[2]), 5)])
        bodies.append({
            "id": int(b.id),
            "joints": joints,
            "state": [0 if joints[i] is None else int(b.state[i]) for i in range(N_JOINTS)],
            "confidence": [0.0 if joints[i] is None else _round(b.confidence[i], 4) or 0.0
                           for i in range(N_JOINTS)],
            "sources": sorted(int(s) for s in b.sources),
        })
        if b.rotations is not None:
            bodies[-1]["rotations"] = [None if not np.all(np.isfinite(q)) else [round(float(v), 6) for v in q]
                                       for q in b.rotations]
    return json.dumps({"frame": int(frame.frame), "t": round(float(frame.t), 6), "bodies": bodies},
                      allow_nan=False, separators=(",", ":"))


def frame_from_json(line: str, where: str = "fused") -> FusedFrame:
    """Parse one JSON line; errors name `where` (file:line) and what is wrong."""
    try:
        d = json.loads(line)
    except json.JSONDecodeError as e:
        raise FormatError(f"{where}: not valid JSON ({e.msg})") from e
    if not isinstance(d, dict) or not {"frame", "t", "bodies"} <= set(d):
        raise FormatError(f"{where}: expected an object with frame, t and bodies")
    bodies = []
    for j, b in enumerate(d["bodies"]):
        try:
            joints = np.array([[np.nan] * 3 if p is None else p for p in b["joints"]], np.float64)
            state = np.array(b["state"], np.uint8)
            conf = np.array(b.get("confidence", [1.0] * N_JOINTS), np.float64)
            sources = tuple(int(s) for s in b.get("sources", ()))
            body_id = int(b["id"])
            rotations = (None if b.get("rotations") is None else
                         np.array([[np.nan] * 4 if q is None else q for q in b["rotations"]], np.float64))
        except (KeyError, TypeError, ValueError) as e:
            raise FormatError(f"{where}: bodies[{j}]: malformed ({e})") from e
        if joints.shape != (N_JOINTS, 3) or state.shape != (N_JOINTS,) or conf.shape != (N_JOINTS,):
            raise FormatError(f"{where}: bodies[{j}]: expected 25 joints, states and confidences")
        if rotations is not None and rotations.shape != (N_JOINTS, 4):
            raise FormatError(f"{where}: bodies[{j}]: rotations: expected 25 quaternions x, y, z, w")
        bodies.append(FusedBody(body_id, joints, state, conf, sources, rotations))
    return FusedFrame(int(d["frame"]), float(d["t"]), bodies)


def read_fused(path: str | os.PathLike) -> Iterator[FusedFrame]:
    """Yield the frames of a fused JSON lines file."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path}: file not found")
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f, 1):
            if line.strip():
                yield frame_from_json(line, f"{path.name}:{n}")


def write_fused(path: str | os.PathLike, frames: Iterable[FusedFrame]) -> None:
    """Write a whole fused file atomically."""
    def write(f):
        for fr in frames:
            f.write(frame_to_json(fr) + "\n")
    atomic_write(path, write)


def to_arrays(frames: list[FusedFrame], body_id: int | None = None):
    """Stack fused frames of one body into arrays.

    Returns t (F,), joints (F, 25, 3) NaN where missing, state (F, 25). With body_id None the
    first body of each frame is taken (a one-person take).
    """
    F = len(frames)
    t = np.array([fr.t for fr in frames])
    joints = np.full((F, N_JOINTS, 3), np.nan)
    state = np.zeros((F, N_JOINTS), np.uint8)
    for i, fr in enumerate(frames):
        for b in fr.bodies:
            if body_id is None or b.id == body_id:
                joints[i], state[i] = b.joints, b.state
                break
    return t, joints, state
