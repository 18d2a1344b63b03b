"""Extrinsic calibration: each sensor's pose from the world-origin board (the paper's sec. 4.1), refined
by depth ICP between the sensors (`kcapture.calibration.registration`).

Marker stage: ChArUco corners in `extrinsics/ir.png` -> PnP (IPPE and SQPnP starts, Levenberg-Marquardt
refinement, with the distortion) -> `T_cv_from_board` -> `T_board_from_sensor` through `T_cv_from_sensor`.
The world is the main sensor's camera space (the paper's `A_n = K_0 K_n^-1`), the board frame, or the
floor frame (`kcapture.calibration.floor`: floor at y = 0, +Y up). Before the marker pose is trusted,
IR and depth must agree (`agree_ir_depth`): a mirrored or shifted depth image is refused by name.
All transforms (4, 4) float64, metres. The ICP stage itself is `kcapture.calibration.icp_stage`;
`calibrate_session` runs both on a session folder.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Final

import numpy as np

from kcapture.errors import CalibrationError
from kcapture.formats.board import Board
from kcapture.formats.camera import Intrinsics, depth_to_points
from kcapture.formats.images import depth_mm_to_m, read_depth_png
from kcapture.transforms import (
    T_cv_from_sensor,
    check_transform,
    invert,
    rotation_from_rvec,
    rvec_from_rotation,
    transform_from_rvec,
)

PLANE_SIGMA_PX: Final = 0.5  # corner noise assumed when weighing image against depth
PLANE_SIGMA_M: Final = 0.003  # depth noise of the board plane at a few metres
PLANE_MAX_EXTRA_PX: Final = 0.5  # the depth-plane refinement is kept if the reprojection grows less
PLANE_MIN_POINTS: Final = 200
PLANE_BAND_M: Final = 0.05  # depth points this close to the marker pose's plane are the board's
PLANE_MAX_POINTS: Final = 3000  # a random subset: the plane has 3 degrees of freedom, more adds only time
PLANE_HUBER_SIGMAS: Final = 3.0  # residuals are in sigmas; Huber's loss turns linear beyond 3 sigma


@dataclass(frozen=True)
class MarkerPose:
    """The world board seen by one sensor.

    T_cv_from_board : (4, 4). reprojection_px : RMS corner reprojection error (pixels).
    plane_refined, plane_note : whether the depth-plane refinement was kept, and its numbers.
    """

    T_cv_from_board: np.ndarray
    reprojection_px: float
    n_corners: int
    plane_refined: bool = False
    plane_note: str = ""
    sigma_deg: float = 0.0  # 1-sigma of the PnP rotation, degrees
    sigma_m: float = 0.0  # 1-sigma of the camera centre in the board frame, metres

    @property
    def T_board_from_sensor(self) -> np.ndarray:
        return invert(self.T_cv_from_board) @ T_cv_from_sensor


def _rms_px(obj: np.ndarray, img: np.ndarray, intr: Intrinsics, T: np.ndarray) -> float:
    import cv2

    rvec = rvec_from_rotation(T[:3, :3])
    proj, _ = cv2.projectPoints(obj, rvec, T[:3, 3], intr.K, intr.dist_array)
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))


def solve_board_pose(object_points: np.ndarray, image_points: np.ndarray,
                     intr: Intrinsics) -> tuple[np.ndarray, float]:
    """`T_cv_from_board` (4, 4) and RMS reprojection (px) of a planar board: the best of the IPPE and
    SQPnP solutions, refined by Levenberg-Marquardt, with the distortion.

    object_points : (N, 3) board metres, z = 0; image_points : (N, 2) pixels. N >= 4.
    """
    import cv2

    obj = np.ascontiguousarray(object_points, np.float64).reshape(-1, 3)
    img = np.ascontiguousarray(image_points, np.float64).reshape(-1, 2)
    if len(obj) < 4:
        raise CalibrationError(f"PnP needs at least 4 corners, got {len(obj)}")
    candidates = []
    for flag in (cv2.SOLVEPNP_IPPE, cv2.SOLVEPNP_SQPNP):
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, intr.K, intr.dist_array, flags=flag)
        candidates += [transform_from_rvec(r, t) for r, t in zip(rvecs[:n], tvecs[:n])]
    candidates = [T for T in candidates if T[2, 3] > 0]
    if not candidates:
        raise CalibrationError("PnP found no solution with the board in front of the camera")
    T0 = min(candidates, key=lambda T: _rms_px(obj, img, intr, T))
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, intr.K, intr.dist_array,
                                      rvec_from_rotation(T0[:3, :3]).reshape(3, 1),
                                      T0[:3, 3].reshape(3, 1).copy())
    T = transform_from_rvec(rvec, tvec)
    return T, _rms_px(obj, img, intr, T)


def pose_sigma(object_points: np.ndarray, image_points: np.ndarray, intr: Intrinsics,
               T_cv_from_board: np.ndarray, rms_px: float) -> tuple[float, float]:
    """1-sigma of a PnP pose from its Jacobian, sigma^2 (J^T J)^-1 with sigma the RMS reprojection
    (at least 0.1 px): (rotation in degrees, camera centre in the board frame in metres)."""
    import cv2

    obj = np.ascontiguousarray(object_points, np.float64).reshape(-1, 3)
    rvec = rvec_from_rotation(T_cv_from_board[:3, :3])
    x0 = np.concatenate([rvec, T_cv_from_board[:3, 3]])
    _, jac = cv2.projectPoints(obj, x0[:3], x0[3:], intr.K, intr.dist_array)
    cov = max(rms_px, 0.1) ** 2 * np.linalg.inv(jac[:, :6].T @ jac[:, :6])

    def centre(x: np.ndarray) -> np.ndarray:  # camera centre in the board frame
        return -rotation_from_rvec(x[:3]).T @ x[3:]

    step = 1e-6
    G = np.column_stack([(centre(x0 + e) - centre(x0 - e)) / (2 * step) for e in np.eye(6) * step])
    return (float(np.degrees(np.sqrt(np.linalg.eigvalsh(cov[:3, :3])[-1]))),
            float(np.sqrt(np.trace(G @ cov @ G.T))))


def board_plane_points(board: Board, intr: Intrinsics, T_cv_from_board: np.ndarray,
                       depth_m: np.ndarray, inset: float = 0.1) -> np.ndarray:
    """(N, 3) OpenCV-frame depth points inside the board's printed area (shrunk by `inset` of a
    square), selected through the marker pose."""
    pts = depth_to_points(intr, depth_m).reshape(-1, 3)
    ok = np.isfinite(pts).all(axis=1)
    local = (pts[ok] - T_cv_from_board[:3, 3]) @ T_cv_from_board[:3, :3]
    w, h = board.size_m
    m = inset * board.square_length
    inside = ((local[:, 0] > m) & (local[:, 0] < w - m) & (local[:, 1] > m) & (local[:, 1] < h - m)
              & (np.abs(local[:, 2]) < PLANE_BAND_M))
    return pts[ok][inside]


def refine_with_depth_plane(pose: MarkerPose, object_points: np.ndarray, image_points: np.ndarray,
                            intr: Intrinsics, board: Board, depth_m: np.ndarray) -> MarkerPose:
    """Refine the marker pose jointly on the corners and on the board plane seen in depth.

    Minimises (reprojection / 0.5 px)^2 + (depth point to board plane / 3 mm)^2. The result is kept
    when the depth plane fits better and the reprojection RMS grows by less than 0.5 px (the image and
    the depth agree); otherwise the marker pose is returned unchanged, with the reason in plane_note.
    """
    import cv2
    from scipy.optimize import least_squares

    plane_pts = board_plane_points(board, intr, pose.T_cv_from_board, depth_m)
    if len(plane_pts) < PLANE_MIN_POINTS:
        return replace(pose, plane_note=f"depth plane not used: {len(plane_pts)} board points in depth")
    rng = np.random.default_rng(0)
    if len(plane_pts) > PLANE_MAX_POINTS:
        plane_pts = plane_pts[rng.choice(len(plane_pts), PLANE_MAX_POINTS, replace=False)]
    obj = np.ascontiguousarray(object_points, np.float64).reshape(-1, 3)
    img = np.ascontiguousarray(image_points, np.float64).reshape(-1, 2)

    def plane_residual(T: np.ndarray) -> np.ndarray:
        return (plane_pts - T[:3, 3]) @ T[:3, 2]  # signed distance to the board's z = 0 plane

    def residuals(x: np.ndarray) -> np.ndarray:
        proj, _ = cv2.projectPoints(obj, x[:3], x[3:], intr.K, intr.dist_array)
        T = transform_from_rvec(x[:3], x[3:])
        return np.concatenate([(proj.reshape(-1, 2) - img).ravel() / PLANE_SIGMA_PX,
                               plane_residual(T) / PLANE_SIGMA_M])

    x0 = np.concatenate([rvec_from_rotation(pose.T_cv_from_board[:3, :3]), pose.T_cv_from_board[:3, 3]])
    sol = least_squares(residuals, x0, loss="huber", f_scale=PLANE_HUBER_SIGMAS)
    T = transform_from_rvec(sol.x[:3], sol.x[3:])
    rms = _rms_px(obj, img, intr, T)
    before = float(np.sqrt(np.mean(plane_residual(pose.T_cv_from_board) ** 2)))
    after = float(np.sqrt(np.mean(plane_residual(T) ** 2)))
    note = (f"plane rms {before * 1000:.1f} -> {after * 1000:.1f} mm, reprojection "
            f"{pose.reprojection_px:.2f} -> {rms:.2f} px")
    if after < before and rms < pose.reprojection_px + PLANE_MAX_EXTRA_PX:
        return replace(pose, T_cv_from_board=T, reprojection_px=rms, plane_refined=True,
                       plane_note="depth plane kept: " + note)
    return replace(pose, plane_note="depth plane rejected: " + note)


def _stretch(image: np.ndarray, high_percentile: float) -> np.ndarray:
    """(h, w) uint8: clip between the 0.5th and `high_percentile` percentiles, square-root gamma."""
    lo, hi = np.percentile(image, (0.5, high_percentile))
    x = np.clip((image.astype(np.float64) - lo) / max(hi - lo, 1e-9), 0.0, 1.0) ** 0.5
    return np.round(255.0 * x).astype(np.uint8)


def _detect_lenient(gray: np.ndarray, board: Board):
    """ChArUco corners interpolated from a single adjacent marker too (OpenCV's minMarkers = 1): on a
    board far and foreshortened, often only one row of markers next to a corner decodes. Tries the
    same images as `detect_board` (inverted, mirrored) and returns the first with enough corners."""
    from kcapture.calibration.detection import variants_to_try

    for variant in variants_to_try(board):
        image = 255 - gray if "inverted" in variant else gray
        det = _detect_lenient_once(np.ascontiguousarray(image[:, ::-1] if "mirrored" in variant else image),
                                   board)
        if det is not None:
            return replace(det, mirrored="mirrored" in variant, inverted="inverted" in variant)
    return None


def _detect_lenient_once(gray: np.ndarray, board: Board):
    import cv2

    from kcapture.calibration.detection import MIN_CORNERS, Detection

    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    charuco = cv2.aruco.CharucoParameters()
    charuco.minMarkers = 1
    cv_board = board.cv_board()
    corners, ids, _, marker_ids = cv2.aruco.CharucoDetector(cv_board, charuco, params).detectBoard(gray)
    if ids is None or len(ids) < MIN_CORNERS:
        return None
    obj, img = cv_board.matchImagePoints(corners, ids)
    obj = obj.reshape(-1, 3).astype(np.float64)
    spread = np.linalg.svd(obj[:, :2] - obj[:, :2].mean(axis=0), compute_uv=False)
    if spread[1] < 1e-3 * spread[0]:  # all on one line: no pose
        return None
    return Detection(ids.ravel().astype(int), img.reshape(-1, 2).astype(np.float64), obj, False,
                     0 if marker_ids is None else len(marker_ids))


def detect_world_board(path, board: Board):
    """Detect `board` in an IR image file, trying the plain contrast normalisation and denoised,
    harder-clipped ones (a far board in dark, noisy IR beside bright near surfaces), each with the
    standard detector and with corners interpolated from one marker; the detection with most corners
    wins. Raises BoardNotFound (the plain image's reason) when none is usable."""
    import cv2

    from kcapture.calibration.detection import BoardNotFound, detect_board, normalize_contrast, read_image

    raw = read_image(path)
    if raw.ndim == 3:
        raw = cv2.cvtColor(raw, cv2.COLOR_BGR2GRAY)
    images = [normalize_contrast(raw)]
    for sigma in (0.7, 1.2):
        blurred = cv2.GaussianBlur(raw.astype(np.float32), (0, 0), sigma)
        images += [_stretch(blurred, 99.5), _stretch(blurred, 97.0)]
    found, first_error = [], None
    for gray in images:
        try:
            found.append(detect_board(gray, board))
        except BoardNotFound as e:
            first_error = first_error or e
        if board.has_markers:
            lenient = _detect_lenient(gray, board)
            if lenient is not None:
                found.append(lenient)
    if not found:
        raise first_error
    return max(found, key=lambda d: d.n_corners)


def read_depth(path, intr: Intrinsics) -> np.ndarray:
    """A uint16 millimetre depth PNG as (h, w) float64 metres (NaN = no depth); FormatError naming
    the file when it is not a single-channel 16-bit image of the intrinsics' size."""
    return depth_mm_to_m(read_depth_png(path, intr.image_size))


WORLDS: Final = ("main", "board", "floor")


def world_poses(board_from_sensor: dict[str, np.ndarray], world: str, main: str) -> dict[str, np.ndarray]:
    """`T_world_from_sensor` per sensor from `T_board_from_sensor`; world is "board" or the main sensor."""
    if world == "board":
        return {n: check_transform(T, n) for n, T in board_from_sensor.items()}
    if main not in board_from_sensor:
        raise CalibrationError(f"{main}: the main sensor must see the board for --world main")
    T_main_from_board = invert(board_from_sensor[main])
    return {n: T_main_from_board @ T for n, T in board_from_sensor.items()}


# --- the whole stage on a session folder (thin I/O around the functions above) ------------------------


@dataclass(frozen=True)
class ExtrinsicsOutcome:
    """The calibrated rig, the marker poses, the start poses (4, 4) and the ICP stage (or None)."""

    rig: object  # kcapture.formats.rig.Rig
    markers: dict[str, MarkerPose]
    T_start: dict[str, np.ndarray]
    icp: object | None  # kcapture.calibration.icp_stage.IcpStageResult
    floor: object | None = None  # kcapture.calibration.floor.FloorPlane with --world floor


def find_intrinsics(name: str, session_root: Path, folder: Path | None) -> Path:
    """A sensor's intrinsics file: `<folder>/<name>.yaml` when a folder is given, else
    `<session>/calibration/<name>.yaml`, else `./calibration/<name>.yaml`."""
    from kcapture.errors import FormatError

    places = [Path(folder)] if folder is not None else [session_root / "calibration", Path("calibration")]
    for place in places:
        if (place / f"{name}.yaml").is_file():
            return place / f"{name}.yaml"
    raise FormatError(f"{name}: no intrinsics file {name}.yaml in {' or '.join(map(str, places))}")


def depth_files(ext_dir: Path) -> list[Path]:
    """`depth.png` and `depth_NNN.png` of an extrinsics folder."""
    return ([ext_dir / "depth.png"] if (ext_dir / "depth.png").is_file() else []) + \
        sorted(ext_dir.glob("depth_[0-9][0-9][0-9].png"))


def calibrate_session(session, intrinsics_dir: Path | None = None, icp: bool = False, world: str = "main",
                      voxel_m: float | None = None, rig_path: Path = Path("calibration/rig.yaml"),
                      log: Callable[[str], None] = lambda s: None) -> ExtrinsicsOutcome:
    """Run the marker stage (and with `icp` the ICP stage) on a session; nothing is written.

    Raises FormatError or CalibrationError naming the sensor and the file for bad input.
    """
    from kcapture.calibration import registration as icp_mod
    from kcapture.calibration.detection import BoardNotFound
    from kcapture.errors import FormatError
    from kcapture.formats.board import read_board
    from kcapture.formats.camera import read_intrinsics
    from kcapture.formats.rig import Rig, SensorCalib, with_device_serials

    board = read_board(session.world_board_path)
    names = session.sensor_names
    intr_paths = {n: find_intrinsics(n, session.root, intrinsics_dir) for n in names}
    intr = {}
    for n, path in intr_paths.items():
        try:
            intr[n] = read_intrinsics(path)
        except FormatError as e:
            raise FormatError(f"{n}: {e}") from e
    if world not in WORLDS:
        raise ValueError(f"world: expected one of {', '.join(WORLDS)}, got {world!r}")
    markers: dict[str, MarkerPose] = {}
    depth: dict[str, np.ndarray] = {}
    for n in names:
        ext = session.extrinsics_dir(n)
        files = depth_files(ext)
        frames = []
        if files:
            try:
                frames = [read_depth(f, intr[n]) for f in files]
            except FormatError as e:
                raise FormatError(f"{n}: {e}") from e
            depth[n] = icp_mod.average_depth(frames)
        elif icp or world == "floor":
            raise FormatError(f"{n}: {ext / 'depth.png'}: file not found (needed by "
                              f"{'--icp' if icp else '--world floor'})")
        ir = ext / "ir.png"
        try:
            det = detect_world_board(ir, board)
        except BoardNotFound as e:
            if session.sensor(n).coarse_T_world_from_sensor is None:
                raise CalibrationError(f"{n}: {ir}: board not found ({e.reason}) and no "
                                       f"coarse_T_world_from_sensor in session.yaml") from e
            log(f"{n}: board not found in {ir} ({e.reason}); starting ICP from the coarse pose")
            continue
        except FormatError as e:
            raise FormatError(f"{n}: {e}") from e
        if n in depth:
            det = agree_ir_depth(n, ir, det, depth[n], dict(zip(files, frames)), intr[n], log)
        elif det.mirrored:
            log(f"{n}: board found in the mirrored {ir.name} and no depth to tell a mirrored image from a "
                "board seen from behind: taken as a mirrored image")
        T, rms = solve_board_pose(det.object_points, det.image_points, intr[n])
        sigma_deg, sigma_m = pose_sigma(det.object_points, det.image_points, intr[n], T, rms)
        pose = MarkerPose(T, rms, det.n_corners, sigma_deg=sigma_deg, sigma_m=sigma_m)
        if n in depth:
            pose = refine_with_depth_plane(pose, det.object_points, det.image_points, intr[n], board,
                                           depth[n])
        markers[n] = pose
        variant = f" ({det.variant} image)" if det.variant != "normal" else ""
        log(f"{n}: {det.n_corners} corners{variant}, reprojection {pose.reprojection_px:.2f} px; "
            f"{pose.plane_note}")
    T_start = world_poses({n: m.T_board_from_sensor for n, m in markers.items()},
                          "board" if world == "board" else "main", session.main)
    start_kind = {n: "marker" for n in T_start}
    for n in names:
        if n not in T_start:  # a coarse pose is given in the main sensor's frame (the paper's world)
            coarse = check_transform(session.sensor(n).coarse_T_world_from_sensor, f"{n}: coarse pose")
            if world == "board" and session.main in T_start:  # ("floor" is levelled at the end)
                coarse = T_start[session.main] @ coarse
            T_start[n], start_kind[n] = coarse, "coarse"
    stage = None
    clouds = {}
    if icp or "coarse" in start_kind.values() or world == "floor":
        for n in names:
            if n not in depth:
                raise FormatError(f"{n}: {session.extrinsics_dir(n) / 'depth.png'}: file not found "
                                  f"(needed by ICP)")
        clouds = {n: icp_mod.depth_to_cloud(intr[n], depth[n]) for n in names}
        for n, c in clouds.items():
            log(f"{n}: depth cloud of {len(c)} points")
    if icp or "coarse" in start_kind.values():
        from kcapture.calibration.icp_stage import icp_stage

        sigma = {n: (m.sigma_deg, m.sigma_m) for n, m in markers.items()}
        stage = icp_stage(clouds, T_start, start_kind, session.main, voxel_m, log, sigma)
        for r in stage.sensors.values():
            if r.warning:
                log(f"warning: {r.warning}")
    T_final = {n: stage.sensors[n].T_final if stage else T_start[n] for n in names}
    floor = None
    if world == "floor":
        from kcapture.calibration.floor import level_with_floor, session_device_floors

        T_floor_from_main, floor = level_with_floor(clouds, T_final, session.main, log,
                                                    session_device_floors(session, names))
        T_final = {n: T_floor_from_main @ T for n, T in T_final.items()}
        T_start = {n: T_floor_from_main @ T for n, T in T_start.items()}
    sensors = {}
    for s in session.sensors:
        r = stage.sensors[s.id] if stage else None
        rel = os.path.relpath(intr_paths[s.id].resolve(), Path(rig_path).resolve().parent)
        sensors[s.id] = SensorCalib(
            s.id, s.sensor_id, T_final[s.id], intrinsics=rel,
            source=r.source if r else "marker", icp=r.icp if r and s.id != session.main else None,
            reprojection_px=markers[s.id].reprojection_px if s.id in markers else None)
    rig = with_device_serials(Rig(session.main if world == "main" else world, sensors), session.root)
    return ExtrinsicsOutcome(rig, markers, T_start, stage, floor)


def _board_mask(det, shape: tuple[int, int], grow: float = 1.6) -> np.ndarray:
    """(h, w) bool: the board's area around its detected corners (their hull grown about its centre)."""
    import cv2

    pts = det.image_points
    centre = pts.mean(axis=0)
    hull = cv2.convexHull(((pts - centre) * grow + centre).astype(np.int32))
    mask = np.zeros(shape, np.uint8)
    cv2.fillConvexPoly(mask, hull, 1)
    return mask.astype(bool)


def agree_ir_depth(name: str, ir_path: Path, det, depth_m: np.ndarray, frames: dict, intr: Intrinsics,
                   log: Callable[[str], None] = lambda s: None):
    """Check that a sensor's IR and depth agree (`kcapture.calibration.ir_depth`) and settle what a
    mirrored board detection means; returns the detection to use (its corners in the pixels of the
    image that agrees with the depth).

    A board found only in the mirrored IR is a mirrored IR image when the IR flipped back agrees with the
    depth (or nothing tells), else a board seen from behind (`Detection.seen_from_behind`). A depth image
    that is mirrored or shifted against the IR is refused: CalibrationError naming the file (each of
    `frames`, {path: (h, w) metres}, is checked).
    """
    from kcapture.calibration.detection import read_image
    from kcapture.calibration.ir_depth import check_ir_depth, ir_mirrored

    ir = read_image(ir_path)
    if ir.ndim == 3:
        ir = ir.mean(axis=2)
    mask = _board_mask(det, ir.shape)
    if det.mirrored:
        mirrored_ir = ir_mirrored(ir, depth_m, intr, mask[:, ::-1])
        if mirrored_ir is False:
            log(f"{name}: {ir_path.name}: the board is seen from behind (mirrored print, the IR agrees with "
                "the depth as stored): its back face is used")
            det = det.seen_from_behind(ir.shape[1])
            mask = _board_mask(det, ir.shape)
        else:
            log(f"{name}: {ir_path.name} is mirrored left to right (the board decodes only flipped"
                + (", and the IR flipped back agrees with the depth" if mirrored_ir else "")
                + "): its corners are used un-mirrored; store IR images un-mirrored (formats.md)")
            ir = ir[:, ::-1]
    verdicts = {path: check_ir_depth(ir, d, intr, mask) for path, d in frames.items()}
    bad = {path: v for path, v in verdicts.items() if v.kind in ("mirrored", "shifted")}
    if bad:
        path, verdict = next(iter(bad.items()))
        others = f" (and {', '.join(p.name for p in list(bad)[1:])})" if len(bad) > 1 else ""
        raise CalibrationError(f"{name}: {path}{others}: depth refused, {verdict.describe()}; store depth "
                               "un-mirrored and aligned pixel for pixel with ir.png (formats.md section 6)")
    verdict = next(iter(verdicts.values()))
    log(f"{name}: IR and depth agree ({verdict.describe()})")
    return det


__all__ = ["calibrate_session", "ExtrinsicsOutcome", "find_intrinsics", "depth_files", "MarkerPose",
           "solve_board_pose", "detect_world_board", "read_depth", "refine_with_depth_plane",
           "board_plane_points", "world_poses", "pose_sigma", "agree_ir_depth", "WORLDS"]
