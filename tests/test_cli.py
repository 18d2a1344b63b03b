import subprocess
import sys

import numpy as np
import yaml

from kcapture import __version__
from kcapture.cli import main
from kcapture.formats.rig import Rig, SensorCalib, write_rig


def test_help_does_not_import_heavy_modules():
    code = ("import sys; from kcapture.cli import build_parser; build_parser(); "
            "heavy = [m for m in ('cv2', 'open3d', 'scipy') if m in sys.modules]; print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_version_and_usage_errors(capsys):
    assert main(["--version"]) == 0
    assert __version__ in capsys.readouterr().out
    assert main(["no-such-command"]) == 2
    assert main([]) == 2
    assert main(["validate"]) == 2  # missing FILE


def test_failed_run_is_one_line_exit_1(tmp_path, capsys):
    d = Rig("k0", {"k0": SensorCalib("k0", 0, np.eye(4))}).to_dict()
    d["sensors"]["k0"]["T_world_from_sensor"] = d["sensors"]["k0"]["T_world_from_sensor"][:3]
    (tmp_path / "rig.yaml").write_text(yaml.safe_dump(d))
    assert main(["validate", str(tmp_path / "rig.yaml")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["kcapture validate: error: rig.yaml: sensors.k0.T_world_from_sensor: "
                   "expected a 4x4 matrix, got 3x4"]


def test_validate_ok(tmp_path, capsys):
    write_rig(tmp_path / "rig.yaml", Rig("k0", {"k0": SensorCalib("k0", 0, np.eye(4))}))
    assert main(["validate", str(tmp_path / "rig.yaml")]) == 0
    assert "ok (rig: 1 sensors, world k0)" in capsys.readouterr().out
