"""The viser layer of the web view: copies `kcapture.view.state` data into a viser scene.

`StudioScene` draws the static part once (floor grid, world axes, each sensor's frustum with its
name) and then `show(FrameScene)` updates the skeletons, trails and the frame label in one atomic
batch, creating, updating or removing scene nodes so that the page holds exactly the frame's
skeletons. Node names are those listed in `kcapture.view.state`.
"""

from __future__ import annotations

import logging
from typing import Final

import numpy as np

from kcapture.formats.camera import Intrinsics
from kcapture.formats.rig import Rig
from kcapture.render.scene import sensor_colour
from kcapture.transforms import T_sensor_from_cv, check_transform
from kcapture.view.state import FrameScene, SkeletonNode, rgb8

log = logging.getLogger(__name__)

FUSED_JOINT_SIZE_M: Final = 0.045
SENSOR_JOINT_SIZE_M: Final = 0.028
FUSED_BONE_M: Final = 0.014
SENSOR_BONE_M: Final = 0.007
TRAIL_M: Final = 0.006
TRAIL_COLOUR: Final = (0.85, 0.10, 0.10)
FRUSTUM_SCALE_M: Final = 0.35
GRID_SIZE_M: Final = 8.0
FRAME_LABEL_ABOVE_M: Final = 0.5  # the frame caption floats this far above the world origin


def wxyz_position(T_world_from_frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """viser's pose of a frame: unit quaternion (w, x, y, z) (4,) and position (3,) of a 4x4 transform."""
    from scipy.spatial.transform import Rotation

    T = check_transform(T_world_from_frame)
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    return np.array([w, x, y, z]), T[:3, 3].copy()


def rotation_from_y_to(up: np.ndarray) -> np.ndarray:
    """(4, 4) a rotation taking +Y to `up` (3,), the smallest one."""
    from scipy.spatial.transform import Rotation

    up = np.asarray(up, float) / np.linalg.norm(up)
    T = np.eye(4)
    if np.dot(up, [0.0, 1.0, 0.0]) < 1 - 1e-12:
        rot, _ = Rotation.align_vectors([up], [[0.0, 1.0, 0.0]])
        T[:3, :3] = rot.as_matrix()
    return T


def sensor_pose_cv(T_world_from_sensor: np.ndarray) -> np.ndarray:
    """The pose viser wants for a sensor's camera: OpenCV axes (viser's frusta look along +Z with
    +Y down), so T_world_from_cv = T_world_from_sensor @ T_sensor_from_cv."""
    return check_transform(T_world_from_sensor) @ T_sensor_from_cv


def add_frustum(server, name: str, intrinsics: Intrinsics, T_world_from_sensor: np.ndarray, colour,
                label: str | None = None, scale: float = FRUSTUM_SCALE_M):
    """A sensor's frustum (vertical field of view and aspect from its intrinsics) with its name."""
    w, h = intrinsics.image_size
    fov = 2.0 * np.arctan2(h / 2.0, intrinsics.fy)
    wxyz, position = wxyz_position(sensor_pose_cv(T_world_from_sensor))
    handle = server.scene.add_camera_frustum(name, fov=float(fov), aspect=w / h, scale=scale,
                                             color=tuple(int(c) for c in rgb8(colour)), thickness=0.01,
                                             wxyz=wxyz, position=position)
    if label:
        server.scene.add_label(f"{name}/label", label, position=(0.0, 0.0, 0.0))
    return handle


class StudioScene:
    """The world of one rig in a viser server: floor grid, world axes, sensors, skeletons (rig None:
    no sensors).

    up (3,): the world's vertical (the main sensor's +Y by default, `render.estimate_up` of the
    skeletons otherwise); floor_height_m: where the grid lies along `up`.
    """

    def __init__(self, server, rig: Rig | None, intrinsics: dict[str, Intrinsics], up=(0.0, 1.0, 0.0),
                 floor_height_m: float = 0.0):
        self.server, self.rig = server, rig
        self.up = np.asarray(up, float) / np.linalg.norm(up)
        self._skeletons: dict[str, tuple] = {}  # node name -> (joints handle, bones handle, label handle)
        self._trails: dict[str, object] = {}
        server.scene.set_up_direction(tuple(self.up))
        server.scene.world_axes.visible = True
        self.grid = server.scene.add_grid("/floor", width=GRID_SIZE_M, height=GRID_SIZE_M, plane="xz",
                                          cell_size=0.5, section_size=1.0)
        self.set_floor(floor_height_m)
        self.frusta = {}
        for i, (name, calib) in enumerate(rig.sensors.items() if rig is not None else ()):
            intr = intrinsics.get(name) or Intrinsics.kinect_default(name)
            self.frusta[name] = add_frustum(server, f"/sensors/{name}/frustum", intr,
                                            calib.T_world_from_sensor, sensor_colour(i), label=name)
        # The frame's caption as a scene node, updated in the same batch as the skeletons (so a page
        # can tell which frame its scene holds); hidden, the panels show the caption.
        self.frame_label = server.scene.add_label("/frame", "waiting for the first fused frame",
                                                  position=tuple(FRAME_LABEL_ABOVE_M * self.up),
                                                  visible=False)

    def set_floor(self, height_m: float) -> None:
        """Put the grid in the plane normal to `up` at `height_m` along it."""
        wxyz, _ = wxyz_position(rotation_from_y_to(self.up))
        self.grid.wxyz = wxyz
        self.grid.position = tuple(float(height_m) * self.up)

    def show(self, scene: FrameScene) -> None:
        """Make the page's skeletons, trails and frame label those of `scene` (one atomic batch)."""
        with self.server.atomic():
            keep = set()
            for node in scene.fused:
                self._skeleton(node, FUSED_JOINT_SIZE_M, FUSED_BONE_M)
                keep.add(node.name)
            for node in scene.sensors:
                self._skeleton(node, SENSOR_JOINT_SIZE_M, SENSOR_BONE_M)
                keep.add(node.name)
            for name in set(self._skeletons) - keep:
                for handle in self._skeletons.pop(name):
                    if handle is not None:
                        handle.remove()
            trails = {f"/fused/{body_id}/trail": segs for body_id, segs in scene.trails.items() if len(segs)}
            for name, segs in trails.items():
                self._lines(self._trails, name, segs, np.broadcast_to(rgb8(TRAIL_COLOUR), segs.shape),
                            TRAIL_M)
            for name in set(self._trails) - set(trails):
                self._trails.pop(name).remove()
            self.frame_label.text = scene.caption

    def _lines(self, store: dict, name: str, segs: np.ndarray, colours: np.ndarray, thickness: float):
        segs = np.ascontiguousarray(segs, np.float32)
        colours = np.ascontiguousarray(colours, np.uint8)
        handle = store.get(name)
        if handle is None:
            store[name] = self.server.scene.add_line_segments(name, segs, colours, thickness=thickness)
        else:
            handle.points, handle.colors = segs, colours
        return store[name]

    def _skeleton(self, node: SkeletonNode, joint_size: float, bone_m: float) -> None:
        points = np.ascontiguousarray(node.joints, np.float32)
        old = self._skeletons.get(node.name)
        if old is None:
            joints = self.server.scene.add_point_cloud(f"{node.name}/joints", points, node.colours,
                                                       point_size=joint_size, point_shape="circle",
                                                       precision="float32")
            bones = self.server.scene.add_line_segments(f"{node.name}/bones", node.bones.astype(np.float32),
                                                        node.bone_colours, thickness=bone_m)
            label = (self.server.scene.add_label(f"{node.name}/label", node.label,
                                                 position=node.label_position)
                     if node.label else None)
            self._skeletons[node.name] = (joints, bones, label)
            return
        joints, bones, label = old
        joints.points, joints.colors = points, node.colours
        bones.points, bones.colors = node.bones.astype(np.float32), node.bone_colours
        if label is not None:
            label.position = tuple(node.label_position)


__all__ = ["StudioScene", "add_frustum", "wxyz_position", "sensor_pose_cv", "rotation_from_y_to"]
