"""The calibration as pictures: each sensor's depth picture as a cloud in the world frame of a rig,
one colour per sensor, and how much those colours mix seen from above (`kcapture render clouds`,
the session replay of `kcapture view`)."""

from __future__ import annotations

import logging
import os

import numpy as np

from kcapture.formats.camera import Intrinsics, depth_to_points
from kcapture.formats.images import depth_mm_to_m, read_depth_png
from kcapture.formats.rig import Rig
from kcapture.formats.session import read_session
from kcapture.render.scene import (
    axes_primitives,
    camera_preset,
    cloud_primitive,
    colour_mixing,
    frustum_primitives,
    label_colours,
    sensor_colour,
)
from kcapture.transforms import T_sensor_from_cv, apply

log = logging.getLogger(__name__)


def sensor_points(session_dir: str | os.PathLike, rig: Rig, intrinsics: dict[str, Intrinsics],
                  stride: int = 2) -> dict[str, np.ndarray]:
    """Each sensor's extrinsics/depth.png as points (N, 3) in its own frame (Kinect camera space),
    every `stride`-th pixel in both directions; sensors without a depth picture are left out with a
    warning. Raises FormatError naming a depth picture of the wrong kind or size."""
    if stride < 1:
        raise ValueError(f"--stride: expected a positive integer, got {stride}")
    session = read_session(session_dir)
    points = {}
    for name in rig.sensors:
        path = session.extrinsics_dir(name) / "depth.png"
        if not path.is_file():
            log.warning("%s: no depth picture %s; its cloud is not drawn", name, path)
            continue
        intr = intrinsics[name]
        depth_m = depth_mm_to_m(read_depth_png(path, intr.image_size))
        p = depth_to_points(intr, depth_m)[::stride, ::stride].reshape(-1, 3)
        points[name] = apply(T_sensor_from_cv, p[np.isfinite(p).all(axis=1)])
    return points


def sensor_clouds(session_dir: str | os.PathLike, rig: Rig, intrinsics: dict[str, Intrinsics],
                  stride: int = 2) -> dict[str, np.ndarray]:
    """Each sensor's extrinsics/depth.png as points (N, 3) in the world frame of `rig`."""
    return {name: apply(rig.sensors[name].T_world_from_sensor, p)
            for name, p in sensor_points(session_dir, rig, intrinsics, stride).items()}


def cloud_primitives(rig: Rig, clouds: dict[str, np.ndarray], intrinsics: dict[str, Intrinsics]) -> list:
    """Clouds (one colour per sensor, in rig order), the sensors' frusta and the world axes."""
    out = axes_primitives(0.5, 0.015)
    for i, (name, calib) in enumerate(rig.sensors.items()):
        if name in clouds:
            out.append(cloud_primitive(clouds[name], sensor_colour(i), 3.0))
        out += frustum_primitives(calib.T_world_from_sensor, intrinsics[name], sensor_colour(i), 0.4, 2.5)
    return out


def colour_mixing_of(renderer, rig: Rig, clouds: dict[str, np.ndarray], center, radius: float) -> float:
    """How much the sensors' colours mix, seen from above with the clouds alone (points of 4 px):
    a shared surface interleaves the colours of sensors that agree (`colour_mixing`).

    renderer: a `kcapture.render.Renderer`; center (3,) and radius (m) frame the top view.
    """
    names = list(rig.sensors)
    colours = [sensor_colour(i) for i in range(len(names))]
    camera = camera_preset("top", center, radius, renderer.image_size)
    image = renderer.render([cloud_primitive(clouds[n], colours[i], 4.0)
                             for i, n in enumerate(names) if n in clouds], camera)
    labels = label_colours(image, renderer.displayed_colours(colours))
    return colour_mixing(labels, len(names), radius_px=2)


__all__ = ["sensor_points", "sensor_clouds", "cloud_primitives", "colour_mixing_of"]
