"""Reader of KinectMultiTrack's CSV logs: two real Kinect v2 sensors tracking one person at once.

Source: chijuiwu/KinectMultiTrack (MIT), `Data/Experiments_*/Study_*_Kinect_*.csv`. One row per sensor
view and server tick: Study_Id, Kinect_Config, Scenario_Id (1 standing, 2 stepping, 3 walking,
6 walking round an obstacle), Tracker_Time (server ms; rows with the same value are simultaneous),
Person_Id, Skeleton_Id, Skeleton_Time, ..., Kinect_Id (the sensor's IP address), ..., then 25 joints x
(X, Y, Z) metres in ALPHABETICAL order of joint name, already mapped into one common frame by the
author's calibration; -9999 marks a missing value; no tracking states.
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

from kcapture.errors import FormatError
from kcapture.skeleton import JOINT_NAMES, N_JOINTS

MISSING: Final = -9999.0
_META: Final = ("Scenario_Id", "Tracker_Time", "Kinect_Id")
SCENARIOS: Final = {1: "standing", 2: "stepping", 3: "walking", 6: "obstacle"}


@dataclass(frozen=True, eq=False)
class MultiTrack:
    """Paired views of one log: scenario (F,) int; t (F,) server seconds; joints (F, V, 25, 3) metres
    in SDK JointType order, NaN where missing or where a view has no row at that tick; sensors (V,) the
    Kinect_Id of each view, in order of first appearance."""

    scenario: np.ndarray
    t: np.ndarray
    joints: np.ndarray
    sensors: tuple[str, ...]

    def select(self, scenario: int) -> MultiTrack:
        keep = self.scenario == scenario
        return MultiTrack(self.scenario[keep], self.t[keep], self.joints[keep], self.sensors)


def read_multitrack(path: str | os.PathLike) -> MultiTrack:
    """Read one KinectMultiTrack CSV, pairing the views by (Scenario_Id, Tracker_Time) and reordering
    the joints from alphabetical to SDK order by their column names. Raises FormatError naming the
    file and the missing column."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path}: file not found")
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise FormatError(f"{path}: empty file")
    header = [h.strip() for h in rows[0]]
    col = {name: i for i, name in enumerate(header)}
    wanted = list(_META) + [f"{j}_{axis}" for j in JOINT_NAMES for axis in "XYZ"]
    missing = [name for name in wanted if name not in col]
    if missing:
        raise FormatError(f"{path}: missing column(s) {', '.join(missing[:5])}")
    joint_cols = np.array([col[f"{j}_{axis}"] for j in JOINT_NAMES for axis in "XYZ"])
    sensors: dict[str, int] = {}
    ticks: dict[tuple[int, int], dict[int, np.ndarray]] = {}
    for n, row in enumerate(rows[1:], 2):
        row = [c.strip() for c in row]
        if not any(row):
            continue
        try:
            key = (int(row[col["Scenario_Id"]]), int(row[col["Tracker_Time"]]))
            values = np.array([float(row[i]) for i in joint_cols]).reshape(N_JOINTS, 3)
        except (IndexError, ValueError) as e:
            raise FormatError(f"{path}:{n}: malformed row ({e})") from e
        view = sensors.setdefault(row[col["Kinect_Id"]], len(sensors))
        ticks.setdefault(key, {})[view] = np.where(values == MISSING, np.nan, values)
    keys = sorted(ticks)
    joints = np.full((len(keys), len(sensors), N_JOINTS, 3), np.nan)
    for i, key in enumerate(keys):
        for view, values in ticks[key].items():
            joints[i, view] = values
    return MultiTrack(np.array([k[0] for k in keys], np.int64),
                      np.array([k[1] for k in keys], np.float64) * 1e-3, joints, tuple(sensors))


def view_distance(joints: np.ndarray) -> float:
    """Mean per-joint distance (m) between views 0 and 1 of joints (F, V, 25, 3), over the joints
    both views have."""
    d = np.linalg.norm(joints[:, 0] - joints[:, 1], axis=-1)
    return float(d[np.isfinite(d)].mean())


def mean_fusion(joints: np.ndarray) -> np.ndarray:
    """The plain fused skeleton: per joint the mean of the views that have it, (F, V, 25, 3) ->
    (F, 25, 3), NaN where no view has the joint."""
    ok = np.isfinite(joints).all(-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(ok, joints, 0.0).sum(1) / ok.sum(1)
