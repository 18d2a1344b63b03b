"""The simulated studio: a room mesh, the world-origin board in it, and Kinect v2 depth frames.

Frames, metres: room = the floor frame (X, Z horizontal, Y up, floor at y = 0); sensor = Kinect camera
space; cv = the OpenCV frame of the same IR camera (see `kcapture.transforms`). Depth images are
uint16 millimetres, (height, width), un-mirrored, 0 where the sensor reports no depth.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Final

import numpy as np
import open3d as o3d

from kcapture.board import Board
from kcapture.camera import Intrinsics, pixel_rays, project
from kcapture.fileio import atomic_write_bytes
from kcapture.transforms import T_cv_from_sensor, T_sensor_from_cv, check_transform, invert

DEPTH_MIN_M: Final = 0.5  # Kinect v2 depth range (design.md)
DEPTH_MAX_M: Final = 4.5
BOARD_THICKNESS_M: Final = 0.006  # a board glued on a thin plate
ROOM_SIZE_M: Final = (7.0, 7.0)  # floor (x, z) extent, centred on the room origin
ROOM_HEIGHT_M: Final = 2.8
WALL_THICKNESS_M: Final = 0.1
# Kinect v2 axial noise: about 1 mm at 1 m growing with the square of distance (Fankhauser et al.,
# "Kinect v2 for mobile robot navigation", 2015), larger at oblique incidence.
NOISE_BASE_M: Final = 0.0005
NOISE_QUAD_M_PER_M2: Final = 0.00025
EDGE_JUMP_RATIO: Final = 0.04  # a neighbour more than 4 % nearer/farther: a flying pixel, dropped
MIN_INCIDENCE_COS: Final = 0.12  # grazing surfaces return no depth
DROPOUT_RATE: Final = 0.002  # isolated invalid pixels


def _box(size: tuple[float, float, float], T_room_from_box: np.ndarray) -> o3d.geometry.TriangleMesh:
    """An axis-aligned box [0, size] in its own frame, placed by `T_room_from_box` (4, 4)."""
    box = o3d.geometry.TriangleMesh.create_box(*map(float, size))
    box.transform(T_room_from_box)
    return box


def _translation(x: float, y: float, z: float, yaw_rad: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[:3, 3] = (x, y, z)
    return T


def board_mesh(board: Board, T_room_from_board: np.ndarray) -> o3d.geometry.TriangleMesh:
    """The board as a thin box: its printed face is the board's z = 0 plane, the plate behind (+z)."""
    w, h = board.size_m
    return _box((w, h, BOARD_THICKNESS_M), check_transform(T_room_from_board, "T_room_from_board"))


def make_room(rng: np.random.Generator, board: Board | None = None,
              T_room_from_board: np.ndarray | None = None, n_boxes: int = 7) -> o3d.geometry.TriangleMesh:
    """Floor, four walls, `n_boxes` furniture boxes near the walls and optionally the world board.

    The capture area (radius 1.6 m around the room origin) stays free of furniture.
    """
    half_x, half_z = ROOM_SIZE_M[0] / 2, ROOM_SIZE_M[1] / 2
    t = WALL_THICKNESS_M
    parts = [
        _box((2 * half_x + 2 * t, t, 2 * half_z + 2 * t), _translation(-half_x - t, -t, -half_z - t)),
        _box((t, ROOM_HEIGHT_M, 2 * half_z), _translation(-half_x - t, 0, -half_z)),
        _box((t, ROOM_HEIGHT_M, 2 * half_z), _translation(half_x, 0, -half_z)),
        _box((2 * half_x, ROOM_HEIGHT_M, t), _translation(-half_x, 0, -half_z - t)),
        _box((2 * half_x, ROOM_HEIGHT_M, t), _translation(-half_x, 0, half_z)),
    ]
    for i in range(n_boxes):
        size = rng.uniform([0.4, 0.3, 0.4], [1.2, 1.6, 0.9])
        angle = 2 * np.pi * (i + rng.uniform(0.1, 0.9)) / n_boxes
        radius = rng.uniform(1.9, 2.6)
        yaw = rng.uniform(-np.pi, np.pi)
        centre = np.array([radius * np.cos(angle), 0.0, radius * np.sin(angle)])
        T = _translation(*centre, yaw) @ _translation(-size[0] / 2, 0, -size[2] / 2)
        parts.append(_box(tuple(size), T))
    if board is not None:
        if T_room_from_board is None:
            raise ValueError("make_room: a board needs its T_room_from_board")
        parts.append(board_mesh(board, T_room_from_board))
    room = o3d.geometry.TriangleMesh()
    for part in parts:
        room += part
    return room


def world_board_pose(sensors_T_room_from_sensor: list, board: Board | None = None) -> np.ndarray:
    """`T_room_from_board` of a board lying face up on the floor, centred below the sensors' middle.

    sensors_T_room_from_sensor : list of (4, 4). The board's x runs along room X, its y along room Z
    and its z points down into the floor, so its printed face looks up at every sensor. `board`
    (default the project board) gives the size used to centre it.
    """
    if not sensors_T_room_from_sensor:
        raise ValueError("world_board_pose: needs at least one sensor pose")
    positions = np.array([check_transform(T, "T_room_from_sensor")[:3, 3]
                          for T in sensors_T_room_from_sensor])
    centre = positions.mean(axis=0)
    w, h = (board or Board()).size_m
    T = np.eye(4)
    T[:3, :3] = np.column_stack([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    T[:3, 3] = [centre[0] - w / 2, BOARD_THICKNESS_M, centre[2] - h / 2]
    return T


def raycasting_scene(mesh: o3d.geometry.TriangleMesh) -> o3d.t.geometry.RaycastingScene:
    """An Open3D ray-casting scene of a legacy triangle mesh, to render many views of one room."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene


def cast_depth(scene: o3d.t.geometry.RaycastingScene, intr: Intrinsics,
               T_room_from_sensor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact depth (Z in the camera frame, metres, inf where nothing is hit) and the cosine of the
    incidence angle, both (height, width), through the intrinsics with distortion."""
    T_room_from_sensor = check_transform(T_room_from_sensor, "T_room_from_sensor")
    w, h = intr.image_size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays_cv = pixel_rays(intr, np.stack([u, v], axis=-1)).reshape(-1, 3)  # z = 1: t_hit is depth
    T_room_from_cv = T_room_from_sensor @ T_sensor_from_cv
    directions = rays_cv @ T_room_from_cv[:3, :3].T
    origins = np.broadcast_to(T_room_from_cv[:3, 3], directions.shape)
    rays = o3d.core.Tensor(np.hstack([origins, directions]).astype(np.float32))
    hit = scene.cast_rays(rays)
    depth = hit["t_hit"].numpy().astype(np.float64)
    normals = hit["primitive_normals"].numpy().astype(np.float64)
    unit = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    cos = np.abs(np.einsum("ij,ij->i", normals, unit))
    return depth.reshape(h, w), cos.reshape(h, w)


def render_depth(mesh_or_scene, intr: Intrinsics, T_room_from_sensor: np.ndarray,
                 rng: np.random.Generator, noise: bool = True) -> np.ndarray:
    """A Kinect v2 depth frame (height, width) uint16 millimetres of the static scene.

    Ray cast through the intrinsics with distortion; Gaussian axial noise growing with the square of
    distance and with oblique incidence; 0 at depth discontinuities (flying pixels), at grazing
    incidence, outside 0.5-4.5 m and at a few random pixels. `noise=False` keeps only the range gate.
    """
    scene = (mesh_or_scene if isinstance(mesh_or_scene, o3d.t.geometry.RaycastingScene)
             else raycasting_scene(mesh_or_scene))
    depth, cos = cast_depth(scene, intr, T_room_from_sensor)
    valid = np.isfinite(depth) & (depth >= DEPTH_MIN_M) & (depth <= DEPTH_MAX_M)
    if noise:
        valid &= cos >= MIN_INCIDENCE_COS
        padded = np.pad(np.where(np.isfinite(depth), depth, 1e3), 1, mode="edge")
        centre = padded[1:-1, 1:-1]
        jump = np.zeros_like(centre)
        for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
            neighbour = padded[dy:dy + centre.shape[0], dx:dx + centre.shape[1]]
            jump = np.maximum(jump, np.abs(neighbour - centre))
        valid &= jump <= EDGE_JUMP_RATIO * centre
        valid &= rng.random(depth.shape) >= DROPOUT_RATE
        sigma = (NOISE_BASE_M + NOISE_QUAD_M_PER_M2 * np.where(valid, depth, 0) ** 2)
        sigma /= np.sqrt(np.maximum(cos, MIN_INCIDENCE_COS))
        depth = depth + rng.standard_normal(depth.shape) * sigma
        valid &= (depth >= DEPTH_MIN_M) & (depth <= DEPTH_MAX_M)
    depth_mm = np.where(valid, np.round(np.where(valid, depth, 0.0) * 1000.0), 0)
    return np.clip(depth_mm, 0, np.iinfo(np.uint16).max).astype(np.uint16)


def board_in_view(board: Board, intr: Intrinsics, T_cv_from_board: np.ndarray) -> bool:
    """True when all four board corners are in front of the camera and inside the image."""
    w, h = board.size_m
    corners = np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0]], dtype=np.float64)
    corners_cv = corners @ T_cv_from_board[:3, :3].T + T_cv_from_board[:3, 3]
    if np.any(corners_cv[:, 2] <= DEPTH_MIN_M / 2):
        return False
    px = project(intr, corners_cv)
    width, height = intr.image_size
    return bool(np.all((px >= 0) & (px <= [width - 1, height - 1])))


def ir_background(depth_mm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """An IR-like (height, width) float image in [0, 1] of the room: active light falling off with
    distance squared, a little texture, black where there is no return."""
    depth_m = depth_mm.astype(np.float64) / 1000.0
    with np.errstate(divide="ignore"):
        level = np.where(depth_m > 0, 0.35 / np.maximum(depth_m, 0.5) ** 2, 0.0)
    return np.clip(level * rng.uniform(0.85, 1.15, depth_m.shape), 0.0, 1.0)


def _write_png(path: Path, image: np.ndarray) -> None:
    import cv2

    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, data.tobytes())


def depth_file_names(n_depth: int) -> list[str]:
    """`depth.png` then `depth_001.png` ... for `n_depth` static depth frames in total."""
    return ["depth.png"] + [f"depth_{i:03d}.png" for i in range(1, n_depth)]


def write_extrinsic_views(sensor_dir: str | os.PathLike, board: Board, intr: Intrinsics,
                          T_room_from_sensor: np.ndarray, T_room_from_board: np.ndarray,
                          room_mesh, rng: np.random.Generator, n_depth: int = 3) -> dict:
    """Write `<sensor_dir>/extrinsics/`: `ir.png` (the world board), `depth.png` and `depth_NNN.png`.

    room_mesh : the room (with the board) as a TriangleMesh or RaycastingScene. Returns
    {file name: true (4, 4) T_cv_from_board, or None when the board is not fully in view}.
    """
    from kcapture.simulator.boards import render_board_image

    if n_depth < 1:
        raise ValueError(f"write_extrinsic_views: n_depth must be >= 1, got {n_depth}")
    out = Path(sensor_dir) / "extrinsics"
    T_cv_from_board = (T_cv_from_sensor @ invert(check_transform(T_room_from_sensor, "T_room_from_sensor"))
                       @ check_transform(T_room_from_board, "T_room_from_board"))
    pose = T_cv_from_board if board_in_view(board, intr, T_cv_from_board) else None
    scene = (room_mesh if isinstance(room_mesh, o3d.t.geometry.RaycastingScene)
             else raycasting_scene(room_mesh))
    poses: dict = {}
    for name in depth_file_names(n_depth):
        depth_mm = render_depth(scene, intr, T_room_from_sensor, rng)
        _write_png(out / name, depth_mm)
        if name == "depth.png":
            background = ir_background(depth_mm, rng)
        poses[name] = pose
    ir = render_board_image(board, intr, T_cv_from_board, rng, background=background)
    _write_png(out / "ir.png", ir)
    poses["ir.png"] = pose
    return poses


__all__ = ["make_room", "world_board_pose", "render_depth", "write_extrinsic_views", "raycasting_scene",
           "cast_depth", "board_mesh", "board_in_view", "depth_file_names", "DEPTH_MAX_M", "DEPTH_MIN_M"]
