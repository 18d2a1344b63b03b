"""Peak memory and time per minute of take of `kcapture fuse` and `kcapture eval` on long takes.

A 4-sensor, 3-person take is simulated once (60 s by default) and tiled to 1, 5 and 20 minutes:
each repetition shifts the datagrams' arrival times, sensor timestamps and seq numbers (and the
ground truth) by the length of the take, so the long takes are the same motion played again. Each
command runs in its own process; its peak RSS and CPU time (user + system: the machine is shared,
and wall time counts the other jobs' load) come from `wait4`. Streaming holds when peak RSS stays
flat across the lengths and the CPU time per minute of take stays constant: the ratios against the
1-minute take of the same run are printed.

    .venv/bin/python benchmarks/memory.py                      # 1, 5, 20 minutes, mean fusion
    .venv/bin/python benchmarks/memory.py --minutes 1,5 --fusion robust
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from kcapture.formats.protocol import HEADER_SIZE, SEQ_MODULUS
from kcapture.formats.recording import read_recording, write_recording
from kcapture.formats.session import read_session

_SEQ_TS = struct.Struct("<IQ")  # seq at offset 8, timestamp_us at offset 12 of the header
KCAPTURE = [sys.executable, "-m", "kcapture"]


def simulate(out: Path, seconds: float, seed: int) -> None:
    subprocess.run([*KCAPTURE, "simulate", "--out", str(out), "--no-images", "--sensors", "4",
                    "--people", "3", "--layout", "ring", "--duration", str(seconds), "--seed", str(seed),
                    "--quiet", "--force"], check=True)


def tile(base: Path, out: Path, repeats: int) -> None:
    """`base`'s take played `repeats` times in a row, as a new session folder `out`."""
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(base, out, ignore=shutil.ignore_patterns("*.kcrec", "*.jsonl"))
    session = read_session(base)
    takes = {name: list(read_recording(session.recording(name))) for name in session.sensor_names}
    arrivals = [a for records in takes.values() for a, _ in records]
    period_us = max(arrivals) - min(arrivals) + round(1e6 / session.fps)
    for name, records in takes.items():
        seqs = [_SEQ_TS.unpack_from(d, 8)[0] for _, d in records if len(d) >= HEADER_SIZE]
        seq_span = max(seqs) - min(seqs) + 1
        tiled = []
        for k in range(repeats):
            for arrival, data in records:
                d = bytearray(data)
                if len(d) >= HEADER_SIZE:
                    seq, ts = _SEQ_TS.unpack_from(d, 8)
                    _SEQ_TS.pack_into(d, 8, (seq + k * seq_span) % SEQ_MODULUS, ts + k * period_us)
                tiled.append((arrival + k * period_us, bytes(d)))
        write_recording(out / name / "take.kcrec", tiled)
    with np.load(base / "truth" / "joints.npz") as z:
        t, joints, present = z["t"], z["joints"], z["present"]
    np.savez(out / "truth" / "joints.npz",
             t=np.concatenate([t + k * period_us * 1e-6 for k in range(repeats)]),
             joints=np.concatenate([joints] * repeats), present=np.concatenate([present] * repeats))


def measure(argv: list[str]) -> tuple[float, float, float]:
    """(wall seconds, CPU seconds, peak RSS in MB) of one kcapture command in its own process.

    The child's ru_maxrss starts at this process's resident size when it forks (and the mark
    survives exec), so this process stays small: the tiling runs in a child of its own."""
    started = time.perf_counter()
    proc = subprocess.Popen([*KCAPTURE, *argv], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    elapsed = time.perf_counter() - started
    err = proc.stderr.read().decode()
    proc.stderr.close()
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"kcapture {' '.join(argv)} failed:\n{err}")
    return elapsed, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024.0  # ru_maxrss: KB on Linux


def flood(base: Path, n_forged: int, fusion: str) -> None:
    """The base take through the collector, clean and with `n_forged` datagrams from as many forged
    source addresses (every sensor allowlisted at 127.0.0.1): memory growth, report size, and
    whether the fused stream is unchanged."""
    import dataclasses

    from kcapture.formats.fused import frame_to_json
    from kcapture.formats.rig import read_rig
    from kcapture.fusion import make_fuser
    from kcapture.live.collector import Collector
    from kcapture.live.sinks import ListSink

    rig = read_rig(base / "truth" / "rig.yaml")
    rig = dataclasses.replace(rig, sensors={n: dataclasses.replace(s, address=("127.0.0.1",))
                                            for n, s in rig.sensors.items()})
    session = read_session(base)
    records = sorted(r for name in session.sensor_names for r in read_recording(session.recording(name)))
    per_real = max(1, n_forged // len(records))

    def run(forged: bool):
        sink = ListSink()
        c = Collector(rig, make_fuser(fusion, rig), [sink])
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        started = time.perf_counter()
        n = 0
        for arrival, data in records:
            c.feed(data, arrival, "127.0.0.1")
            if forged:
                for _ in range(per_real):
                    c.feed(data, arrival, f"10.{n >> 16 & 255}.{n >> 8 & 255}.{n & 255}")
                    n += 1
        c.poll(records[-1][0] * 1e-6 + 5.0)
        c.flush()
        elapsed = time.perf_counter() - started
        grown = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
        return [frame_to_json(f) for f in sink.frames], c.stats(), n, elapsed, grown

    clean, _, _, clean_s, _ = run(False)
    flooded, stats, n, flood_s, grown = run(True)
    print(f"flood: {len(records)} real datagrams + {n} from {n} forged source addresses "
          f"(allowlist 127.0.0.1), fusion {fusion}")
    print(f"  fused frames {len(flooded)} (clean run {len(clean)}), identical: {flooded == clean}")
    print(f"  address counters {len(stats.address)} keys, report {len(stats.report())} characters, "
          f"peak RSS growth {grown:.1f} MB over the flooded run")
    print(f"  collector time {flood_s:.1f} s ({1e6 * (flood_s - clean_s) / max(n, 1):.1f} us per forged "
          f"datagram; clean run {clean_s:.1f} s)")


def main() -> None:
    if sys.argv[1:2] == ["--tile"]:  # the child that writes one tiled session
        tile(Path(sys.argv[2]), Path(sys.argv[3]), int(sys.argv[4]))
        return
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", default="1,5,20", help="take lengths in minutes (default 1,5,20)")
    p.add_argument("--fusion", default="mean", help="fusion mode of `fuse` (default mean: fastest)")
    p.add_argument("--base-seconds", type=float, default=60.0, help="length of the simulated take")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--keep", type=Path, help="work in this folder and keep it (default: a temporary one)")
    p.add_argument("--flood", type=int, default=0, metavar="N",
                   help="also feed the base take with N datagrams from forged addresses (e.g. 1100000)")
    args = p.parse_args()
    minutes = [int(m) for m in args.minutes.split(",") if m]
    work = args.keep or Path(tempfile.mkdtemp(prefix="kcapture-memory-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        base = work / "base"
        if not (base / "session.yaml").is_file():
            simulate(base, args.base_seconds, args.seed)
        rows = []
        for m in minutes:
            repeats = max(1, round(m * 60 / args.base_seconds))
            session = work / f"take_{m}min"
            subprocess.run([sys.executable, __file__, "--tile", str(base), str(session), str(repeats)],
                           check=True)
            fused = session / "fused.jsonl"
            _, fuse_s, fuse_mb = measure(["fuse", "--session", str(session), "--rig",
                                       str(session / "truth/rig.yaml"), "--fusion", args.fusion,
                                       "--out", str(fused)])
            _, eval_s, eval_mb = measure(["eval", "--session", str(session), "--fused", str(fused)])
            size_mb = sum(f.stat().st_size for f in session.glob("*/take.kcrec")) / 2**20
            rows.append((m, size_mb, fuse_mb, fuse_s / m, eval_mb, eval_s / m))
            if args.keep is None:
                shutil.rmtree(session)
        if args.flood:  # last: it grows this process
            flood(base, args.flood, args.fusion)
        if not rows:
            return
        print(f"4 sensors (ring), 3 people, fusion {args.fusion}; each command in its own process")
        print("s/min: CPU seconds (user + system) per minute of take")
        print(f"{'minutes':>8}{'kcrec MB':>10}{'fuse RSS MB':>13}{'fuse s/min':>12}{'eval RSS MB':>13}"
              f"{'eval s/min':>12}")
        for m, size, fmb, fs, emb, es in rows:
            print(f"{m:>8d}{size:>10.1f}{fmb:>13.1f}{fs:>12.2f}{emb:>13.1f}{es:>12.2f}")
        first = rows[0]
        for m, _, fmb, fs, emb, es in rows[1:]:
            print(f"{m} min / {first[0]} min: fuse RSS x{fmb / first[2]:.2f}, fuse time per minute "
                  f"x{fs / first[3]:.2f}; eval RSS x{emb / first[4]:.2f}, eval time per minute "
                  f"x{es / first[5]:.2f}")
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
