"""Headless pictures of clouds, skeletons, axes and sensor frusta, through Open3D's OffscreenRenderer.

Camera model (so that pixels are predictable): a `RenderCamera` is a distortion-free pinhole in
OpenCV's convention (X right, Y down, Z forward; pixel (u, v) has its centre at integer u, v) and
`T_cv_from_world`. A scene is a list of plain primitives (`Spheres`, `Lines`, `Sticks`, `Cloud`) in the
world frame, built by pure functions; only `Renderer` touches Open3D. Filament runs on Vulkan; on a
machine without a GPU that is Mesa's llvmpipe from the Debian package mesa-vulkan-drivers.
"""

from __future__ import annotations

import ctypes
import logging
import os
import sys
from dataclasses import dataclass
from typing import Final

import numpy as np

from kcapture.camera import Intrinsics, pixel_rays
from kcapture.errors import KcaptureError
from kcapture.skeleton import BONES, N_JOINTS, TrackingState
from kcapture.transforms import T_sensor_from_cv, apply, check_shape, check_transform, invert, look_at

log = logging.getLogger(__name__)

VIEWS: Final = ("front", "top", "iso")
DEFAULT_SIZE: Final = (1280, 720)  # (width, height) pixels
DEFAULT_FOV_DEG: Final = 45.0  # vertical field of view of the presets
BACKGROUND: Final = (1.0, 1.0, 1.0)
FUSED_COLOUR: Final = (0.10, 0.10, 0.12)
GRID_COLOUR: Final = (0.72, 0.72, 0.72)
AXIS_COLOURS: Final = ((0.9, 0.1, 0.1), (0.1, 0.75, 0.1), (0.1, 0.2, 0.95))  # X red, Y green, Z blue
# One colour per sensor, in rig order (distinct hues that survive tone mapping).
SENSOR_COLOURS: Final = ((0.95, 0.45, 0.05), (0.10, 0.45, 0.95), (0.15, 0.70, 0.25), (0.80, 0.15, 0.70),
                         (0.05, 0.70, 0.75), (0.85, 0.70, 0.05), (0.55, 0.30, 0.10), (0.45, 0.45, 0.95))
INFERRED_DIM: Final = 0.5  # an Inferred joint's colour moves this far towards the background
_SPHERE_RESOLUTION: Final = 10
_CYLINDER_RESOLUTION: Final = 12


class RendererUnavailable(KcaptureError):
    """No headless renderer can start here; the message names the missing system package."""


# ---------------------------------------------------------------------------------------------------
# Cameras (pure)


@dataclass(frozen=True, eq=False)
class RenderCamera:
    """A virtual pinhole camera: `intrinsics` without distortion and `T_cv_from_world` (4, 4)."""

    intrinsics: Intrinsics
    T_cv_from_world: np.ndarray

    @property
    def image_size(self) -> tuple[int, int]:
        return self.intrinsics.image_size

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) of world points (..., 3); NaN behind the camera."""
        p = apply(self.T_cv_from_world, points_world)
        with np.errstate(invalid="ignore", divide="ignore"):
            z = np.where(p[..., 2] > 1e-9, p[..., 2], np.nan)
        intr = self.intrinsics
        return np.stack([intr.fx * p[..., 0] / z + intr.cx, intr.fy * p[..., 1] / z + intr.cy], axis=-1)


def pinhole(image_size: tuple[int, int], fov_deg: float = DEFAULT_FOV_DEG) -> Intrinsics:
    """Square-pixel intrinsics with vertical field of view `fov_deg`, principal point at the centre."""
    w, h = (int(v) for v in image_size)
    if w < 1 or h < 1:
        raise ValueError(f"image_size: expected positive (width, height), got {image_size}")
    if not 1.0 < fov_deg < 170.0:
        raise ValueError(f"fov_deg: expected 1 to 170 degrees, got {fov_deg}")
    f = 0.5 * h / np.tan(np.radians(fov_deg) / 2)
    return Intrinsics((w, h), f, f, (w - 1) / 2, (h - 1) / 2, camera_name="render")


def look_at_camera(eye, target, up, image_size: tuple[int, int] = DEFAULT_SIZE,
                   fov_deg: float = DEFAULT_FOV_DEG) -> RenderCamera:
    """A camera at `eye` (3,) looking at `target` (3,), image up as close to `up` (3,) as possible."""
    T_world_from_cv = look_at(np.asarray(eye, float), np.asarray(target, float),
                              np.asarray(up, float)) @ T_sensor_from_cv
    return RenderCamera(pinhole(image_size, fov_deg), invert(T_world_from_cv))


def _unit(v, name: str) -> np.ndarray:
    v = check_shape(v, (3,), name)
    n = np.linalg.norm(v)
    if not n > 1e-9:
        raise ValueError(f"{name}: expected a non-zero vector, got {v.tolist()}")
    return v / n


def camera_preset(view: str, center, radius: float, image_size: tuple[int, int] = DEFAULT_SIZE,
                  up=(0.0, 1.0, 0.0), forward=(0.0, 0.0, 1.0),
                  fov_deg: float = DEFAULT_FOV_DEG) -> RenderCamera:
    """A fixed view of a sphere (`center` (3,), `radius` m) so that it fills the image.

    `up` is the world's vertical and `forward` the main viewing direction (both (3,), world frame;
    by default the main sensor's +Y and +Z). front: looking along `forward`; top: looking down with
    `forward` at the top of the image; iso: from behind, above and to the side.
    """
    if view not in VIEWS:
        raise ValueError(f"unknown view {view!r} (known: {', '.join(VIEWS)})")
    if not radius > 0:
        raise ValueError(f"radius: expected a positive number of metres, got {radius}")
    center = check_shape(center, (3,), "center")
    up = _unit(up, "up")
    forward = np.asarray(forward, float) - np.dot(forward, up) * up
    forward = _unit(forward, "forward (not parallel to up)")
    side = np.cross(up, forward)
    intr = pinhole(image_size, fov_deg)
    w, h = intr.image_size
    half_v = np.radians(fov_deg) / 2
    half_h = np.arctan(np.tan(half_v) * w / h)
    distance = radius / np.sin(min(half_v, half_h))
    if view == "front":
        offset, image_up = -forward, up
    elif view == "top":
        offset, image_up = up, forward
    else:
        offset, image_up = _unit(-0.8 * forward + 0.6 * up + 0.55 * side, "iso"), up
    return look_at_camera(center + distance * offset, center, image_up, (w, h), fov_deg)


def framing(points: np.ndarray, min_radius: float = 0.8, margin: float = 1.1) -> tuple[np.ndarray, float]:
    """Centre (3,) and radius (m) of the box holding the 1st-99th percentile of points (..., 3)."""
    p = check_shape(points, (..., 3), "points").reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) == 0:
        return np.zeros(3), min_radius
    lo, hi = np.percentile(p, 1, axis=0), np.percentile(p, 99, axis=0)
    return (lo + hi) / 2, max(min_radius, margin * float(np.linalg.norm(hi - lo)) / 2)


def estimate_up(joints: np.ndarray) -> np.ndarray:
    """The world's vertical (3,) from skeletons (..., 25, 3): mean SpineBase -> SpineShoulder
    direction; (0, 1, 0) when no torso is available."""
    joints = check_shape(joints, (..., N_JOINTS, 3), "joints").reshape(-1, N_JOINTS, 3)
    spine = joints[:, 20] - joints[:, 0]
    spine = spine[np.isfinite(spine).all(axis=1)]
    norms = np.linalg.norm(spine, axis=1)
    spine = spine[norms > 0.1] / norms[norms > 0.1, None]
    if len(spine) == 0:
        return np.array([0.0, 1.0, 0.0])
    return _unit(spine.mean(axis=0), "up")


# ---------------------------------------------------------------------------------------------------
# Scene primitives (pure). Colours are RGB in [0, 1]; all points in the world frame, metres.


@dataclass(frozen=True, eq=False)
class Spheres:
    """Spheres: centers (N, 3), one radius (m), colours (N, 3)."""

    centers: np.ndarray
    radius: float
    colours: np.ndarray


@dataclass(frozen=True, eq=False)
class Sticks:
    """Cylinders from starts (N, 3) to ends (N, 3), one radius (m), colours (N, 3)."""

    starts: np.ndarray
    ends: np.ndarray
    radius: float
    colours: np.ndarray


@dataclass(frozen=True, eq=False)
class Lines:
    """Line segments of constant on-screen width: starts (N, 3), ends (N, 3), colours (N, 3)."""

    starts: np.ndarray
    ends: np.ndarray
    colours: np.ndarray
    width_px: float = 1.5


@dataclass(frozen=True, eq=False)
class Cloud:
    """Points (N, 3) with colours (N, 3), drawn as squares of size_px pixels."""

    points: np.ndarray
    colours: np.ndarray
    size_px: float = 2.0


Primitive = Spheres | Sticks | Lines | Cloud


def _colours(colour, n: int) -> np.ndarray:
    return np.broadcast_to(np.asarray(colour, float), (n, 3)).copy()


def dim(colour, amount: float = INFERRED_DIM, background=BACKGROUND) -> tuple[float, float, float]:
    """`colour` moved `amount` (0 to 1) of the way towards the background."""
    c = (1 - amount) * np.asarray(colour, float) + amount * np.asarray(background, float)
    return tuple(float(v) for v in c)


def skeleton_primitives(joints: np.ndarray, states: np.ndarray, colour, joint_radius: float = 0.03,
                        bone_width_px: float = 4.0, bone_colour=None,
                        background=BACKGROUND) -> list[Primitive]:
    """Bones as lines and joints as spheres for one skeleton.

    joints (25, 3) world metres; states (25,) uint8. NotTracked or non-finite joints are not drawn;
    Inferred joints, and bones touching one, take the dimmed colour. Bones are in `bone_colour`
    (default `colour`).
    """
    joints = check_shape(joints, (N_JOINTS, 3), "joints")
    states = check_shape(states, (N_JOINTS,), "states")
    shown = np.isfinite(joints).all(axis=1) & (states > TrackingState.NotTracked)
    inferred = states == TrackingState.Inferred
    full, dimmed = np.asarray(colour, float), np.asarray(dim(colour, background=background))
    joint_colours = np.where(inferred[:, None], dimmed, full)
    bones = np.array([b for b in BONES if shown[b[0]] and shown[b[1]]], dtype=int).reshape(-1, 2)
    out: list[Primitive] = []
    if len(bones):
        bone_full = full if bone_colour is None else np.asarray(bone_colour, float)
        bone_dimmed = np.asarray(dim(bone_full, background=background))
        bone_dim = inferred[bones[:, 0]] | inferred[bones[:, 1]]
        out.append(Lines(joints[bones[:, 0]], joints[bones[:, 1]],
                         np.where(bone_dim[:, None], bone_dimmed, bone_full), bone_width_px))
    if shown.any():
        out.append(Spheres(joints[shown], joint_radius, joint_colours[shown]))
    return out


def axes_primitives(length: float = 0.5, radius: float = 0.012,
                    T_world_from_frame: np.ndarray | None = None) -> list[Primitive]:
    """The X (red), Y (green), Z (blue) axes of a frame (default the world) as sticks."""
    T = np.eye(4) if T_world_from_frame is None else check_transform(T_world_from_frame)
    origin = np.broadcast_to(T[:3, 3], (3, 3))
    return [Sticks(origin.copy(), origin + length * T[:3, :3].T, radius, np.array(AXIS_COLOURS))]


def grid_primitives(center, up=(0.0, 1.0, 0.0), forward=(0.0, 0.0, 1.0), size_m: float = 6.0,
                    step_m: float = 0.5, colour=GRID_COLOUR) -> list[Primitive]:
    """A square floor grid of `size_m` with lines every `step_m`, in the plane through `center` (3,)
    normal to `up`, one set of lines along `forward`."""
    center = check_shape(center, (3,), "center")
    up = _unit(up, "up")
    a = _unit(np.asarray(forward, float) - np.dot(forward, up) * up, "forward (not parallel to up)")
    b = np.cross(up, a)
    ticks = np.arange(-size_m / 2, size_m / 2 + 1e-9, step_m)
    half = size_m / 2
    starts = np.concatenate([center + np.outer(ticks, b) - half * a, center + np.outer(ticks, a) - half * b])
    ends = np.concatenate([center + np.outer(ticks, b) + half * a, center + np.outer(ticks, a) + half * b])
    return [Lines(starts, ends, _colours(colour, len(starts)), 1.0)]


def frustum_primitives(T_world_from_sensor: np.ndarray, intrinsics: Intrinsics, colour,
                       depth_m: float = 0.35, width_px: float = 2.0) -> list[Primitive]:
    """A sensor's viewing pyramid: its origin joined to the image corners at `depth_m`, and the
    rectangle of those corners; the sensor frame is Kinect camera space."""
    T = check_transform(T_world_from_sensor, "T_world_from_sensor")
    w, h = intrinsics.image_size
    corners_px = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], float)
    corners_cv = pixel_rays(intrinsics, corners_px) * depth_m
    corners = apply(T @ T_sensor_from_cv, corners_cv)
    origin = np.broadcast_to(T[:3, 3], (4, 3))
    starts = np.concatenate([origin, corners])
    ends = np.concatenate([corners, np.roll(corners, -1, axis=0)])
    return [Lines(starts, ends, _colours(colour, 8), width_px)]


def cloud_primitive(points: np.ndarray, colour, size_px: float = 2.0) -> Cloud:
    """A point cloud (..., 3) in one colour; non-finite points are dropped."""
    p = check_shape(points, (..., 3), "points").reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    return Cloud(p, _colours(colour, len(p)), size_px)


def primitive_points(primitives: list[Primitive]) -> np.ndarray:
    """All anchor points (M, 3) of the primitives, for framing."""
    parts = [np.zeros((0, 3))]
    for p in primitives:
        if isinstance(p, Spheres):
            parts.append(p.centers)
        elif isinstance(p, Cloud):
            parts.append(p.points)
        else:
            parts += [p.starts, p.ends]
    return np.concatenate(parts)


# ---------------------------------------------------------------------------------------------------
# Reading pictures back (pure): which sensor colour is where, and how much the colours mix.


def label_colours(image: np.ndarray, colours: np.ndarray, tol: float = 40.0) -> np.ndarray:
    """Per pixel the index of the nearest of `colours` (N, 3) uint8 within `tol` (RGB distance), else -1.

    image (h, w, 3) uint8 -> (h, w) int.
    """
    image = check_shape(image, (None, None, 3), "image")
    colours = check_shape(colours, (None, 3), "colours")
    d = np.linalg.norm(image[:, :, None, :].astype(float) - colours[None, None].astype(float), axis=-1)
    labels = np.argmin(d, axis=-1)
    return np.where(np.min(d, axis=-1) <= tol, labels, -1)


def colour_mixing(labels: np.ndarray, n_colours: int, radius_px: int = 2) -> float:
    """Fraction of the coloured area where at least two of the colours lie within `radius_px`.

    labels (h, w) int from `label_colours`. Clouds of two sensors that coincide interleave their
    colours on every shared surface; a misaligned one hides or is hidden, so this drops.
    """
    from scipy.ndimage import maximum_filter

    size = 2 * int(radius_px) + 1
    near = np.stack([maximum_filter(labels == i, size=size) for i in range(n_colours)])
    coloured = near.any(axis=0)
    if not coloured.any():
        return 0.0
    return float((near.sum(axis=0) >= 2).sum() / coloured.sum())


# ---------------------------------------------------------------------------------------------------
# The renderer (Open3D)


class _VkInstanceCreateInfo(ctypes.Structure):
    _fields_ = [("sType", ctypes.c_int32), ("pNext", ctypes.c_void_p), ("flags", ctypes.c_uint32),
                ("pApplicationInfo", ctypes.c_void_p), ("enabledLayerCount", ctypes.c_uint32),
                ("ppEnabledLayerNames", ctypes.c_void_p), ("enabledExtensionCount", ctypes.c_uint32),
                ("ppEnabledExtensionNames", ctypes.c_void_p)]


def _vulkan_device_count(vulkan: ctypes.CDLL) -> int:
    """Physical devices the Vulkan loader finds (-1 when no instance can be created)."""
    instance = ctypes.c_void_p()
    info = _VkInstanceCreateInfo(sType=1)  # VK_STRUCTURE_TYPE_INSTANCE_CREATE_INFO
    if vulkan.vkCreateInstance(ctypes.byref(info), None, ctypes.byref(instance)) != 0:
        return -1
    try:
        count = ctypes.c_uint32(0)
        vulkan.vkEnumeratePhysicalDevices(instance, ctypes.byref(count), None)
        return int(count.value)
    finally:
        vulkan.vkDestroyInstance(instance, None)


def check_renderer() -> None:
    """Raise RendererUnavailable naming the missing Debian package when Filament's Vulkan backend
    would not start (it aborts the process instead of raising). Linux only; elsewhere Open3D picks
    its own backend."""
    if not sys.platform.startswith("linux"):
        return
    try:
        vulkan = ctypes.CDLL("libvulkan.so.1")
    except OSError:
        raise RendererUnavailable("no headless renderer: the Vulkan loader libvulkan.so.1 is missing "
                                  "(install the Debian package libvulkan1)") from None
    if _vulkan_device_count(vulkan) <= 0:
        raise RendererUnavailable("no headless renderer: Vulkan finds no device, not even the CPU one "
                                  "(install the Debian package mesa-vulkan-drivers)")


def _unit_sphere():
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_sphere(1.0, _SPHERE_RESOLUTION)
    return np.asarray(m.vertices), np.asarray(m.triangles)


def _unit_cylinder():
    """A cylinder of radius 1 along z from 0 to 1."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_cylinder(1.0, 1.0, _CYLINDER_RESOLUTION, 1)
    return np.asarray(m.vertices) + [0.0, 0.0, 0.5], np.asarray(m.triangles)


def _basis_from_z(directions: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations whose third column is each unit direction (N, 3)."""
    helper = np.where(np.abs(directions[:, [0]]) < 0.9, [[1.0, 0, 0]], [[0.0, 1, 0]])
    x = np.cross(helper, directions)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(directions, x)
    return np.stack([x, y, directions], axis=-1)


class _Offscreen:
    """Open3D's OffscreenRenderer of one image size and the conversion of primitives to its geometry.
    Lives in the render worker process only (see `Renderer`)."""

    def __init__(self, image_size: tuple[int, int]):
        import open3d as o3d
        from open3d.visualization import rendering

        self._o3d, self._rendering = o3d, rendering
        self.image_size = image_size
        self._sphere = _unit_sphere()
        self._cylinder = _unit_cylinder()
        self._shown: list = []
        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
        self._renderer = rendering.OffscreenRenderer(*image_size)
        # Draw each kind of primitive once, so that Filament builds its pipelines here.
        p = np.array([[0.0, 0.0, 2.0], [0.1, 0.1, 2.0]])
        c = np.ones((2, 3))
        self.render([Spheres(p, 0.05, c), Sticks(p[:1], p[1:], 0.01, c[:1]), Lines(p[:1], p[1:], c[:1]),
                     Cloud(p, c)], RenderCamera(pinhole(image_size), np.eye(4)), BACKGROUND)

    def _material(self, shader: str, **kw):
        m = self._rendering.MaterialRecord()
        m.shader = shader
        m.base_color = [1.0, 1.0, 1.0, 1.0]
        for key, value in kw.items():
            setattr(m, key, value)
        return m

    def _mesh(self, vertices: np.ndarray, triangles: np.ndarray, colours: np.ndarray):
        o3d = self._o3d
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices),
                                         o3d.utility.Vector3iVector(triangles))
        mesh.vertex_colors = o3d.utility.Vector3dVector(colours)
        return mesh

    def _instances(self, template, transforms: np.ndarray, offsets: np.ndarray, colours: np.ndarray):
        """One mesh of template copies: vertex v of copy i at transforms[i] @ v + offsets[i]."""
        verts, tris = template
        n, nv = len(offsets), len(verts)
        all_verts = np.einsum("nij,vj->nvi", transforms, verts) + offsets[:, None, :]
        all_tris = tris[None] + (np.arange(n) * nv)[:, None, None]
        return self._mesh(all_verts.reshape(-1, 3), all_tris.reshape(-1, 3),
                          np.repeat(colours, nv, axis=0))

    def _geometry(self, p: Primitive):
        o3d = self._o3d
        if isinstance(p, Spheres):
            scale = np.broadcast_to(np.eye(3) * p.radius, (len(p.centers), 3, 3))
            return self._instances(self._sphere, scale, p.centers, p.colours), self._material("defaultUnlit")
        if isinstance(p, Sticks):
            axis = p.ends - p.starts
            length = np.linalg.norm(axis, axis=1)
            keep = length > 1e-9
            rot = _basis_from_z(axis[keep] / length[keep, None])
            scale = np.einsum("nij,nj->nij", rot, np.stack(
                [np.full(keep.sum(), p.radius), np.full(keep.sum(), p.radius), length[keep]], axis=1))
            return (self._instances(self._cylinder, scale, p.starts[keep], p.colours[keep]),
                    self._material("defaultUnlit"))
        if isinstance(p, Lines):
            n = len(p.starts)
            lines = o3d.geometry.LineSet(o3d.utility.Vector3dVector(np.concatenate([p.starts, p.ends])),
                                         o3d.utility.Vector2iVector(np.stack([np.arange(n),
                                                                              np.arange(n) + n], 1)))
            lines.colors = o3d.utility.Vector3dVector(p.colours)
            return lines, self._material("unlitLine", line_width=float(p.width_px))
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p.points))
        cloud.colors = o3d.utility.Vector3dVector(p.colours)
        return cloud, self._material("defaultUnlit", point_size=float(p.size_px))

    def render(self, primitives: list[Primitive], camera: RenderCamera, background) -> np.ndarray:
        scene = self._renderer.scene
        scene.clear_geometry()
        scene.set_background([*map(float, background), 1.0])
        # Keep the geometries alive until the next render: Filament may still read their buffers.
        self._shown = [self._geometry(p) for p in primitives if len(p.colours)]
        for i, (geometry, material) in enumerate(self._shown):
            scene.add_geometry(f"p{i}", geometry, material)
        intr = camera.intrinsics
        # Filament puts pixel centres at half-integers; OpenCV at integers: shift by half a pixel.
        K = np.array([[intr.fx, 0, intr.cx + 0.5], [0, intr.fy, intr.cy + 0.5], [0, 0, 1.0]])
        self._renderer.setup_camera(K, np.asarray(camera.T_cv_from_world, np.float64), *self.image_size)
        return np.asarray(self._renderer.render_to_image()).copy()


def _serve(conn, image_size: tuple[int, int]) -> None:
    """The render worker: answers (primitives, camera, background) with ("ok", image) until None."""
    os.dup2(2, 1)  # Filament logs on stdout; the parent's stdout carries data
    try:
        offscreen = _Offscreen(image_size)
        conn.send(("ok", None))
        while (job := conn.recv()) is not None:
            conn.send(("ok", offscreen.render(*job)))
    except Exception as e:  # reported to the parent, which raises it
        conn.send(("error", f"{type(e).__name__}: {e}"))
    finally:
        conn.close()
        os._exit(0)  # skip Filament's teardown, which can hang


class Renderer:
    """Draws lists of primitives into pictures of one image size (width, height).

    Open3D's OffscreenRenderer runs in a worker process: Filament on Mesa's llvmpipe now and then
    deadlocks inside a frame (google/filament#9062), so a frame that takes longer than `timeout_s`
    restarts the worker and is drawn again (at most `retries` times).
    """

    def __init__(self, image_size: tuple[int, int] = DEFAULT_SIZE, timeout_s: float = 60.0,
                 retries: int = 3):
        check_renderer()
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.timeout_s, self.retries = float(timeout_s), int(retries)
        self._proc = None
        for attempt in range(self.retries + 1):
            try:
                self._start()
                break
            except (TimeoutError, EOFError, OSError) as e:
                self._stop()
                if attempt == self.retries:
                    raise RendererUnavailable(f"no headless renderer: Open3D's OffscreenRenderer did not "
                                              f"start ({type(e).__name__})") from None

    def _start(self) -> None:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, self.image_size), daemon=True)
        self._proc.start()
        child.close()
        self._answer(3 * self.timeout_s)  # start-up and warm-up

    def _answer(self, timeout_s: float):
        if not self._conn.poll(timeout_s):
            raise TimeoutError(f"no answer from the render worker in {timeout_s:.0f} s")
        kind, value = self._conn.recv()
        if kind == "error":
            raise RendererUnavailable(f"the render worker failed: {value}")
        return value

    def _stop(self) -> None:
        if self._proc is not None:
            self._proc.kill()
            self._proc.join(5)
            self._conn.close()
            self._proc = None

    def close(self) -> None:
        """Stop the worker process."""
        self._stop()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def render(self, primitives: list[Primitive], camera: RenderCamera,
               background=BACKGROUND) -> np.ndarray:
        """Draw the primitives seen by `camera`; returns the picture (height, width, 3) uint8 RGB."""
        if tuple(camera.image_size) != self.image_size:
            raise ValueError(f"camera image size {camera.image_size} differs from the renderer's "
                             f"{self.image_size}")
        if self._proc is None:
            raise ValueError("the renderer is closed")
        job = (list(primitives), camera, tuple(float(v) for v in background))
        attempt = 0
        while True:
            try:
                self._conn.send(job)
                return self._answer(self.timeout_s)
            except (TimeoutError, EOFError, OSError) as e:
                attempt += 1
                if attempt > self.retries:
                    raise RendererUnavailable(f"the renderer stalled {attempt} times ({e})") from None
                log.warning("render worker stalled (%s); restarting it", e)
                self._stop()
                self._start()

    def displayed_colours(self, colours, background=BACKGROUND) -> np.ndarray:
        """How colours (N, 3) in [0, 1] come out of the renderer (tone mapping) as (N, 3) uint8."""
        colours = check_shape(colours, (None, 3), "colours")
        n = len(colours)
        w, h = self.image_size
        camera = RenderCamera(pinhole((w, h), 60.0), np.eye(4))
        # Large discs side by side, 1 m in front of the camera; read each disc's centre pixel.
        cell = 2 * np.tan(np.radians(30.0)) * w / h / n
        centers = np.column_stack([(np.arange(n) - (n - 1) / 2) * cell, np.zeros(n), np.ones(n)])
        image = self.render([Spheres(centers, 0.3 * cell, colours)], camera, background)
        uv = np.rint(camera.project(centers)).astype(int)
        return image[uv[:, 1], uv[:, 0]]


__all__ = ["VIEWS", "SENSOR_COLOURS", "FUSED_COLOUR", "RenderCamera", "RendererUnavailable", "Renderer",
           "pinhole", "look_at_camera", "camera_preset", "framing", "estimate_up", "Spheres", "Sticks",
           "Lines", "Cloud", "dim", "skeleton_primitives", "axes_primitives", "grid_primitives",
           "frustum_primitives", "cloud_primitive", "primitive_points", "label_colours", "colour_mixing",
           "check_renderer"]
