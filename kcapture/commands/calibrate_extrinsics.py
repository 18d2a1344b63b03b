"""`kcapture calibrate-extrinsics`: sensor poses from the world-origin board, refined by depth ICP."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser(
        "calibrate-extrinsics", help="sensor poses from the world board, optionally refined by depth ICP",
        description="Detect the world-origin board in each sensor's extrinsics/ir.png, solve its pose "
                    "(PnP), optionally refine all sensors by ICP between their static depth views, "
                    "and write rig.yaml.")
    p.add_argument("--session", type=Path, required=True, help="session folder (formats.md section 6)")
    p.add_argument("--intrinsics", type=Path,
                   help="folder of <sensor>.yaml intrinsics (default: the session's calibration/, "
                        "else ./calibration/)")
    p.add_argument("--icp", action="store_true", help="refine the marker poses by depth ICP")
    p.add_argument("--world", choices=("main", "board"), default="main",
                   help="world frame: the main sensor's camera space (the paper) or the board")
    p.add_argument("--out", type=Path, default=Path("calibration/rig.yaml"), help="rig file to write")
    p.add_argument("--voxel", type=float, default=None,
                   help="coarsest ICP voxel size in metres (scales v, v/2, v/4; default 0.08)")
    p.set_defaults(func=run)


def _log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    from kcapture.calibration.extrinsics import calibrate_session
    from kcapture.formats.rig import write_rig
    from kcapture.formats.session import read_session
    from kcapture.transforms import transform_difference

    session = read_session(args.session)
    out = calibrate_session(session, args.intrinsics, icp=args.icp, world=args.world, voxel_m=args.voxel,
                            rig_path=args.out, log=_log)
    write_rig(args.out, out.rig)
    print(f"{'sensor':8} {'corners':>7} {'reproj px':>9}  {'marker position (m)':24} "
          f"{'final position (m)':24} {'diff deg':>8} {'diff mm':>8}  source")
    for n in session.sensor_names:
        T0, T1 = out.T_start[n], out.rig.sensors[n].T_world_from_sensor
        deg, m = transform_difference(T0, T1)
        mk = out.markers.get(n)
        pos0 = " ".join(f"{v:7.3f}" for v in T0[:3, 3])
        pos1 = " ".join(f"{v:7.3f}" for v in T1[:3, 3])
        start = "" if n in out.markers else " (coarse start)"
        print(f"{n:8} {mk.n_corners if mk else '-':>7} "
              f"{f'{mk.reprojection_px:.2f}' if mk else '-':>9}  {pos0:24} {pos1:24} {deg:8.3f} "
              f"{m * 1000:8.1f}  {out.rig.sensors[n].source}{start}")
    _log(f"wrote {args.out}")
    return 0
