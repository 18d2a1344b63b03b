"""`kcapture export`: fused JSON lines to BVH, CSV, TRC, C3D or humanoid-robot joint angles."""

from __future__ import annotations

import argparse
from pathlib import Path

from kcapture.errors import UsageError

FORMATS = ("bvh", "csv", "trc", "c3d", "robot-angles", "rrd")


def register(sub) -> None:
    p = sub.add_parser("export", help="export fused motion as BVH, CSV, TRC, C3D or robot angles",
                       description="Write one person's fused motion in another program's format. "
                                   "BVH, TRC and C3D are resampled to --fps; CSV and robot angles "
                                   "keep one row per fused frame.")
    p.add_argument("--fused", type=Path, required=True, help="fused JSON lines file")
    p.add_argument("--format", required=True, metavar="FORMAT", help=" | ".join(FORMATS))
    p.add_argument("--out", type=Path, required=True, help="output file")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate of BVH, TRC and C3D (default 30)")
    p.add_argument("--person", type=int, default=None,
                   help="body id to export (default: the first body in the file)")
    p.add_argument("--rig", type=Path, default=None,
                   help="rig.yaml, to draw the sensors in an rrd export (optional)")
    p.add_argument("--robot-limits", type=Path, default=None,
                   help="joint limits YAML for robot-angles (default: built-in Pepper limits, "
                        "as in calibration/robot.yaml)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from kcapture.export import check_fps, load_track

    if args.format not in FORMATS:
        raise UsageError(f"unknown format {args.format!r} (known: {', '.join(FORMATS)})")
    check_fps(args.fps)
    if args.format == "rrd":
        return _export_rrd(args)
    if args.format == "robot-angles":
        from kcapture.export.robot import load_limits, write_robot_angles
        from kcapture.formats.fused import read_fused

        limits = load_limits(args.robot_limits)
        frames = list(read_fused(args.fused))
        n = write_robot_angles(args.out, frames, limits, person=args.person)
        print(f"{args.out}: {n} frames of robot joint angles")
        return 0
    track = load_track(args.fused, args.person)
    if args.format == "bvh":
        from kcapture.export.bvh import write_bvh

        motion = write_bvh(args.out, track, args.fps)
        print(f"{args.out}: person {track.body_id}, {len(motion.t)} frames at {args.fps:g} fps, "
              f"{int(motion.filled.sum())} joint samples filled, forward kinematics within "
              f"{motion.fk_error_max_m * 100:.1f} cm (mean {motion.fk_error_mean_m * 100:.2f} cm); "
              f"input bone lengths vary by up to {motion.bone_std_max_m * 100:.1f} cm (std, "
              f"{motion.bone_std_worst})")
    elif args.format == "csv":
        from kcapture.export.tables import write_csv

        write_csv(args.out, track)
        print(f"{args.out}: person {track.body_id}, {len(track.t)} frames")
    elif args.format == "trc":
        from kcapture.export.tables import write_trc

        n = write_trc(args.out, track, args.fps)
        print(f"{args.out}: person {track.body_id}, {n} frames at {args.fps:g} fps")
    else:
        from kcapture.export.c3d import write_c3d

        n = write_c3d(args.out, track, args.fps)
        print(f"{args.out}: person {track.body_id}, {n} frames at {args.fps:g} fps")
    return 0


def _export_rrd(args: argparse.Namespace) -> int:
    """Every fused body of the file (and the rig's sensors) as a rerun recording."""
    from kcapture.export.rrd import RerunSink
    from kcapture.formats.fused import read_fused
    from kcapture.formats.rig import read_rig

    if args.out.suffix != ".rrd":
        raise UsageError(f"--out: a rerun recording ends in .rrd, got {args.out.name}")
    rig = read_rig(args.rig) if args.rig else None
    frames = list(read_fused(args.fused))
    sink = RerunSink(args.out, rig, rig.intrinsics_found() if rig else None)
    try:
        for frame in frames:
            sink.write(frame)
    except BaseException:
        sink.abort()
        raise
    sink.close()
    sensors = f" and {len(rig.sensors)} sensors" if rig else ""
    print(f"{args.out}: {len(frames)} fused frames{sensors}; open it with `rerun {args.out}`")
    return 0
