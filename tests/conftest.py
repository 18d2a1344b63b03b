"""Shared fixtures and helpers: the real data sets in ../shared/data (skip when absent), a rigid-boned
person in motion and its fused frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kcapture.formats.fused import FusedBody, FusedFrame
from kcapture.skeleton import BONES, N_JOINTS, PARENT
from kcapture.transforms import rotation_from_axis_angle

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


@pytest.fixture
def shared_data():
    """`../shared/data` beside the checkout; tests that use it skip when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not present at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="session")
def small_sim_session(tmp_path_factory):
    """One short front-back session from `kcapture simulate` (3 s take, 2 s calibration motion, one
    board view per sensor), fused with the true rig into fused.jsonl; shared by the render and view
    tests (simulating costs seconds). Tests may add files; none changes the ones written here."""
    from kcapture.cli import main

    root = tmp_path_factory.mktemp("small_sim") / "sim"
    assert main(["simulate", "--out", str(root), "--duration", "3", "--calib-duration", "2",
                 "--views", "1", "--ir-bits", "8", "--quiet"]) == 0
    assert main(["fuse", "--session", str(root), "--rig", str(root / "truth" / "rig.yaml"),
                 "--out", str(root / "fused.jsonl")]) == 0
    return root


# A standing person facing +z, y up, arms hanging at 30 degrees, metres (not the exporter's T-pose).
REST = np.array([
    [0.0, 0.95, 0.0], [0.0, 1.20, -0.01], [0.0, 1.50, 0.0], [0.0, 1.62, 0.02],     # spine, neck, head
    [0.18, 1.42, -0.01], [0.26, 1.17, -0.02], [0.33, 0.95, 0.0], [0.35, 0.88, 0.01],  # left arm
    [-0.18, 1.42, -0.01], [-0.26, 1.17, -0.02], [-0.33, 0.95, 0.0], [-0.35, 0.88, 0.01],
    [0.09, 0.88, 0.0], [0.10, 0.48, 0.01], [0.10, 0.08, -0.02], [0.11, 0.02, 0.12],  # left leg
    [-0.09, 0.88, 0.0], [-0.10, 0.48, 0.01], [-0.10, 0.08, -0.02], [-0.11, 0.02, 0.12],
    [0.0, 1.44, -0.01],                                                             # spine shoulder
    [0.37, 0.80, 0.02], [0.33, 0.90, 0.05], [-0.37, 0.80, 0.02], [-0.33, 0.90, 0.05],  # tips, thumbs
])


def tree_order():
    children = {j: [c for p, c in BONES if p == j] for j in range(N_JOINTS)}
    order, stack = [], [0]
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children[j]))
    return order


def walking_person(n_frames: int, fps: float = 30.0, seed: int = 0) -> np.ndarray:
    """(F, 25, 3) joints of a rigid-boned person turning and swinging every joint smoothly."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(N_JOINTS, 3))
    amp = rng.uniform(0.2, 0.8, N_JOINTS)
    freq = rng.uniform(0.3, 1.2, N_JOINTS)
    t = np.arange(n_frames) / fps
    out = np.zeros((n_frames, N_JOINTS, 3))
    for f in range(n_frames):
        glob = {}
        for j in tree_order():
            local = rotation_from_axis_angle(axes[j], amp[j] * np.sin(2 * np.pi * freq[j] * t[f]))
            p = PARENT[j]
            if p < 0:
                glob[j] = rotation_from_axis_angle(np.array([0, 1.0, 0]), 1.5 * t[f]) @ local
                out[f, j] = [0.4 * np.sin(t[f]), 0.95, 2.0 + 0.5 * t[f]]
            else:
                glob[j] = glob[p] @ local
                out[f, j] = out[f, p] + glob[p] @ (REST[j] - REST[p])
    return out


def fused_frames(joints: np.ndarray, fps: float = 30.0, body_id: int = 3, missing=None):
    """Fused frames of one body; `missing` (F, 25) bool marks joints to drop (state 0)."""
    frames = []
    for f, J in enumerate(joints):
        state = np.full(N_JOINTS, 2, np.uint8)
        if missing is not None:
            state[missing[f]] = 0
        frames.append(FusedFrame(f, 10.0 + f / fps, [FusedBody(body_id, J, state, np.ones(N_JOINTS))]))
    return frames
