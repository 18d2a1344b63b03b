"""Time synchronisation (eq. 3) on simulated calibration motions, against the paper's whole-frame eq. 3.

For each layout, calibration-motion length and seed: the simulator's sensors (true extrinsics, clock
offsets up to 0.5 s, drift up to 50 ppm, frame phases, 2-15 ms network jitter) record a calibration
motion; kcapture.calibration.sync estimates each sensor's time_offset. Printed per case: the error of
- eq3-frame: the paper's eq. 3 alone (the best whole-frame shift), the baseline;
- plain: sub-frame refinement without the left/right-mirror-invariant cost;
- kcapture: sub-frame refinement with the mirror-invariant cost (what calibrate-sync does);
as mean |error| and max |error| in ms over all non-main sensors and seeds, whole-frame misses
(|error| > half a frame), and the ratio baseline / kcapture. Usage:

    .venv/bin/python benchmarks/sync_eval.py [--seeds 5] [--quick]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from kcapture.calibration.sync import estimate_offset, prior_from_arrivals, track_from_frames
from kcapture.simulator import SimConfig, build_rig, simulate_take

CASES = (("front-back", 2), ("arc", 3), ("ring", 4))


def run_case(layout: str, n_sensors: int, duration: float, seeds: int) -> dict[str, np.ndarray]:
    errors: dict[str, list[float]] = {"eq3-frame": [], "plain": [], "kcapture": []}
    seconds = []
    for seed in range(seeds):
        config = SimConfig(layout=layout, n_sensors=n_sensors, seed=seed)
        sim_rig = build_rig(config)
        take = simulate_take(config, sim_rig, motions=("calib",), duration=duration)
        tracks = {n: track_from_frames(take.frames[n], take.arrival_world_t[n]) for n in sim_rig.names}
        main = sim_rig.main
        mid = float(np.mean(take.t))
        for name in sim_rig.names:
            if name == main:
                continue
            true = sim_rig.sensor(name).time_offset(mid)
            args = (tracks[main], tracks[name], sim_rig.T_world_from_sensor(main),
                    sim_rig.T_world_from_sensor(name))
            prior = prior_from_arrivals(tracks[main], tracks[name])
            t0 = time.perf_counter()
            r = estimate_offset(*args, prior=prior)
            seconds.append(time.perf_counter() - t0)
            plain = estimate_offset(*args, prior=prior, mirror_invariant=False)
            errors["kcapture"].append(r.time_offset - true)
            errors["eq3-frame"].append(r.whole_frame_offset - true)
            errors["plain"].append(plain.time_offset - true)
    out = {k: 1e3 * np.array(v) for k, v in errors.items()}
    out["seconds"] = np.array(seconds)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="one layout, 15 s only, 2 seeds")
    args = parser.parse_args()
    durations = (15.0,) if args.quick else (15.0, 30.0)
    cases = CASES[:1] if args.quick else CASES
    seeds = 2 if args.quick else args.seeds
    half_frame_ms = 0.5e3 / 30.0
    print(f"{'layout':<11}{'calib s':>8}{'pairs':>6}  {'method':<10}{'mean |e| ms':>12}{'max |e| ms':>11}"
          f"{'misses':>7}")
    for layout, n in cases:
        for duration in durations:
            res = run_case(layout, n, duration, seeds)
            for method in ("eq3-frame", "plain", "kcapture"):
                e = np.abs(res[method])
                print(f"{layout:<11}{duration:>8.0f}{len(e):>6d}  {method:<10}{e.mean():>12.2f}"
                      f"{e.max():>11.2f}{int((e > half_frame_ms).sum()):>7d}")
            ratio = np.abs(res["eq3-frame"]).mean() / np.abs(res["kcapture"]).mean()
            print(f"{'':<25}eq3-frame / kcapture mean error: {ratio:.1f}x; "
                  f"{1e3 * res['seconds'].mean():.0f} ms per sensor pair")


if __name__ == "__main__":
    main()
