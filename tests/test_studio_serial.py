"""The device serial of rig.yaml (docs/formats.md section 7): read, written and checked, and carried
by calibrate-extrinsics (marker path and --from-skeletons) from a capture's `<sensor>/device.yaml`.
`kcapture run --studio` comparing it with the agents' hellos is tested in test_agent.py."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from kcapture.cli import main
from kcapture.errors import FormatError
from kcapture.formats.fileio import write_yaml
from kcapture.formats.rig import Rig, SensorCalib, read_rig, write_rig


def test_rig_serial_round_trips_and_is_optional(tmp_path):
    rig = Rig("k0", {"k0": SensorCalib("k0", 0, np.eye(4), serial="000123 4567-KV2"),
                     "k1": SensorCalib("k1", 1, np.eye(4))})
    write_rig(tmp_path / "rig.yaml", rig)
    back = read_rig(tmp_path / "rig.yaml")
    assert back.sensors["k0"].serial == "000123 4567-KV2" and back.sensors["k1"].serial is None
    assert "serial" not in (tmp_path / "rig.yaml").read_text().split("k1:")[1]


@pytest.mark.parametrize("value, shown", [("12345", "12345"), ("''", "''"), ("x" * 65, "'xxx"),
                                          ('"a\\tb"', r"'a\tb'"), ("[a, b]", "['a', 'b']")])
def test_a_bad_rig_serial_is_refused_naming_the_key(tmp_path, value, shown):
    path = tmp_path / "rig.yaml"
    write_rig(path, Rig("k0", {"k0": SensorCalib("k0", 0, np.eye(4))}))
    path.write_text(path.read_text().replace("    sensor_id: 0", f"    sensor_id: 0\n    serial: {value}"))
    with pytest.raises(FormatError, match=r"^rig.yaml: sensors.k0.serial: expected a device serial "
                                          r"\(1 to 64 printable characters\), got ") as e:
        read_rig(path)
    assert shown in str(e.value)


@pytest.fixture
def session_with_devices(small_sim_session, tmp_path):
    """A copy of the small simulated session with a `device.yaml` (as `kcapture capture` writes it)
    for every sensor but the last."""
    root = tmp_path / "session"
    shutil.copytree(small_sim_session, root)
    names = sorted(p.parent.name for p in root.glob("*/extrinsics"))
    serials = {n: f"sim-0-front-back-{len(names)}-{i}" for i, n in enumerate(names[:-1])}
    for i, (n, serial) in enumerate(serials.items()):
        write_yaml(root / n / "device.yaml", {"name": n, "sensor_id": i, "device": "sim", "serial": serial,
                                              "hostname": "test", "image_size": [512, 424]})
    return root, serials, names[-1]


@pytest.mark.parametrize("path", ["marker", "skeletons"])
def test_calibrate_extrinsics_carries_the_device_serials_into_the_rig(session_with_devices, tmp_path,
                                                                      path):
    root, serials, without = session_with_devices
    out = tmp_path / "rig.yaml"
    extra = ["--from-skeletons"] if path == "skeletons" else []
    assert main(["calibrate-extrinsics", "--session", str(root), "--intrinsics", str(root / "truth"),
                 "--out", str(out), *extra]) == 0
    rig = read_rig(out)
    assert {n: rig.sensors[n].serial for n in serials} == serials
    assert rig.sensors[without].serial is None  # no device.yaml: no serial


def test_a_bad_serial_in_device_yaml_is_a_one_line_error_naming_the_file(session_with_devices, tmp_path,
                                                                        capsys):
    root, serials, _ = session_with_devices
    name = next(iter(serials))
    write_yaml(root / name / "device.yaml", {"name": name, "serial": "bad\nserial"})
    code = main(["calibrate-extrinsics", "--session", str(root), "--intrinsics", str(root / "truth"),
                 "--out", str(tmp_path / "rig.yaml"), "--from-skeletons"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and f"{name}/device.yaml: serial: expected a device serial" in err[-1], err
    assert not (tmp_path / "rig.yaml").exists()
