"""`kcapture calibrate-extrinsics`: sensor poses from the world-origin board, refined by depth ICP."""

from __future__ import annotations

import argparse
import os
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


def find_intrinsics(name: str, session_root: Path, folder: Path | None) -> Path:
    """The intrinsics file of a sensor: `--intrinsics`, else `<session>/calibration/`, else
    `./calibration/`. Raises FormatError naming the sensor and the places searched."""
    from kcapture.errors import FormatError

    places = [folder] if folder is not None else [session_root / "calibration", Path("calibration")]
    for place in places:
        path = place / f"{name}.yaml"
        if path.is_file():
            return path
    raise FormatError(f"{name}: no intrinsics file {name}.yaml in {' or '.join(map(str, places))}")


def _depth_files(ext_dir: Path) -> list[Path]:
    return sorted([ext_dir / "depth.png"] if (ext_dir / "depth.png").is_file() else []) + \
        sorted(ext_dir.glob("depth_[0-9][0-9][0-9].png"))


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from kcapture import extrinsics as ex
    from kcapture import icp
    from kcapture.board import read_board
    from kcapture.camera import read_intrinsics
    from kcapture.detection import BoardNotFound
    from kcapture.errors import CalibrationError, FormatError
    from kcapture.rig import Rig, SensorCalib, write_rig
    from kcapture.session import read_session
    from kcapture.transforms import transform_difference

    session = read_session(args.session)
    board = read_board(session.world_board_path)
    names = session.sensor_names
    intr_paths = {n: find_intrinsics(n, session.root, args.intrinsics) for n in names}
    intr = {}
    for n, path in intr_paths.items():
        try:
            intr[n] = read_intrinsics(path)
        except FormatError as e:
            raise FormatError(f"{n}: {e}") from e

    # Marker stage, with the depth-plane refinement where the board is in the depth frame.
    markers: dict[str, ex.MarkerPose] = {}
    depth: dict[str, np.ndarray] = {}
    for n in names:
        ext = session.extrinsics_dir(n)
        files = _depth_files(ext)
        if files:
            try:
                frames = [ex.read_depth(f, intr[n]) for f in files]
            except FormatError as e:
                raise FormatError(f"{n}: {e}") from e
            depth[n] = icp.average_depth(frames)
        elif args.icp:
            raise FormatError(f"{n}: {ext / 'depth.png'}: file not found (needed by --icp)")
        ir = ext / "ir.png"
        try:
            det = ex.detect_world_board(ir, board)
        except BoardNotFound as e:
            if session.sensor(n).coarse_T_world_from_sensor is None:
                raise CalibrationError(f"{n}: {ir}: board not found ({e.reason}) and no "
                                       f"coarse_T_world_from_sensor in session.yaml") from e
            _log(f"{n}: board not found in {ir} ({e.reason}); starting ICP from the coarse pose")
            continue
        except FormatError as e:
            raise FormatError(f"{n}: {e}") from e
        T, rms = ex.solve_board_pose(det.object_points, det.image_points, intr[n])
        pose = ex.MarkerPose(T, rms, det.n_corners)
        if n in depth:
            pose = ex.refine_with_depth_plane(pose, det.object_points, det.image_points, intr[n], board,
                                              depth[n])
        markers[n] = pose
        _log(f"{n}: {det.n_corners} corners{' (mirrored image)' if det.mirrored else ''}, "
             f"reprojection {pose.reprojection_px:.2f} px; {pose.plane_note}")

    world_T = ex.world_poses({n: m.T_board_from_sensor for n, m in markers.items()}, args.world,
                             session.main)
    start_kind = {n: "marker" for n in world_T}
    for n in names:
        if n not in world_T:
            coarse = session.sensor(n).coarse_T_world_from_sensor
            # the coarse pose is given in the main sensor's frame (the paper's world)
            if args.world == "board":
                coarse = world_T[session.main] @ coarse if session.main in world_T else coarse
            world_T[n], start_kind[n] = coarse, "coarse"

    results = None
    if args.icp or "coarse" in start_kind.values():
        if set(depth) != set(names):
            missing = sorted(set(names) - set(depth))
            raise FormatError(f"{missing[0]}: {session.extrinsics_dir(missing[0]) / 'depth.png'}: "
                              f"file not found (needed by ICP)")
        clouds = {n: icp.depth_to_cloud(intr[n], depth[n]) for n in names}
        for n, c in clouds.items():
            _log(f"{n}: depth cloud of {len(c)} points from {len(_depth_files(session.extrinsics_dir(n)))} "
                 f"frame(s)")
        results = ex.icp_stage(clouds, world_T, start_kind, session.main, args.voxel, _log)
        for r in results.sensors.values():
            if r.warning:
                _log(f"warning: {r.warning}")

    out = args.out
    sensors = {}
    for s in session.sensors:
        n = s.id
        r = results.sensors[n] if results else None
        T = r.T_final if r else world_T[n]
        source = r.source if r else "marker"
        rel = os.path.relpath(intr_paths[n].resolve(), out.resolve().parent)
        sensors[n] = SensorCalib(
            n, s.sensor_id, T, intrinsics=rel, source=source,
            icp=(r.icp if r and n != session.main else None),
            reprojection_px=markers[n].reprojection_px if n in markers else None)
    rig = Rig(session.main if args.world == "main" else "board", sensors)
    write_rig(out, rig)

    print(f"{'sensor':8} {'corners':>7} {'reproj px':>9}  {'marker position (m)':24} "
          f"{'final position (m)':24} {'diff deg':>8} {'diff mm':>8}  source")
    for n in names:
        T0, T1 = world_T[n], sensors[n].T_world_from_sensor
        deg, m = transform_difference(T0, T1)
        mk = markers.get(n)
        pos0 = " ".join(f"{v:7.3f}" for v in T0[:3, 3])
        pos1 = " ".join(f"{v:7.3f}" for v in T1[:3, 3])
        print(f"{n:8} {mk.n_corners if mk else '-':>7} "
              f"{f'{mk.reprojection_px:.2f}' if mk else '-':>9}  {pos0:24} {pos1:24} {deg:8.3f} "
              f"{m * 1000:8.1f}  {sensors[n].source}{'' if start_kind[n] == 'marker' else ' (coarse start)'}")
    _log(f"wrote {out}")
    return 0
