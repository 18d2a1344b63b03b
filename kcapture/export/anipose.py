"""The rig as an anipose `calibration.toml` (also read by FreeMoCap and Pose2Sim).

One table per sensor, `[cam_<i>]` in rig order, with `name`, `size` [width, height] px, `matrix`
(3x3 K), `distortions` (OpenCV order), `rotation` (Rodrigues vector) and `translation` (metres) of
anipose's world-to-camera transform in the OpenCV camera frame: `x_cv = R x_world + t`, i.e.
`T_cv_from_world = T_cv_from_sensor @ inv(T_world_from_sensor)`; then `[metadata]`.
The world is kcapture's world frame, unchanged. The TOML is written by tomli-w (the standard
library only reads TOML); numbers keep full float64 precision.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import tomli_w
from scipy.spatial.transform import Rotation

from kcapture.errors import FormatError
from kcapture.formats.camera import Intrinsics, read_intrinsics
from kcapture.formats.fileio import atomic_write_text
from kcapture.formats.rig import Rig
from kcapture.transforms import T_cv_from_sensor, invert


def T_cv_from_world(T_world_from_sensor: np.ndarray) -> np.ndarray:
    """(4, 4) OpenCV camera from world, for a sensor's (4, 4) T_world_from_sensor."""
    return T_cv_from_sensor @ invert(T_world_from_sensor)


def rig_intrinsics(rig: Rig, rig_path: str | os.PathLike,
                   intrinsics_dir: str | os.PathLike | None = None) -> dict[str, Intrinsics]:
    """Each sensor's intrinsics: `<intrinsics_dir>/<sensor>.yaml` when a folder is given, else the
    rig's `intrinsics` path (relative to rig.yaml), else `<sensor>.yaml` beside rig.yaml."""
    base = Path(rig_path).parent
    out = {}
    for name, s in rig.sensors.items():
        if intrinsics_dir is not None:
            path = Path(intrinsics_dir) / f"{name}.yaml"
        else:
            path = base / (s.intrinsics or f"{name}.yaml")
        if not path.is_file():
            raise FormatError(f"{name}: intrinsics file {path} not found (give the folder with --intrinsics)")
        out[name] = read_intrinsics(path)
    return out


def _check_finite(tables: dict) -> None:
    """TOML could hold nan and inf, but no calibration reader expects them: refuse them here."""
    for table, values in tables.items():
        for key, value in values.items():
            numbers = np.asarray(value, dtype=object).ravel()
            if any(isinstance(v, (float, np.floating)) and not np.isfinite(v) for v in numbers):
                raise ValueError(f"non-finite number in [{table}] {key} of the calibration")


def anipose_tables(rig: Rig, intrinsics: dict[str, Intrinsics]) -> dict[str, dict]:
    """The TOML tables: cam_<i> -> {name, size, matrix, distortions, rotation, translation}, metadata."""
    tables: dict[str, dict] = {}
    for i, (name, s) in enumerate(rig.sensors.items()):
        intr = intrinsics[name]
        T = T_cv_from_world(s.T_world_from_sensor)
        tables[f"cam_{i}"] = {
            "name": name,
            "size": [int(intr.image_size[0]), int(intr.image_size[1])],
            "matrix": intr.K.tolist(),
            "distortions": [float(d) for d in intr.dist],
            "rotation": Rotation.from_matrix(T[:3, :3]).as_rotvec().tolist(),
            "translation": T[:3, 3].tolist(),
            "fisheye": False,
        }
    tables["metadata"] = {"adjusted": False, "error": 0.0}
    return tables


def calibration_toml(rig: Rig, intrinsics: dict[str, Intrinsics]) -> str:
    """The calibration.toml text for a rig and its sensors' intrinsics."""
    missing = [n for n in rig.sensors if n not in intrinsics]
    if missing:
        raise ValueError(f"no intrinsics for sensor(s) {', '.join(missing)}")
    tables = anipose_tables(rig, intrinsics)
    _check_finite(tables)
    return tomli_w.dumps(tables)


def write_anipose(path: str | os.PathLike, rig: Rig, intrinsics: dict[str, Intrinsics]) -> None:
    atomic_write_text(path, calibration_toml(rig, intrinsics))
