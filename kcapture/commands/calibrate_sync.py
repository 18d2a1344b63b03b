"""`kcapture calibrate-sync`: time offsets (eq. 3) and dmax (eq. 7) from the calibration motion."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser(
        "calibrate-sync", help="time offsets and per-joint dmax from the calibration motion",
        description="From each sensor's <sensor>/calib_motion.kcrec (or one recording of all sensors, "
                    "e.g. from kcapture run --record), estimate its time_offset to the main sensor "
                    "(the paper's eq. 3, refined below one frame) and the per-joint dmax of eq. 7; "
                    "write both into rig.yaml and print them like the paper's Table 1.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--session", type=Path, help="session folder")
    src.add_argument("--recording", type=Path,
                     help="one recording holding every sensor's datagrams (told apart by sensor_id)")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate with --recording (default 30)")
    p.add_argument("--rig", type=Path, required=True, help="rig.yaml with the sensors' extrinsics")
    p.add_argument("--f-max-s", type=float, default=1.0,
                   help="search window of eq. 3, seconds either side of the prior (default 1.0)")
    p.add_argument("--prior", choices=("arrival", "rig"), default="arrival",
                   help="centre of the search: the offset implied by the recordings' receive times "
                        "(one recorder clock; the default) or rig.yaml's current time_offset")
    p.add_argument("--take", default="calib_motion", help="recording name (default calib_motion)")
    p.add_argument("--out", type=Path, help="where to write the rig (default: --rig, in place)")
    p.set_defaults(func=run)


def read_track(path: Path):
    """Decode a recording into a sync.Track; returns (track, counts of datagrams by outcome)."""
    from kcapture.recording import decode_recording
    from kcapture.sync import track_from_frames

    frames, arrivals, counts = decode_recording(path)
    return track_from_frames(frames, arrivals), counts


def read_tracks(path: Path, rig) -> dict:
    """One recording of several sensors split into a sync.Track per rig sensor (by sensor_id);
    malformed datagrams and unknown sensor ids are reported on stderr."""
    from kcapture.recording import decode_recording
    from kcapture.sync import track_from_frames

    frames, arrivals, counts = decode_recording(path)
    by_id = {s.sensor_id: name for name, s in rig.sensors.items()}
    unknown = sorted({f.sensor_id for f in frames} - set(by_id))
    _report_bad(path.name, counts)
    if unknown:
        print(f"{path.name}: ignored datagrams of sensor ids not in the rig: "
              f"{', '.join(map(str, unknown))}", file=sys.stderr)
    return {name: track_from_frames([f for f in frames if f.sensor_id == sid],
                                    [a for f, a in zip(frames, arrivals) if f.sensor_id == sid])
            for sid, name in by_id.items()}


def _report_bad(where: str, counts: dict) -> None:
    bad = {k: v for k, v in counts.items() if k != "ok"}
    if bad:
        print(f"{where}: skipped malformed datagrams: {', '.join(f'{k} {v}' for k, v in bad.items())}",
              file=sys.stderr)


def sync_session(session, rig, take: str = "calib_motion", f_max_s: float = 1.0,
                 prior: str = "arrival"):
    """Time offsets and dmax of every sensor from a session's `take` recordings (the library form of
    the command, for `kcapture run` and scripts); see `sync_tracks` for what it returns."""
    missing = [n for n in rig.names if not session.recording(n, take).is_file()]
    if missing:
        raise ValueError(f"no {take} recording for {', '.join(missing)} in {session.root}")
    tracks = {}
    for name in rig.names:
        tracks[name], counts = read_track(session.recording(name, take))
        _report_bad(name, counts)
    main = rig.world if rig.world in rig.sensors else session.main
    return sync_tracks(tracks, rig, main, session.fps, f_max_s, prior)


def sync_tracks(tracks: dict, rig, main: str, fps: float = 30.0, f_max_s: float = 1.0,
                prior: str = "arrival"):
    """Eq. 3 and eq. 7 for the sync.Track of every rig sensor. Returns (rig with time_offset and
    fusion.dmax set, {name: OffsetResult} of the non-main sensors, {name: DmaxResult}, main sensor
    name, frames of the main sensor). CalibrationError names the sensor that failed."""
    import math

    from kcapture.errors import CalibrationError
    from kcapture.sync import estimate_dmax, estimate_offset, prior_from_arrivals

    if prior not in ("arrival", "rig"):
        raise ValueError(f"prior: expected arrival or rig, got {prior!r}")
    if main not in rig.sensors:
        raise ValueError(f"main sensor {main!r} is not in the rig ({', '.join(rig.names)})")
    main_offset = rig.sensors[main].time_offset
    results, dmax = {}, {}
    for name in rig.names:
        try:
            dmax[name] = estimate_dmax(tracks[name], fps)
        except CalibrationError as e:
            raise CalibrationError(f"{name}: {e}") from e
        if name == main:
            continue
        centre = rig.sensors[name].time_offset
        if prior == "arrival":
            guess = prior_from_arrivals(tracks[main], tracks[name], main_offset)
            centre = guess if math.isfinite(guess) else centre
        try:
            results[name] = estimate_offset(
                tracks[main], tracks[name], rig.sensors[main].T_world_from_sensor,
                rig.sensors[name].T_world_from_sensor, main_offset=main_offset, prior=centre,
                f_max_s=f_max_s, fps=fps)
        except CalibrationError as e:
            raise CalibrationError(f"{name} against {main}: {e}") from e
    for name, r in results.items():
        rig = rig.replace_sensor(name, time_offset=r.time_offset)
    rig = rig.with_dmax({name: d.dmax for name, d in dmax.items()})
    return rig, results, dmax, main, len(tracks[main])


def run(args: argparse.Namespace) -> int:
    from kcapture.rig import read_rig, write_rig
    from kcapture.session import read_session
    from kcapture.skeleton import JOINT_NAMES

    rig = read_rig(args.rig)
    if args.session is not None:
        rig, results, dmax, main, n_main = sync_session(read_session(args.session), rig, args.take,
                                                        args.f_max_s, args.prior)
    else:
        if rig.world not in rig.sensors:
            raise ValueError(f"{args.rig}: world is {rig.world!r}; with --recording the main sensor is "
                             "the rig's world sensor, so use --session")
        rig, results, dmax, main, n_main = sync_tracks(read_tracks(args.recording, rig), rig, rig.world,
                                                       args.fps, args.f_max_s, args.prior)
    out = args.out or args.rig
    write_rig(out, rig)

    print("time offsets (world time = sensor time + time_offset)")
    print(f"{'sensor':<8}{'offset ms':>11}{'shift':>7}{'subframe':>10}{'pairs':>7}{'swapped':>9}"
          f"{'rms mm':>8}{'agree':>7}")
    print(f"{main:<8}{rig.sensors[main].time_offset * 1e3:>11.2f}   (main sensor, {n_main} frames)")
    for name, r in results.items():
        print(f"{name:<8}{r.time_offset * 1e3:>11.2f}{r.shift_frames:>7d}{r.subframe:>+10.2f}"
              f"{r.pairs:>7d}{r.swapped:>9d}{r.rms_m * 1e3:>8.1f}{r.agreement:>7.2f}")
    print()
    print("dmax, metres per frame (the paper's Table 1)")
    print(f"{'joint':<15}" + "".join(f"{n:>9}" for n in rig.names))
    for j, joint in enumerate(JOINT_NAMES):
        print(f"{joint:<15}" + "".join(
            f"{dmax[n].dmax[j]:>8.3f}{'*' if dmax[n].filled[j] else ' '}" for n in rig.names))
    if any(d.filled.any() for d in dmax.values()):
        print("* never Tracked in two consecutive frames: the sensor's largest dmax is used")
    print(f"wrote {out}", file=sys.stderr)
    return 0
