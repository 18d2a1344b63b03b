"""Intrinsic calibration of one camera: Zhang's method (OpenCV) with robust rejection of outlier views.

`calibrate` is the estimator on detections (no files); `find_images` and `detect_images` are the thin
I/O around it; `draw_report` renders the diagnostics as an image. Pixels follow OpenCV (centre of the
top-left pixel at (0, 0)); image sizes are (width, height).
"""

from __future__ import annotations

import glob
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

import numpy as np

from kcapture.calibration.detection import (
    IMAGE_SUFFIXES,
    MIN_CORNERS,
    BoardNotFound,
    Detection,
    detect_board,
    load_gray,
)
from kcapture.errors import CalibrationError, FormatError
from kcapture.formats.board import Board
from kcapture.formats.camera import DISTORTION_MODELS, Intrinsics
from kcapture.transforms import transform_from_rvec

OUTLIER_FACTOR: Final = 3.0     # a view is an outlier above 3x the median per-view RMS ...
OUTLIER_MARGIN_PX: Final = 0.2  # ... and at least 0.2 px above the median (so sharp sets keep their views)
COVERAGE_GRID: Final = 4        # coverage is counted in a 4 x 4 grid of image cells
COVERAGE_MIN_CELLS: Final = 12
STD_NAMES: Final = ("fx", "fy", "cx", "cy")


@dataclass(frozen=True)
class IntrinsicsResult:
    """A calibration with its diagnostics.

    intrinsics : the result, with rms, views used and rejected, board and std deviations filled in.
    rms_px : RMS reprojection error over the corners of the views kept, pixels.
    views_used : names of the views kept, in input order.
    views_rejected : {name: reason} ("no board", "5 corners, need 6", "outlier: 1.84 px > 0.41 px").
    view_errors_px : {name: RMS px} for the views kept (final fit) and the outliers (when rejected).
    std_px : {"fx", "fy", "cx", "cy", "dist"} standard deviations of the estimates.
    coverage_cells : cells of a 4 x 4 image grid that hold at least one corner of a kept view.
    T_cv_from_board : {name: (4, 4)} board pose of each kept view.
    image_points : {name: (N, 2)} detected corners of every view that had a board (for the report).
    warnings : human-readable warnings (coverage, mirrored images, rejection stopped at min_views).
    """

    intrinsics: Intrinsics
    rms_px: float
    views_used: tuple[str, ...]
    views_rejected: dict[str, str]
    view_errors_px: dict[str, float]
    std_px: dict
    coverage_cells: int
    T_cv_from_board: dict[str, np.ndarray] = field(repr=False)
    image_points: dict[str, np.ndarray] = field(repr=False)
    warnings: tuple[str, ...] = ()
    iterations: int = 1


def calib_flags(model: str, fix_aspect_ratio: bool = False) -> int:
    """OpenCV calibrateCamera flags for a distortion model name of formats.md section 3."""
    import cv2

    if model not in DISTORTION_MODELS:
        raise ValueError(f"model: expected one of {', '.join(DISTORTION_MODELS)}, got {model!r}")
    flags = cv2.CALIB_RATIONAL_MODEL if model == "rational_polynomial" else 0
    return flags | (cv2.CALIB_FIX_ASPECT_RATIO if fix_aspect_ratio else 0)


def _zhang(detections: Sequence[Detection], image_size: tuple[int, int], model: str,
           fix_aspect_ratio: bool):
    """One cv2.calibrateCameraExtended run; returns (rms, K, dist, rvecs, tvecs, std, per-view RMS)."""
    import cv2

    obj = [d.object_points.astype(np.float32).reshape(-1, 1, 3) for d in detections]
    img = [d.image_points.astype(np.float32).reshape(-1, 1, 2) for d in detections]
    K0 = np.eye(3)
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    rms, K, dist, rvecs, tvecs, std_in, _, per_view = cv2.calibrateCameraExtended(
        obj, img, tuple(int(v) for v in image_size), K0, None,
        flags=calib_flags(model, fix_aspect_ratio), criteria=criteria)
    n_dist = DISTORTION_MODELS[model]
    return float(rms), K, dist.ravel()[:n_dist], rvecs, tvecs, std_in.ravel(), per_view.ravel()


def coverage_cells(points: Sequence[np.ndarray], image_size: tuple[int, int],
                   grid: int = COVERAGE_GRID) -> int:
    """Cells of a `grid` x `grid` division of the image that hold at least one of the (N, 2) points."""
    w, h = image_size
    pts = np.concatenate([np.asarray(p).reshape(-1, 2) for p in points]) if points else np.zeros((0, 2))
    if len(pts) == 0:
        return 0
    cx = np.clip((pts[:, 0] / w * grid).astype(int), 0, grid - 1)
    cy = np.clip((pts[:, 1] / h * grid).astype(int), 0, grid - 1)
    return len(set(zip(cx.tolist(), cy.tolist())))


def calibrate(views: dict[str, Detection | str], image_size: tuple[int, int], board: Board,
              model: str = "plumb_bob", camera_name: str = "camera", min_views: int = 10,
              fix_aspect_ratio: bool = False) -> IntrinsicsResult:
    """Zhang calibration from per-view detections, dropping outlier views one at a time.

    views : {name: Detection, or the reason the view has no usable board}, in input order.
    After each fit the worst view is dropped while its RMS exceeds max(3 x median, median + 0.2 px)
    and at least `min_views` remain. Raises CalibrationError with counts when fewer than
    `min_views` views have a usable board.
    """
    import cv2

    rejected = {name: v for name, v in views.items() if isinstance(v, str)}
    kept = [name for name, v in views.items() if not isinstance(v, str)]
    corner_kind = board.corner_kind
    if len(kept) < min_views:
        raise CalibrationError(f"{camera_name}: {len(kept)} of {len(views)} views had at least "
                               f"{MIN_CORNERS} {corner_kind} corners; need {min_views}")
    dets = {name: views[name] for name in kept}
    errors: dict[str, float] = {}
    warnings: list[str] = []
    iterations = 0
    while True:
        iterations += 1
        try:
            rms, K, dist, rvecs, tvecs, std, per_view = _zhang([dets[n] for n in kept], image_size, model,
                                                               fix_aspect_ratio)
        except cv2.error as e:  # degenerate geometry, e.g. every view nearly the same plane
            reason = str(e).strip().splitlines()[-1]
            raise CalibrationError(f"{camera_name}: OpenCV's calibration failed on {len(kept)} views "
                                   f"({reason})") from e
        median = float(np.median(per_view))
        threshold = max(OUTLIER_FACTOR * median, median + OUTLIER_MARGIN_PX)
        worst = int(np.argmax(per_view))
        if per_view[worst] <= threshold:
            break
        if len(kept) <= min_views:
            warnings.append(f"{int(np.sum(per_view > threshold))} outlier views kept: rejecting more "
                            f"would leave fewer than {min_views} views")
            break
        name = kept.pop(worst)
        errors[name] = float(per_view[worst])
        rejected[name] = f"outlier: {per_view[worst]:.2f} px > {threshold:.2f} px"
    w = image_size[0]
    if not all(np.isfinite([K[0, 0], K[1, 1]])) or not all(0.1 * w < f < 20 * w for f in (K[0, 0], K[1, 1])):
        raise CalibrationError(f"{camera_name}: the {len(kept)} views do not determine the focal length "
                               f"(fx {K[0, 0]:.4g}, fy {K[1, 1]:.4g} px); tilt the board in some views")
    errors.update({n: float(e) for n, e in zip(kept, per_view)})
    cells = coverage_cells([dets[n].image_points for n in kept], image_size)
    if cells < COVERAGE_MIN_CELLS:
        warnings.append(f"corners cover only {cells} of {COVERAGE_GRID * COVERAGE_GRID} cells of a "
                        f"{COVERAGE_GRID}x{COVERAGE_GRID} grid (want {COVERAGE_MIN_CELLS}): add views "
                        "with the board near the image edges and corners")
    mirrored = [n for n in kept if dets[n].mirrored]
    if mirrored:
        warnings.append(f"{len(mirrored)} views are mirrored left to right (e.g. {mirrored[0]}); their "
                        "corners were used un-mirrored. Store images un-mirrored (the Kinect SDK mirrors)")
    n_dist = DISTORTION_MODELS[model]
    std_px = {key: float(std[i]) for i, key in enumerate(STD_NAMES)}
    if fix_aspect_ratio:  # OpenCV estimates fy only; fx is tied to it by the fixed ratio
        std_px["fx"] = std_px["fy"] * float(K[0, 0] / K[1, 1])
    std_px["dist"] = [float(v) for v in np.concatenate([std[4:9], std[9:12]])[:n_dist]]
    T_cv_from_board = {}
    for name, rvec, tvec in zip(kept, rvecs, tvecs):
        T_cv_from_board[name] = transform_from_rvec(rvec, tvec)
    ordered_rejected = {n: rejected[n] for n in views if n in rejected}
    intr = Intrinsics.from_matrix(
        K, dist, image_size, camera_name, rms_px=rms, views_used=len(kept),
        views_rejected=tuple(ordered_rejected), board=board.summary(),
        extra={"std_deviations": std_px})
    points = {n: v.image_points for n, v in views.items() if not isinstance(v, str)}
    return IntrinsicsResult(intr, rms, tuple(kept), ordered_rejected, errors, std_px, cells,
                            T_cv_from_board, points, tuple(warnings), iterations)


def find_images(spec: str | os.PathLike) -> list[Path]:
    """Image files (PNG, JPEG) of a folder or a glob pattern, sorted by name; FormatError when none."""
    spec = str(spec)
    if any(ch in spec for ch in "*?["):
        paths = [Path(p) for p in sorted(glob.glob(spec)) if Path(p).is_file()]
        if not paths:
            raise FormatError(f"{spec}: no files match the pattern")
        images = [p for p in paths if p.suffix.lower() in IMAGE_SUFFIXES]
        if not images:
            raise FormatError(f"{spec}: no PNG or JPEG images among the {len(paths)} matching files")
        return images
    folder = Path(spec)
    if not folder.exists():
        raise FormatError(f"{folder}: no such folder")
    if not folder.is_dir():
        raise FormatError(f"{folder}: not a folder (give a folder or a glob pattern)")
    images = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        raise FormatError(f"{folder}: no PNG or JPEG images")
    return images


def detect_images(paths: Sequence[Path], board: Board,
                  progress: Callable[[int, int], None] | None = None
                  ) -> tuple[tuple[int, int], dict[str, Detection | str]]:
    """Read and detect every image: ((width, height), {file name: Detection or reason}).

    Raises FormatError naming the file for an unreadable image or one whose size differs from the first.
    """
    if not paths:
        raise FormatError("no images to detect")
    size = (0, 0)
    first = ""
    views: dict[str, Detection | str] = {}
    for i, path in enumerate(paths):
        gray = load_gray(path)
        h, w = gray.shape
        if not first:
            size, first = (w, h), path.name
        elif (w, h) != size:
            raise FormatError(f"{path}: image size {w}x{h} differs from {size[0]}x{size[1]} of {first}")
        try:
            views[path.name] = detect_board(gray, board)
        except BoardNotFound as e:
            views[path.name] = e.reason
        if progress:
            progress(i + 1, len(paths))
    return size, views


def report_text(result: IntrinsicsResult) -> str:
    """A one-screen summary: parameters with standard deviations, RMS, views kept and rejected."""
    i, s = result.intrinsics, result.std_px
    n_total = len(result.views_used) + len(result.views_rejected)
    lines = [
        f"{i.camera_name}: {i.image_size[0]}x{i.image_size[1]}, {i.distortion_model}, "
        f"{len(result.views_used)} of {n_total} views used, RMS {result.rms_px:.3f} px",
        f"  fx {i.fx:9.3f} +- {s['fx']:.3f}   fy {i.fy:9.3f} +- {s['fy']:.3f}",
        f"  cx {i.cx:9.3f} +- {s['cx']:.3f}   cy {i.cy:9.3f} +- {s['cy']:.3f}",
        "  dist " + " ".join(f"{d:.4f}" for d in i.dist),
        f"  coverage {result.coverage_cells} of {COVERAGE_GRID * COVERAGE_GRID} cells",
    ]
    errs = [result.view_errors_px[n] for n in result.views_used]
    lines.append(f"  per-view RMS: median {np.median(errs):.3f} px, max {np.max(errs):.3f} px "
                 f"({result.views_used[int(np.argmax(errs))]})")
    if result.views_rejected:
        lines.append(f"  rejected {len(result.views_rejected)}:")
        shown = list(result.views_rejected.items())
        for name, reason in shown[:8]:
            lines.append(f"    {name}: {reason}")
        if len(shown) > 8:
            lines.append(f"    ... and {len(shown) - 8} more")
    lines += [f"  warning: {w}" for w in result.warnings]
    return "\n".join(lines)


def draw_report(result: IntrinsicsResult, background: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) uint8 BGR report: corners over the image coloured by view, and per-view error bars."""
    import cv2

    w, h = result.intrinsics.image_size
    scale = min(1.0, 960.0 / w)
    pw, ph = int(round(w * scale)), int(round(h * scale))
    if background is None:
        panel = np.full((ph, pw, 3), 40, np.uint8)
    else:
        g = cv2.resize(np.asarray(background, dtype=np.uint8), (pw, ph), interpolation=cv2.INTER_AREA)
        panel = cv2.cvtColor((g // 3 + 20).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    for k in range(1, COVERAGE_GRID):
        cv2.line(panel, (k * pw // COVERAGE_GRID, 0), (k * pw // COVERAGE_GRID, ph), (90, 90, 90), 1)
        cv2.line(panel, (0, k * ph // COVERAGE_GRID), (pw, k * ph // COVERAGE_GRID), (90, 90, 90), 1)
    names = list(result.image_points)
    hues = np.linspace(0, 170, max(len(names), 1), endpoint=False).astype(np.uint8)
    colours = cv2.cvtColor(np.stack([hues, np.full_like(hues, 255), np.full_like(hues, 255)], 1)[None],
                           cv2.COLOR_HSV2BGR)[0]
    for name, colour in zip(names, colours):
        used = name in result.view_errors_px and name not in result.views_rejected
        for u, v in result.image_points[name] * scale:
            centre = (int(round(u)), int(round(v)))
            if used:
                cv2.circle(panel, centre, 3, tuple(int(c) for c in colour), -1, cv2.LINE_AA)
            else:
                cv2.drawMarker(panel, centre, (0, 0, 255), cv2.MARKER_TILTED_CROSS, 7, 1)
    cv2.putText(panel, f"{result.intrinsics.camera_name}: corners by view (x = rejected), coverage "
                f"{result.coverage_cells}/16", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                cv2.LINE_AA)
    bars = _error_bars(result, pw)
    return np.vstack([panel, bars])


def _error_bars(result: IntrinsicsResult, width: int) -> np.ndarray:
    import cv2

    names = [n for n in result.image_points if n in result.view_errors_px]
    height, top, bottom = 220, 30, 40
    img = np.full((height, width, 3), 255, np.uint8)
    if not names:
        return img
    errs = np.array([result.view_errors_px[n] for n in names])
    vmax = max(float(errs.max()) * 1.1, 1e-6)
    slot = (width - 60) / len(names)
    y0 = height - bottom
    for k, (name, e) in enumerate(zip(names, errs)):
        x0 = int(50 + k * slot)
        x1 = max(x0 + 1, int(50 + (k + 1) * slot) - 2)
        y1 = int(y0 - (height - top - bottom) * e / vmax)
        colour = (60, 60, 220) if name in result.views_rejected else (180, 120, 40)
        cv2.rectangle(img, (x0, y1), (x1, y0), colour, -1)
    ry = int(y0 - (height - top - bottom) * result.rms_px / vmax)
    cv2.line(img, (45, ry), (width - 5, ry), (0, 160, 0), 1)
    cv2.putText(img, f"per-view RMS px (red = rejected outlier, green = RMS {result.rms_px:.3f}); max "
                f"{errs.max():.2f}", (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"{len(names)} views", (8, height - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                cv2.LINE_AA)
    return img


__all__ = ["IntrinsicsResult", "calibrate", "calib_flags", "coverage_cells", "find_images",
           "detect_images", "report_text", "draw_report"]
