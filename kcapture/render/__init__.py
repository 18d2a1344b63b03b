"""Headless pictures of clouds, skeletons, axes and sensor frusta, through Open3D's OffscreenRenderer.

Camera model (so that pixels are predictable): a `RenderCamera` is a distortion-free pinhole in
OpenCV's convention (X right, Y down, Z forward; pixel (u, v) has its centre at integer u, v) and
`T_cv_from_world`. A scene is a list of plain primitives (`Spheres`, `Lines`, `Sticks`, `Cloud`) in the
world frame, built by pure functions; only `Renderer` touches Open3D. Filament runs on Vulkan; on a
machine without a GPU that is Mesa's llvmpipe from the Debian package mesa-vulkan-drivers.

Modules: `scene` (cameras, primitives, reading pictures back; pure numpy), `offscreen` (the render
worker process's Open3D drawing), `renderer` (`Renderer`, which runs and restarts that worker, and
`check_renderer`), `tracks` (a take's recorded sensor bodies in the world frame), `skeletons` (the
pictures of a take: `SkeletonScene`), `clouds` (the sensors' depth clouds of a calibration and how
much their colours mix).
"""

from kcapture.render.renderer import Renderer, RendererUnavailable, check_renderer
from kcapture.render.scene import (
    AXIS_COLOURS,
    BACKGROUND,
    FUSED_COLOUR,
    SENSOR_COLOURS,
    VIEWS,
    Cloud,
    Lines,
    RenderCamera,
    Spheres,
    Sticks,
    axes_primitives,
    camera_preset,
    cloud_primitive,
    colour_mixing,
    dim,
    estimate_up,
    framing,
    frustum_primitives,
    grid_primitives,
    label_colours,
    look_at_camera,
    pinhole,
    primitive_points,
    sensor_colour,
    skeleton_primitives,
)

__all__ = ["VIEWS", "SENSOR_COLOURS", "FUSED_COLOUR", "AXIS_COLOURS", "BACKGROUND", "RenderCamera",
           "RendererUnavailable", "Renderer", "pinhole", "look_at_camera", "camera_preset", "framing",
           "estimate_up", "Spheres", "Sticks", "Lines", "Cloud", "dim", "skeleton_primitives",
           "axes_primitives", "grid_primitives", "frustum_primitives", "cloud_primitive",
           "primitive_points", "label_colours", "colour_mixing", "check_renderer", "sensor_colour"]
