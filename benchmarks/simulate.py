"""Simulator speed and tracker statistics.

    .venv/bin/python benchmarks/simulate.py [--quick]

Prints: occlusion by analytic capsules against Open3D RaycastingScene (the baseline, same test on
triangles); `simulate_take` against real time; `kcapture simulate` (2 sensors, 20 s) with images
against --no-images; tracking rates of single sensors and their union per layout, against the paper.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from kcapture.simulator import SimConfig, build_rig, simulate_take
from kcapture.simulator.body import occluded_joints, occluded_joints_raycast
from kcapture.skeleton import END_JOINTS, TrackingState
from kcapture.transforms import apply, invert

KCAPTURE = Path(sys.executable).with_name("kcapture")


def _timed(fn, *args, **kw):
    start = time.perf_counter()
    out = fn(*args, **kw)
    return out, time.perf_counter() - start


def occlusion(n_frames: int) -> None:
    config = SimConfig(n_people=3, motions=("pass",), duration=n_frames / 30.0)
    rig = build_rig(config)
    take = simulate_take(config, rig)
    s = rig.sensors[0]
    joints = apply(invert(s.T_room_from_sensor), take.choreography.joints(take.capture_world_t[s.name]))
    heights = take.choreography.heights
    fast, t_fast = _timed(occluded_joints, joints, heights)
    slow, t_slow = _timed(lambda: np.stack([occluded_joints_raycast(j, heights) for j in joints]))
    print(f"occlusion, 3 people x 25 joints, {len(joints)} frames: analytic {t_fast * 1e3:.0f} ms, "
          f"RaycastingScene {t_slow * 1e3:.0f} ms (ratio {t_slow / t_fast:.0f}x), "
          f"agreement {np.mean(fast == slow) * 100:.2f} %")


def take_speed() -> None:
    for sensors, people in ((2, 1), (4, 3)):
        config = SimConfig(layout="ring" if sensors > 2 else "front-back", n_sensors=sensors,
                           n_people=people, duration=20.0)
        _, elapsed = _timed(simulate_take, config, build_rig(config))
        print(f"simulate_take {sensors} sensors x {people} people x 20 s: {elapsed:.2f} s "
              f"({20.0 / elapsed:.0f}x faster than real time)")


def command_speed() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        times = {}
        for label, extra in (("no images", ["--no-images"]), ("images", [])):
            out = Path(tmp) / label.replace(" ", "_")
            start = time.perf_counter()
            subprocess.run([str(KCAPTURE), "simulate", "--out", str(out), "--duration", "20", "--quiet",
                            *extra], check=True)
            times[label] = time.perf_counter() - start
            size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 1e6
            print(f"kcapture simulate 2 sensors, 20 s take + 15 s calib motion, {label}: "
                  f"{times[label]:.1f} s, {size:.1f} MB")
        print(f"  images cost {times['images'] / times['no images']:.1f}x the skeleton-only run")


def rates(seeds: range) -> None:
    print("tracking rate (Tracked joint-frames / joint-frames with the person present), mean over seeds "
          f"{seeds.start}-{seeds.stop - 1}; paper: 85.6 % / 84.3 % single, 92.5 % fused")
    cases = (("front-back", 2, 1, ("calib", "turn")), ("front-back", 2, 1, ("calib", "walk", "turn")),
             ("ring", 4, 1, ("walk", "turn")), ("front-back", 2, 3, ("pass",)), ("ring", 4, 3, ("pass",)))
    for layout, n, people, motions in cases:
        singles, ends, unions = [], [], []
        for seed in seeds:
            config = SimConfig(layout=layout, n_sensors=n, n_people=people, motions=motions, seed=seed)
            rig = build_rig(config)
            take = simulate_take(config, rig)
            tracked = {k: take.true_states[k] == TrackingState.Tracked for k in rig.names}
            singles.append([v.mean() for v in tracked.values()])
            ends.append([v[..., list(END_JOINTS)].mean() for v in tracked.values()])
            t0 = take.capture_world_t["k0"]
            union = tracked["k0"].copy()
            for k in rig.names[1:]:
                tk = take.capture_world_t[k]
                idx = np.clip(np.searchsorted(tk, t0), 0, len(tk) - 1)
                union |= tracked[k][idx]
            unions.append(union.mean())
        single = np.mean(singles, axis=0) * 100
        end = np.mean(ends, axis=0) * 100
        print(f"  {layout:10s} {n} sensors {people} people {'+'.join(motions):16s} single "
              f"{' / '.join(f'{v:.1f}' for v in single)} %, "
              f"end joints {' / '.join(f'{v:.1f}' for v in end)} %, union {np.mean(unions) * 100:.1f} %")


def _jitter_mm(joints: np.ndarray, fps: float) -> tuple[float, float]:
    """RMS (mm) of joints (F, 25, 3) about their 1 s moving mean: (torso, end joints)."""
    from scipy.ndimage import uniform_filter1d

    residual = joints - uniform_filter1d(joints, int(round(fps)), axis=0, mode="nearest")
    rms = np.sqrt((residual ** 2).sum(-1).mean(0)) * 1000
    return float(rms[[0, 1, 2, 20]].mean()), float(rms[list(END_JOINTS)].mean())


def real_data_comparison() -> None:
    """Standing jitter and two-view disagreement: KinectMultiTrack's real logs against the simulator."""
    from kcapture.evaluation.kinectmultitrack import read_multitrack, view_distance
    from kcapture.simulator import SimRig, SimSensor
    from kcapture.transforms import look_at

    data = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kinect2x_kinectmultitrack"
    if not data.is_dir():
        print("real data not present: skipping the comparison with KinectMultiTrack")
        return
    for path, label, angle in ((sorted(data.glob("*Kinect_0*.csv"))[0], "parallel", 0.0),
                               (sorted(data.glob("*Kinect_1*.csv"))[0], "45 deg", 45.0)):
        real = read_multitrack(path).select(1)
        view = real.joints[:, 0]
        ok = np.isfinite(view).all(axis=(1, 2))
        torso, end = _jitter_mm(view[ok], 30.0)
        # The simulator: a person standing 2.4 m from two sensors `angle` apart, true rig.
        config = SimConfig(motions=("stand",), duration=10.0, seed=0)
        sensors = []
        for i, a in enumerate((0.0, np.radians(angle))):
            eye = np.array([2.4 * np.sin(a) + (0.6 if angle == 0 and i else 0.0), 1.0, 2.4 * np.cos(a)])
            intr = build_rig(config).sensors[i].intrinsics
            sensors.append(SimSensor(f"k{i}", i, look_at(eye, np.array([eye[0] * (angle == 0), 0.9, 0.0])),
                                     intr))
        rig = SimRig(sensors, "k0", invert(sensors[0].T_room_from_sensor))
        take = simulate_take(config, rig)
        world, raw = [], []
        for s in sensors:
            pos = np.stack([f.positions[0] for f in take.frames[s.name]])
            raw.append(pos)
            tracked = take.true_states[s.name][:, 0] == TrackingState.Tracked
            world.append(np.where(tracked[..., None], apply(rig.T_world_from_sensor(s.name), pos), np.nan))
        n = min(len(w) for w in world)
        sim_torso, sim_end = _jitter_mm(raw[0], 30.0)
        real_d = view_distance(real.joints) * 100
        sim_d = view_distance(np.stack([w[:n] for w in world], 1)) * 100
        print(f"standing, two sensors {label}: view distance real {real_d:.1f} cm (with its calibration "
              f"residual), simulated {sim_d:.1f} cm; jitter (rms about 1 s mean) torso / end joints "
              f"real {torso:.1f} / {end:.1f} mm, simulated {sim_torso:.1f} / {sim_end:.1f} mm")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames and seeds, no command run")
    args = parser.parse_args()
    real_data_comparison()
    occlusion(30 if args.quick else 120)
    take_speed()
    rates(range(2) if args.quick else range(5))
    if not args.quick:
        command_speed()


if __name__ == "__main__":
    main()
