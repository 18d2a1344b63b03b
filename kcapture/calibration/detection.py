"""Board detection in one image: ChArUco (OpenCV's CharucoDetector) or chessboard (findChessboardCornersSB).

Images are read with `load_gray` (8- or 16-bit PNG, JPEG) and normalised robustly, because Kinect IR
frames are 16-bit, dark and of high dynamic range. A mirrored image (as the Kinect SDK delivers them)
is noticed: its markers decode only after a horizontal flip; the detection then says `mirrored=True`
and gives its corners in the un-mirrored image's pixel coordinates.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import lru_cache
from typing import Final

import numpy as np

from kcapture.errors import KcaptureError
from kcapture.formats.board import Board
from kcapture.formats.images import read_image

MIN_CORNERS: Final = 6          # fewest corners for a view to constrain a homography robustly
CLIP_PERCENTILES: Final = (0.5, 99.5)  # contrast stretch that ignores glints and dead pixels
IR_GAMMA: Final = 0.5           # brightens dark IR; square root also evens out shot noise
IMAGE_SUFFIXES: Final = (".png", ".jpg", ".jpeg")
CONSISTENCY_PX: Final = 0.3    # a ChArUco corner this far from its neighbours' homography is dropped ...
CONSISTENCY_FACTOR: Final = 3.5  # ... when it is also this many times the view's median residual
CHESSBOARD_MAX_SIDE_PX: Final = 1000  # findChessboardCornersSB runs on a copy no larger than this


class BoardNotFound(KcaptureError):
    """No usable board in an image. `reason` is a short phrase ("no board", "5 corners, need 6")."""

    def __init__(self, reason: str, n_corners: int = 0):
        super().__init__(reason)
        self.reason = reason
        self.n_corners = n_corners


@dataclass(frozen=True)
class Detection:
    """Board corners found in one image.

    ids : (N,) int corner ids (ChArUco ids, or chessboard corner index in OpenCV's order).
    image_points : (N, 2) float64 pixels, un-mirrored image coordinates.
    object_points : (N, 3) float64 metres in the board frame.
    mirrored : the image was mirrored left to right (decoded only after a flip).
    n_markers : ArUco markers decoded (0 for a chessboard).
    n_dropped : ChArUco corners dropped as inconsistent with their neighbours.
    """

    ids: np.ndarray
    image_points: np.ndarray
    object_points: np.ndarray
    mirrored: bool = False
    n_markers: int = 0
    n_dropped: int = 0

    @property
    def n_corners(self) -> int:
        return len(self.ids)


def normalize_contrast(image: np.ndarray) -> np.ndarray:
    """(h, w) uint8 from any (h, w) gray image: percentile clip, then gamma for dark high-range images.

    8-bit images with a normal range pass unchanged; dark or 16-bit ones are stretched between the
    0.5th and 99.5th percentiles (so saturated glints do not squash the board) and brightened.
    """
    img = np.asarray(image)
    if img.dtype == np.uint8:
        lo, hi = np.percentile(img, CLIP_PERCENTILES)
        if hi - lo >= 128:
            return img
        gamma = 1.0
    else:
        lo, hi = np.percentile(img, CLIP_PERCENTILES)
        gamma = IR_GAMMA
    if hi <= lo:
        return np.zeros(img.shape, dtype=np.uint8)
    x = np.clip((img.astype(np.float64) - lo) / (hi - lo), 0.0, 1.0) ** gamma
    return np.round(255.0 * x).astype(np.uint8)


def load_gray(path: str | os.PathLike) -> np.ndarray:
    """Read an 8/16-bit PNG or a JPEG as (h, w) uint8 gray with robust contrast normalisation."""
    import cv2

    img = read_image(path)
    if img.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        img = cv2.cvtColor(img, code)
    return normalize_contrast(img)


def detect_board(gray: np.ndarray, board: Board, min_corners: int = MIN_CORNERS) -> Detection:
    """Find `board` in a (h, w) uint8 image; BoardNotFound with the reason when it is not usable.

    A view is usable with at least `min_corners` corners that are not all on one line.
    """
    gray = np.ascontiguousarray(gray)
    if gray.ndim != 2 or gray.dtype != np.uint8:
        raise ValueError(f"gray: expected a (h, w) uint8 image, got {gray.dtype} {gray.shape}")
    if board.type == "chessboard":
        det = _detect_chessboard(gray, board)
    else:
        det = _detect_charuco(gray, board)
        if det.n_corners < board.n_corners:
            flipped = _detect_charuco(gray[:, ::-1].copy(), board)
            if flipped.n_markers > det.n_markers and flipped.n_corners > det.n_corners:
                # the flipped image is the un-mirrored one, so its pixel coordinates are the ones we give
                det = Detection(flipped.ids, flipped.image_points, flipped.object_points, True,
                                flipped.n_markers)
        det = _drop_inconsistent(det, board)
    mirror_note = " (mirrored image)" if det.mirrored else ""
    if det.n_corners == 0:
        found = f"{det.n_markers} markers but no corners" if det.n_markers else "no board"
        raise BoardNotFound(found + mirror_note)
    if det.n_corners < min_corners:
        raise BoardNotFound(f"{det.n_corners} corners, need {min_corners}{mirror_note}", det.n_corners)
    if _collinear(det.object_points):
        raise BoardNotFound(f"{det.n_corners} corners all on one line{mirror_note}", det.n_corners)
    return det


def _drop_inconsistent(det: Detection, board: Board) -> Detection:
    """Drop ChArUco corners that disagree with the homography of their 3 x 3 neighbourhood.

    With the board seen at a slant, the black border of a marker can come within the cornerSubPix
    window and pull a corner by up to a pixel; its neighbours then predict it far better than that.
    A corner goes when its residual exceeds both CONSISTENCY_PX and CONSISTENCY_FACTOR times the
    view's median residual (real photos, with their noise and lens distortion, have a higher median).
    """
    import cv2

    nx, ny = board.inner_corners
    index = {int(k): i for i, k in enumerate(det.ids)}
    residual = np.full(len(det.ids), np.nan)
    for i, k in enumerate(det.ids):
        r, c = divmod(int(k), nx)
        nb = [index[rr * nx + cc] for rr in range(r - 1, r + 2) for cc in range(c - 1, c + 2)
              if (rr, cc) != (r, c) and 0 <= rr < ny and 0 <= cc < nx and rr * nx + cc in index]
        if len(nb) < 5:
            continue
        H, _ = cv2.findHomography(det.object_points[nb, :2], det.image_points[nb], 0)
        if H is not None:
            p = H @ np.array([det.object_points[i, 0], det.object_points[i, 1], 1.0])
            residual[i] = np.linalg.norm(p[:2] / p[2] - det.image_points[i])
    if np.all(np.isnan(residual)):
        return det
    limit = max(CONSISTENCY_PX, CONSISTENCY_FACTOR * float(np.nanmedian(residual)))
    keep = ~(residual > limit)
    if keep.all():
        return det
    return Detection(det.ids[keep], det.image_points[keep], det.object_points[keep], det.mirrored,
                     det.n_markers, int((~keep).sum()))


def _collinear(points: np.ndarray) -> bool:
    centred = points[:, :2] - points[:, :2].mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    return bool(s[1] < 1e-3 * max(s[0], 1e-12))


@lru_cache(maxsize=8)
def _charuco_detector(board: Board):
    import cv2

    # OpenCV's defaults: the ChArUco corners get their own cornerSubPix; refining the marker corners
    # first only moves that start (it changed the real tutorial set's fx by 0.4 %, not its accuracy).
    charuco_params = cv2.aruco.CharucoParameters()
    charuco_params.tryRefineMarkers = True  # recover markers missed at the first pass from the board layout
    return (cv2.aruco.CharucoDetector(board.cv_board(), charuco_params, cv2.aruco.DetectorParameters()),
            board.cv_board())


def _detect_charuco(gray: np.ndarray, board: Board) -> Detection:
    detector, cv_board = _charuco_detector(board)
    corners, ids, _, marker_ids = detector.detectBoard(gray)
    n_markers = 0 if marker_ids is None else len(marker_ids)
    if ids is None or len(ids) == 0:
        return Detection(np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 3)), False, n_markers)
    obj, img = cv_board.matchImagePoints(corners, ids)
    return Detection(ids.ravel().astype(int), img.reshape(-1, 2).astype(np.float64),
                     obj.reshape(-1, 3).astype(np.float64), False, n_markers)


def _detect_chessboard(gray: np.ndarray, board: Board) -> Detection:
    """findChessboardCornersSB; on a large image it runs on a reduced copy (it is slow, about 1 s per
    megapixel) and the corners are then refined at full resolution with cornerSubPix."""
    import cv2

    nx, ny = board.inner_corners
    flags = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
    scale = min(1.0, CHESSBOARD_MAX_SIDE_PX / max(gray.shape))
    small = gray if scale == 1.0 else cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    # OpenCV's histogram equalisation rescues some photos but loses a small board on a dark frame
    found, corners = cv2.findChessboardCornersSB(small, (nx, ny), flags=flags | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        found, corners = cv2.findChessboardCornersSB(small, (nx, ny), flags=flags)
    if not found:
        return Detection(np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 3)))
    pts = corners.reshape(-1, 2).astype(np.float64)
    if scale < 1.0:
        pts = (pts + 0.5) / scale - 0.5
        grid = pts.reshape(ny, nx, 2)
        spacing = min(np.linalg.norm(np.diff(grid, axis=0), axis=2).min(),
                      np.linalg.norm(np.diff(grid, axis=1), axis=2).min())
        half = int(np.clip(0.25 * spacing, 3, 15))
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-3)
        pts = cv2.cornerSubPix(gray, pts.astype(np.float32).reshape(-1, 1, 2), (half, half), (-1, -1),
                               criteria).reshape(-1, 2).astype(np.float64)
    return Detection(np.arange(nx * ny), pts, board.corner_points())


__all__ = ["BoardNotFound", "Detection", "load_gray", "read_image", "detect_board", "normalize_contrast",
           "MIN_CORNERS", "IMAGE_SUFFIXES"]
