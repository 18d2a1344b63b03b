"""Intrinsic calibration: kcapture (robust) against plain OpenCV, and the time for 30 views.

Run: .venv/bin/python benchmarks/intrinsics.py [--seeds 3] [--skip-hd]

1. Accuracy with spoiled views. Per seed, 27 simulated 16-bit IR views (512 x 424, with the simulator's
   empty and partial views) plus 3 spoiled ones: the board moved while the image was read out (rolling
   shutter: the image is composed of 12 row bands rendered along a 4 degree, 2 cm motion). Baseline:
   OpenCV's CharucoDetector, matchImagePoints and cv2.calibrateCamera once on every view with at least
   6 corners, no rejection. Both read the images with kcapture's load_gray, so the comparison isolates the
   robust rejection. Prints the focal-length errors against the truth and their ratio.
2. Speed: detection plus calibration of 30 views at 512 x 424 and at 1920 x 1080, both pipelines.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from kcapture.calibration.detection import load_gray
from kcapture.calibration.intrinsics import calibrate, detect_images
from kcapture.formats.board import Board
from kcapture.formats.camera import Intrinsics
from kcapture.simulator.boards import render_board_image, sample_intrinsic_views
from kcapture.transforms import rotation_from_axis_angle

BOARD = Board()
IR = Intrinsics((512, 424), 366.1, 365.2, 256.3, 207.9, (0.088, -0.262, 0.0004, -0.0002, 0.091), "k0_ir")
HD = Intrinsics((1920, 1080), 1060.0, 1058.0, 955.0, 538.0, (0.04, -0.06, 0.0005, -0.0003, 0.01), "k0_rgb")


def rolling_shutter_view(intr: Intrinsics, T: np.ndarray, rng: np.random.Generator, bands: int = 12,
                         rot_deg: float = 4.0, shift_m: float = 0.02) -> np.ndarray:
    """A view whose rows were exposed while the board moved: `bands` row bands along one motion."""
    axis = rng.normal(size=3)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    w, h = intr.image_size
    out = np.zeros((h, w), np.uint16)
    for k in range(bands):
        f = k / (bands - 1) - 0.5
        T_k = T.copy()
        T_k[:3, :3] = rotation_from_axis_angle(axis, np.radians(rot_deg * f)) @ T[:3, :3]
        T_k[:3, 3] = T[:3, 3] + direction * shift_m * f
        r0, r1 = k * h // bands, (k + 1) * h // bands
        out[r0:r1] = render_board_image(BOARD, intr, T_k, np.random.default_rng([k, 99]))[r0:r1]
    return out


def write_set(folder: Path, intr: Intrinsics, n_views: int, n_spoiled: int, seed: int,
              supersample: int = 4) -> list[str]:
    """Render a view set into `folder`; returns the names of the spoiled views."""
    rng = np.random.default_rng(seed)
    poses = sample_intrinsic_views(BOARD, intr, n_views - n_spoiled, rng)
    full = [i for i, T in enumerate(poses) if T is not None]
    spoiled = []
    for i, T in enumerate(poses):
        img = render_board_image(BOARD, intr, T, rng, supersample=supersample)
        cv2.imwrite(str(folder / f"v_{i:03d}.png"), img)
    for j in range(n_spoiled):
        name = f"v_{len(poses) + j:03d}.png"
        cv2.imwrite(str(folder / name), rolling_shutter_view(intr, poses[full[j]], rng))
        spoiled.append(name)
    return spoiled


def plain_opencv(folder: Path) -> tuple[np.ndarray, float]:
    """Baseline: detect, calibrateCamera once on every view with >= 6 corners. Returns (K, seconds)."""
    t0 = time.perf_counter()
    cv_board = BOARD.cv_board()
    detector = cv2.aruco.CharucoDetector(cv_board)
    obj, img, size = [], [], None
    for path in sorted(folder.glob("*.png")):
        gray = load_gray(path)
        size = gray.shape[::-1]
        corners, ids, _, _ = detector.detectBoard(gray)
        if ids is not None and len(ids) >= 6:
            o, i = cv_board.matchImagePoints(corners, ids)
            obj.append(o)
            img.append(i)
    _, K, _, _, _ = cv2.calibrateCamera(obj, img, size, None, None)
    return K, time.perf_counter() - t0


def kcapture_calibration(folder: Path, min_views: int = 10):
    t0 = time.perf_counter()
    size, views = detect_images(sorted(folder.glob("*.png")), BOARD)
    result = calibrate(views, size, BOARD, min_views=min_views)
    return result, time.perf_counter() - t0


def focal_error(fx: float, fy: float, truth: Intrinsics) -> float:
    """Mean relative focal-length error in percent."""
    return 50.0 * (abs(fx / truth.fx - 1) + abs(fy / truth.fy - 1))


def accuracy(seeds: int) -> None:
    print("1. focal-length error with 3 spoiled (rolling-shutter) views of 30, 512 x 424")
    print(f"{'seed':>4} {'plain %':>9} {'kcapture %':>11} {'ratio':>7}  rejected as outliers")
    ratios, errors = [], []
    for seed in range(seeds):
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(tmp)
            spoiled = write_set(folder, IR, 30, 3, seed=100 + seed)
            K, _ = plain_opencv(folder)
            result, _ = kcapture_calibration(folder)
        e_plain = focal_error(K[0, 0], K[1, 1], IR)
        e_k = focal_error(result.intrinsics.fx, result.intrinsics.fy, IR)
        outliers = [n for n, r in result.views_rejected.items() if r.startswith("outlier")]
        caught = sum(n in outliers for n in spoiled)
        ratios.append(e_plain / max(e_k, 1e-9))
        errors.append((e_plain, e_k))
        print(f"{seed:>4} {e_plain:9.3f} {e_k:11.3f} {ratios[-1]:7.1f}  {len(outliers)} "
              f"({caught} of the 3 spoiled)")
    mean_plain, mean_k = np.mean(errors, axis=0)
    print(f"mean error: plain {mean_plain:.3f} %, kcapture {mean_k:.3f} %, ratio {mean_plain / mean_k:.1f}x; "
          f"median per-seed ratio {np.median(ratios):.1f}x")


def speed(skip_hd: bool) -> None:
    print("\n2. time for 30 views (detection + calibration), seconds")
    print(f"{'image':>10} {'plain':>7} {'kcapture':>9} {'ratio':>6}")
    sets = [(IR, 4)] + ([] if skip_hd else [(HD, 2)])
    for intr, ss in sets:
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(tmp)
            print(f"  rendering 30 views at {intr.image_size[0]}x{intr.image_size[1]} ...", file=sys.stderr)
            write_set(folder, intr, 30, 0, seed=7, supersample=ss)
            _, t_plain = plain_opencv(folder)
            _, t_k = kcapture_calibration(folder)
        w, h = intr.image_size
        print(f"{w:>5}x{h:<4} {t_plain:7.2f} {t_k:9.2f} {t_k / t_plain:6.2f}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--skip-hd", action="store_true", help="time 512 x 424 only")
    args = parser.parse_args()
    accuracy(args.seeds)
    speed(args.skip_hd)
    return 0


if __name__ == "__main__":
    sys.exit(main())
