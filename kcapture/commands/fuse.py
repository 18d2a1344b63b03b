"""`kcapture fuse`: the live alignment and fusion, offline over a session's recordings."""

from __future__ import annotations

import argparse
import sys

from kcapture.commands.args import add_alignment_args
from kcapture.commands.outputs import add_output_args, make_outputs
from kcapture.errors import FormatError, KcaptureError


def register(sub) -> None:
    p = sub.add_parser("fuse", help="align and fuse recordings offline (same output as live)",
                       description="Replay recordings through the collector's checks, time alignment "
                                   "and fusion, on their recorded arrival times, and write fused JSON "
                                   "lines: the output `kcapture run` gave for the same packets.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--session", metavar="DIR", help="a session folder: <sensor>/<take>.kcrec")
    src.add_argument("--recording", metavar="FILE", action="append",
                     help="a .kcrec recording (e.g. from run --record); repeatable")
    p.add_argument("--rig", required=True, help="rig.yaml")
    p.add_argument("--take", default="take", help="the session's take (default take)")
    add_alignment_args(p)
    p.add_argument("--out", required=True, help="fused JSON lines file (or - for stdout)")
    add_output_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from kcapture.formats.rig import read_rig
    from kcapture.formats.session import read_session
    from kcapture.live.alignment import AlignerConfig
    from kcapture.live.offline import fuse_records, merge_records, resolve_fusion
    from kcapture.live.sinks import JsonlSink

    rig = read_rig(args.rig)
    fps = args.fps
    if args.session:
        session = read_session(args.session)
        recordings = {name: session.recording(name, args.take) for name in session.sensor_names}
        missing = [str(p) for p in recordings.values() if not p.is_file()]
        if missing:
            raise FormatError(f"take {args.take!r}: recording(s) not found: {', '.join(missing)}")
        if fps == 30.0:
            fps = session.fps
    else:
        recordings = {path: path for path in args.recording}
    config = AlignerConfig(fps=fps, latency_s=args.latency_ms * 1e-3)
    fusion = resolve_fusion(args.fusion)
    outputs = make_outputs(args, rig, fps=fps, latency_s=0.0, replay=True)
    # Streamed: records are read, fused and written one at a time, so memory does not grow with
    # the take; the JSON lines go to <out>.part, renamed to <out> only when the fusion completed.
    out = JsonlSink(args.out)
    cuts = []
    try:
        _, stats = fuse_records(merge_records(recordings, salvage=True, cuts=cuts), rig, fusion, config,
                                wrap_fuser=outputs.wrap, limb_chains=args.limb_chains,
                                sinks=[out, *outputs.sinks], keep=False)
    except BaseException:
        out.abort(keep=False)
        for sink in outputs.sinks:
            getattr(sink, "abort", sink.close)()
        raise
    for sink in [out, *outputs.sinks]:
        sink.close()
    if out.failed is not None:
        raise KcaptureError(f"{args.out}: {out.failed} (the partial output is left in {args.out}.part)")
    salvaged = "".join(f"\n  salvaged: {cut}" for cut in cuts)
    corrections = outputs.report()
    corrections = f"\n{corrections}" if corrections else ""
    print(f"kcapture fuse: {stats.fused} fused frames ({fusion}) -> {args.out}\n{stats.report()}{salvaged}"
          f"{corrections}", file=sys.stderr)
    return 0
