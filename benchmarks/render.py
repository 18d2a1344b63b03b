"""Time of headless renders (Open3D OffscreenRenderer on this machine's Vulkan device).

Baseline: an empty scene of the same size in the same worker, i.e. the fixed cost of one frame
(hand-over to the worker process, Filament's frame, read-back). Prints seconds and ratios.
Run: .venv/bin/python benchmarks/render.py
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from kcapture import render
from kcapture.skeleton import N_JOINTS


def timed(renderer, primitives, camera, repeats: int = 5) -> float:
    """Median wall time (s) of `repeats` renders."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        renderer.render(primitives, camera)
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def main() -> None:
    rng = np.random.default_rng(0)
    joints = rng.normal([0, 1, 2.5], 0.3, (N_JOINTS, 3))
    states = np.full(N_JOINTS, 2, np.uint8)
    skeleton = (render.grid_primitives(np.array([0, 0, 2.5])) + render.axes_primitives()
                + render.skeleton_primitives(joints, states, render.FUSED_COLOUR)
                + sum((render.skeleton_primitives(joints + rng.normal(0, 0.03, joints.shape), states,
                                                  render.SENSOR_COLOURS[i], 0.018, 2.5)
                       for i in range(4)), []))
    cloud = [render.cloud_primitive(rng.uniform([-3, 0, 0], [3, 2.5, 6], (200_000, 3)),
                                    render.SENSOR_COLOURS[0], 3.0)]
    print(f"{'size':>10} {'scene':>26} {'median s':>9} {'x empty':>8}")
    for size in ((320, 240), (1280, 720)):
        start = time.perf_counter()
        with render.Renderer(size) as renderer:
            started = time.perf_counter() - start
            camera = render.camera_preset("iso", np.array([0, 1, 2.5]), 1.5, size)
            empty = timed(renderer, [], camera)
            print(f"{f'{size[0]}x{size[1]}':>10} {'worker start + warm-up':>26} {started:9.3f}")
            print(f"{f'{size[0]}x{size[1]}':>10} {'empty (baseline)':>26} {empty:9.3f} {1.0:8.2f}")
            for name, prims in (("skeleton, 4 sensors, grid", skeleton), ("cloud of 200k points", cloud)):
                t = timed(renderer, prims, camera)
                print(f"{f'{size[0]}x{size[1]}':>10} {name:>26} {t:9.3f} {t / empty:8.2f}")


if __name__ == "__main__":
    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args()  # --help, no options
    main()
