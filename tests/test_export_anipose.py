"""anipose calibration.toml: a world point projects to the same pixel through kcapture and the toml."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from kcapture.cli import main
from kcapture.formats.camera import Intrinsics, project, write_intrinsics
from kcapture.formats.rig import Rig, SensorCalib, write_rig
from kcapture.transforms import T_cv_from_sensor, apply, invert, look_at

tomllib = pytest.importorskip("tomllib")  # Python 3.11+: an independent reader of the written TOML

TARGET = np.array([0.0, -0.2, 2.5])  # where every sensor looks, world metres


def make_rig(tmp_path):
    """Three sensors round a point (world = k0), with plumb_bob, rational and factory intrinsics."""
    k0 = np.eye(4)
    k1 = look_at(np.array([2.2, 0.3, 2.0]), TARGET)
    k2 = look_at(np.array([-1.5, 0.6, 4.8]), TARGET)
    intr = {
        "k0": Intrinsics((512, 424), 366.1, 365.2, 255.3, 204.9, (0.09, -0.27, 0.001, -0.002, 0.095), "k0"),
        "k1": Intrinsics((512, 424), 364.0, 364.5, 258.0, 207.0,
                         (0.1, -0.2, 0.0005, 0.001, 0.05, 0.01, -0.02, 0.03), "k1"),
        "k2": Intrinsics.kinect_default("k2"),
    }
    for name, i in intr.items():
        write_intrinsics(tmp_path / "calib" / f"{name}.yaml", i)
    sensors = {name: SensorCalib(name, n, T, intrinsics=f"{name}.yaml")
               for n, (name, T) in enumerate({"k0": k0, "k1": k1, "k2": k2}.items())}
    rig = Rig("k0", sensors)
    write_rig(tmp_path / "calib" / "rig.yaml", rig)
    return rig, intr


def test_toml_projects_like_kcapture(tmp_path):
    rig, intr = make_rig(tmp_path)
    out = tmp_path / "calibration.toml"
    assert main(["export-calibration", "--rig", str(tmp_path / "calib" / "rig.yaml"),
                 "--format", "anipose", "--out", str(out)]) == 0
    toml = tomllib.loads(out.read_text())
    rng = np.random.default_rng(0)
    points = TARGET + rng.uniform(-0.6, 0.6, (20, 3))
    cams = [v for k, v in toml.items() if k.startswith("cam_")]
    assert [c["name"] for c in cams] == ["k0", "k1", "k2"] and toml["metadata"]["adjusted"] is False
    for cam in cams:
        s, i = rig.sensors[cam["name"]], intr[cam["name"]]
        T_cv_from_world = T_cv_from_sensor @ invert(s.T_world_from_sensor)
        ours = project(i, apply(T_cv_from_world, points))
        theirs, _ = cv2.projectPoints(points.reshape(-1, 1, 3), np.array(cam["rotation"]),
                                      np.array(cam["translation"]), np.array(cam["matrix"]),
                                      np.array(cam["distortions"]))
        assert cam["size"] == [512, 424]
        assert np.isfinite(ours).all()
        assert np.abs(theirs.reshape(-1, 2) - ours).max() < 1e-6


def test_intrinsics_folder_and_missing_intrinsics(tmp_path, capsys):
    make_rig(tmp_path)
    (tmp_path / "calib" / "k1.yaml").rename(tmp_path / "k1.yaml")
    out = tmp_path / "calibration.toml"
    rig_path = str(tmp_path / "calib" / "rig.yaml")
    assert main(["export-calibration", "--rig", rig_path, "--format", "anipose", "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert "k1: intrinsics file" in err and "\n" not in err and not out.exists()
    assert main(["export-calibration", "--rig", rig_path, "--format", "anipose", "--out", str(out),
                 "--intrinsics", str(tmp_path)]) == 1  # k0 and k2 are not in that folder
    assert "k0: intrinsics file" in capsys.readouterr().err
    (tmp_path / "k1.yaml").rename(tmp_path / "calib" / "k1.yaml")
    assert main(["export-calibration", "--rig", rig_path, "--format", "anipose", "--out", str(out),
                 "--intrinsics", str(tmp_path / "calib")]) == 0
    assert out.is_file()


def test_bad_input_one_line_error_nothing_written(tmp_path, capsys):
    make_rig(tmp_path)
    out = tmp_path / "calibration.toml"
    for argv, message, code in (
            (["--rig", str(tmp_path / "absent.yaml"), "--format", "anipose"], "file not found", 1),
            (["--rig", str(tmp_path / "calib" / "rig.yaml"), "--format", "opencv"], "unknown format", 2),
    ):
        assert main(["export-calibration", *argv, "--out", str(out)]) == code
        err = capsys.readouterr().err.strip()
        assert message in err and "\n" not in err
        assert not out.exists()


def test_same_tables_as_a_pose2sim_calibration(tmp_path, shared_data):
    """The keys of each camera table match a calibration written by another tool (Pose2Sim)."""
    reference = tomllib.loads((shared_data / "chessboard_pose2sim_4cam" / "Calib_scene.toml").read_text())
    make_rig(tmp_path)
    out = tmp_path / "calibration.toml"
    assert main(["export-calibration", "--rig", str(tmp_path / "calib" / "rig.yaml"),
                 "--format", "anipose", "--out", str(out)]) == 0
    ours = tomllib.loads(out.read_text())
    ref_keys = {k for name, t in reference.items() if name != "metadata" for k in t}
    assert {k for name, t in ours.items() if name != "metadata" for k in t} == ref_keys
    assert set(ours["metadata"]) <= set(reference["metadata"])
    assert np.array(reference["int_cam01_img"]["matrix"]).shape == np.array(ours["cam_0"]["matrix"]).shape


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_numbers_are_refused(tmp_path, value):
    from kcapture.export.anipose import calibration_toml

    rig, intr = make_rig(tmp_path)
    intr["k1"] = Intrinsics((512, 424), value, 364.5, 258.0, 207.0, (0.1, -0.2, 0.0, 0.0, 0.05), "k1")
    with pytest.raises(ValueError, match=r"non-finite number in \[cam_1\] matrix"):
        calibration_toml(rig, intr)
