"""`kcapture render clouds|skeleton|sequence`: headless pictures of a calibration and of a take."""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 1280x720, got {text!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"image size {w}x{h} is outside 16 to 8192 pixels")
    return w, h


def _common(p: argparse.ArgumentParser, default_view: str) -> None:
    p.add_argument("--view", choices=("front", "top", "iso"), default=default_view,
                   help=f"camera preset (default {default_view})")
    p.add_argument("--size", type=_size, default=(1280, 720), help="WIDTHxHEIGHT (default 1280x720)")


def _skeleton_inputs(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fused", type=Path, required=True, help="fused JSON lines file")
    p.add_argument("--session", type=Path, help="session folder with <sensor>/<take>.kcrec recordings")
    p.add_argument("--rig", type=Path, help="rig.yaml mapping the recordings to the world frame")
    p.add_argument("--take", default="take", help="recording name (default take)")


def register(sub) -> None:
    p = sub.add_parser("render", help="headless pictures of depth clouds and skeletons",
                       description="Draw the calibration (depth clouds) or a take (skeletons) with "
                                   "Open3D's offscreen renderer, no display needed.")
    kinds = p.add_subparsers(dest="render_kind", metavar="KIND", required=True)

    c = kinds.add_parser("clouds", help="the sensors' depth clouds in the world frame",
                         description="Each sensor's extrinsics/depth.png mapped by the rig, one colour "
                                     "per sensor, with the sensors' frusta and the world axes; "
                                     "--before adds a second rig's picture beside it.")
    c.add_argument("--session", type=Path, required=True)
    c.add_argument("--rig", type=Path, required=True, help="the rig to show (after)")
    c.add_argument("--before", type=Path, help="a rig to compare with, drawn on the left")
    c.add_argument("--out", type=Path, required=True, help="PNG file")
    c.add_argument("--stride", type=int, default=2, help="use every n-th depth pixel (default 2)")
    _common(c, "iso")
    c.set_defaults(func=run_clouds)

    s = kinds.add_parser("skeleton", help="one fused frame with the sensors' skeletons",
                         description="The fused skeleton (dark, bones as lines, joints as spheres) and, "
                                     "with --session and --rig, each sensor's own skeleton nearest in "
                                     "time (one colour each, Inferred joints dimmer), on a floor grid "
                                     "with the world axes.")
    _skeleton_inputs(s)
    s.add_argument("--frame", type=int, required=True, help="the fused frame number")
    s.add_argument("--out", type=Path, required=True, help="PNG file")
    _common(s, "iso")
    s.set_defaults(func=run_skeleton)

    q = kinds.add_parser("sequence", help="a picture every k fused frames and a video",
                         description="Like `render skeleton` for every k-th fused frame, with a fixed "
                                     "camera; writes frame_NNNNNN.png and take.mp4 (or take.avi) "
                                     "when OpenCV has a video codec.")
    _skeleton_inputs(q)
    q.add_argument("--out", type=Path, required=True, help="output folder")
    q.add_argument("--every", type=int, default=5, help="render every k-th frame (default 5)")
    q.add_argument("--no-video", action="store_true", help="write the pictures only")
    _common(q, "iso")
    q.set_defaults(func=run_sequence)


# ---------------------------------------------------------------------------------------------------
# Inputs


@dataclass(frozen=True, eq=False)
class SensorTrack:
    """One sensor's recorded bodies in the world frame: t (N,) world seconds, sorted; per frame
    joints (B, 25, 3) world metres and states (B, 25)."""

    name: str
    index: int  # the sensor's position in the rig, which picks its colour
    t: object
    joints: list
    states: list


def load_tracks(session_dir: Path, rig, take: str) -> list[SensorTrack]:
    """The rig's sensors' recordings of `take`, mapped to world time and frame (missing ones skipped)."""
    import numpy as np

    from kcapture.formats.protocol import Kind
    from kcapture.formats.recording import decode_recording
    from kcapture.formats.session import read_session
    from kcapture.transforms import apply

    session = read_session(session_dir)
    tracks = []
    for index, (name, calib) in enumerate(rig.sensors.items()):
        path = session.recording(name, take)
        if not path.is_file():
            log.warning("%s: no recording %s; its skeletons are not drawn", name, path)
            continue
        t, joints, states = [], [], []
        for frame in decode_recording(path)[0]:
            if frame.kind != Kind.BODY_FRAME:
                continue
            t.append(frame.timestamp_s + calib.time_offset)
            joints.append(apply(calib.T_world_from_sensor, frame.positions))
            states.append(frame.states)
        order = np.argsort(t, kind="stable")
        tracks.append(SensorTrack(name, index, np.asarray(t)[order], [joints[i] for i in order],
                                  [states[i] for i in order]))
    return tracks


def bodies_at(track: SensorTrack, t: float, max_dt: float = 0.1):
    """The track's bodies in its frame nearest to world time t: joints (B, 25, 3), states (B, 25);
    none when no frame lies within max_dt seconds."""
    import numpy as np

    if len(track.t) == 0:
        return np.zeros((0, 25, 3)), np.zeros((0, 25), np.uint8)
    i = int(np.argmin(np.abs(track.t - t)))
    if abs(track.t[i] - t) > max_dt:
        return np.zeros((0, 25, 3)), np.zeros((0, 25), np.uint8)
    return track.joints[i], track.states[i]


def _load_skeleton_inputs(args):
    from kcapture.formats.fused import read_fused
    from kcapture.formats.rig import read_rig

    frames = list(read_fused(args.fused))
    if not frames:
        raise ValueError(f"{args.fused}: no fused frames")
    if (args.session is None) != (args.rig is None):
        raise ValueError("--session and --rig go together (the rig maps the recordings to the world)")
    rig = read_rig(args.rig) if args.rig else None
    tracks = load_tracks(args.session, rig, args.take) if rig else []
    return frames, rig, tracks


def write_png(path: Path, image_rgb) -> None:
    """Write an RGB picture (h, w, 3) uint8 as PNG, atomically."""
    import cv2

    from kcapture.formats.fileio import atomic_write_bytes

    ok, data = cv2.imencode(".png", image_rgb[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise ValueError(f"{path}: OpenCV could not encode the picture")
    atomic_write_bytes(path, data.tobytes())


def _caption(image, lines: list[tuple[str, tuple]], origin=(12, 28)) -> None:
    """Write text lines (text, rgb in [0, 1]) into an RGB picture, top left."""
    import cv2

    scale = max(0.45, image.shape[0] / 1100)
    x, y = origin
    for text, colour in lines:
        rgb = tuple(int(255 * c) for c in colour)
        cv2.putText(image, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, rgb, 1 + int(scale > 0.8),
                    cv2.LINE_AA)
        y += int(34 * scale + 6)


# ---------------------------------------------------------------------------------------------------
# Skeletons


class SkeletonScene:
    """Builds the skeleton pictures of one take with a camera fixed over the whole take."""

    def __init__(self, frames, rig, tracks, view: str, size: tuple[int, int], rig_intrinsics=None,
                 focus=None):
        import numpy as np

        from kcapture import render
        from kcapture.formats.fused import to_arrays

        self.rig, self.tracks = rig, tracks
        _, fused, _ = to_arrays(frames)
        for fr in frames:  # every body of a several-person take counts for the framing
            fused = np.concatenate([fused] + [b.joints[None] for b in fr.bodies[1:]])
        self.up = render.estimate_up(fused)
        feet = fused[:, [14, 15, 18, 19]] @ self.up
        # framed on the `focus` frame when given (one picture), else on the whole take (a sequence)
        shown = fused if focus is None else np.array([b.joints for b in focus.bodies]).reshape(-1, 3)
        center, radius = render.framing(shown, min_radius=1.1)
        floor = float(np.nanmin(feet)) if np.isfinite(feet).any() else float(center @ self.up) - 0.9
        self.floor_center = center + (floor - center @ self.up) * self.up
        self.camera = render.camera_preset(view, center, radius, size, up=self.up)
        self.static = (render.grid_primitives(self.floor_center, self.up, size_m=6.0)
                       + render.axes_primitives(0.4))
        if rig is not None:
            for i, calib in enumerate(rig.sensors.values()):
                intr = (rig_intrinsics or {}).get(calib.name)
                if intr is not None:
                    self.static += render.frustum_primitives(
                        calib.T_world_from_sensor, intr, render.SENSOR_COLOURS[i % 8], depth_m=0.25)

    def primitives(self, frame) -> list:
        from kcapture import render

        out = list(self.static)
        for track in self.tracks:
            joints, states = bodies_at(track, frame.t)
            colour = render.SENSOR_COLOURS[track.index % len(render.SENSOR_COLOURS)]
            for b in range(len(joints)):
                out += render.skeleton_primitives(joints[b], states[b], colour, joint_radius=0.018,
                                                  bone_width_px=2.5)
        for body in frame.bodies:
            out += render.skeleton_primitives(body.joints, body.state, render.FUSED_COLOUR,
                                              joint_radius=0.032, bone_width_px=5.0)
        return out

    def legend(self, frame) -> list[tuple[str, tuple]]:
        from kcapture import render

        lines = [(f"frame {frame.frame}  t {frame.t:.3f} s  {len(frame.bodies)} fused", render.FUSED_COLOUR)]
        lines += [(f"{t.name}", render.SENSOR_COLOURS[t.index % len(render.SENSOR_COLOURS)])
                  for t in self.tracks]
        return lines


def _intrinsics_of(rig) -> dict:
    """Each sensor's intrinsics from the file rig.yaml names, or the Kinect default (for drawing)."""
    from kcapture.formats.camera import Intrinsics

    found = rig.intrinsics_found() if rig else {}
    for name in (rig.sensors if rig else ()):
        if name not in found:
            log.info("%s: no intrinsics file next to the rig; drawing with the Kinect v2 default", name)
            found[name] = Intrinsics.kinect_default(name)
    return found


def run_skeleton(args: argparse.Namespace) -> int:
    import time

    from kcapture.render import Renderer

    frames, rig, tracks = _load_skeleton_inputs(args)
    chosen = [fr for fr in frames if fr.frame == args.frame]
    if not chosen:
        raise ValueError(f"{args.fused}: no fused frame {args.frame} "
                         f"(frames {frames[0].frame} to {frames[-1].frame})")
    scene = SkeletonScene(frames, rig, tracks, args.view, args.size, _intrinsics_of(rig),
                          focus=chosen[0])
    start = time.perf_counter()
    with Renderer(args.size) as renderer:
        image = renderer.render(scene.primitives(chosen[0]), scene.camera)
    _caption(image, scene.legend(chosen[0]))
    write_png(args.out, image)
    print(f"{args.out}: {args.size[0]}x{args.size[1]}, frame {args.frame}, "
          f"{len(chosen[0].bodies)} fused bodies, {len(tracks)} sensor views, "
          f"{time.perf_counter() - start:.2f} s")
    return 0


def _video_writer(out_dir: Path, fps: float, size: tuple[int, int]):
    """An opened cv2.VideoWriter (mp4v, else MJPG) and its path, or (None, None) without a codec."""
    import cv2

    for name, fourcc in (("take.mp4", "mp4v"), ("take.avi", "MJPG")):
        writer = cv2.VideoWriter(str(out_dir / name), cv2.VideoWriter_fourcc(*fourcc), fps, size)
        if writer.isOpened():
            return writer, out_dir / name
        writer.release()
        (out_dir / name).unlink(missing_ok=True)
    return None, None


def run_sequence(args: argparse.Namespace) -> int:
    import time

    import numpy as np

    from kcapture.render import Renderer

    if args.every < 1:
        raise ValueError(f"--every: expected a positive number of frames, got {args.every}")
    frames, rig, tracks = _load_skeleton_inputs(args)
    scene = SkeletonScene(frames, rig, tracks, args.view, args.size, _intrinsics_of(rig))
    chosen = frames[::args.every]
    dt = np.diff([fr.t for fr in frames])
    fps = 1.0 / float(np.median(dt)) / args.every if len(dt) and np.median(dt) > 0 else 30.0 / args.every
    args.out.mkdir(parents=True, exist_ok=True)
    writer, video = (None, None) if args.no_video else _video_writer(args.out, fps, args.size)
    start = time.perf_counter()
    try:
        with Renderer(args.size) as renderer:
            for n, fr in enumerate(chosen):
                image = renderer.render(scene.primitives(fr), scene.camera)
                _caption(image, scene.legend(fr))
                write_png(args.out / f"frame_{fr.frame:06d}.png", image)
                if writer is not None:
                    writer.write(np.ascontiguousarray(image[:, :, ::-1]))
                if n % 10 == 0:
                    print(f"rendered {n + 1}/{len(chosen)}", file=sys.stderr)
    finally:
        if writer is not None:
            writer.release()
    elapsed = time.perf_counter() - start
    if args.no_video:
        note = "no video (--no-video)"
    elif video is None:
        note = "no video: this OpenCV build has no mp4v or MJPG encoder"
    else:
        note = f"video {video} at {fps:.1f} fps"
    print(f"{args.out}: {len(chosen)} pictures of {args.size[0]}x{args.size[1]} "
          f"({elapsed / max(1, len(chosen)):.2f} s each); {note}")
    return 0


# ---------------------------------------------------------------------------------------------------
# Clouds


def sensor_clouds(session_dir: Path, rig, intrinsics: dict, stride: int = 2) -> dict:
    """Each sensor's extrinsics/depth.png as points (N, 3) in the world frame of `rig`."""
    import cv2
    import numpy as np

    from kcapture.formats.camera import depth_to_points
    from kcapture.formats.session import read_session
    from kcapture.transforms import T_sensor_from_cv, apply

    if stride < 1:
        raise ValueError(f"--stride: expected a positive integer, got {stride}")
    session = read_session(session_dir)
    clouds = {}
    for name, calib in rig.sensors.items():
        path = session.extrinsics_dir(name) / "depth.png"
        depth_mm = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if depth_mm is None:
            log.warning("%s: no depth picture %s; its cloud is not drawn", name, path)
            continue
        intr = intrinsics[name]
        if depth_mm.ndim != 2 or (depth_mm.shape[1], depth_mm.shape[0]) != intr.image_size:
            raise ValueError(f"{path}: expected a {intr.image_size[0]}x{intr.image_size[1]} depth picture, "
                             f"got shape {depth_mm.shape}")
        points_cv = depth_to_points(intr, depth_mm.astype(float) / 1000.0)[::stride, ::stride]
        points = points_cv.reshape(-1, 3)
        clouds[name] = apply(calib.T_world_from_sensor @ T_sensor_from_cv,
                             points[np.isfinite(points).all(axis=1)])
    return clouds


def cloud_primitives(rig, clouds: dict, intrinsics: dict) -> list:
    """Clouds (one colour per sensor, in rig order), the sensors' frusta and the world axes."""
    from kcapture import render

    out = render.axes_primitives(0.5, 0.015)
    for i, (name, calib) in enumerate(rig.sensors.items()):
        colour = render.SENSOR_COLOURS[i % len(render.SENSOR_COLOURS)]
        if name in clouds:
            out.append(render.cloud_primitive(clouds[name], colour, 3.0))
        out += render.frustum_primitives(calib.T_world_from_sensor, intrinsics[name], colour, 0.4, 2.5)
    return out


def colour_mixing_of(renderer, rig, clouds: dict, center, radius: float) -> float:
    """How much the sensors' colours mix, seen from above with the clouds alone (points of 4 px):
    a shared surface interleaves the colours of sensors that agree (`render.colour_mixing`)."""
    from kcapture import render

    names = list(rig.sensors)
    colours = [render.SENSOR_COLOURS[i % len(render.SENSOR_COLOURS)] for i in range(len(names))]
    camera = render.camera_preset("top", center, radius, renderer.image_size)
    image = renderer.render([render.cloud_primitive(clouds[n], colours[i], 4.0)
                             for i, n in enumerate(names) if n in clouds], camera)
    labels = render.label_colours(image, renderer.displayed_colours(colours))
    return render.colour_mixing(labels, len(names), radius_px=2)


def run_clouds(args: argparse.Namespace) -> int:
    import time

    import numpy as np

    from kcapture import render
    from kcapture.formats.rig import read_rig

    rigs = [("after", args.rig)] + ([("before", args.before)] if args.before else [])
    panels = []
    start = time.perf_counter()
    renderer = None
    try:
        for label, path in rigs:
            rig = read_rig(path)
            intrinsics = _intrinsics_of(rig)
            clouds = sensor_clouds(args.session, rig, intrinsics, args.stride)
            if not clouds:
                raise ValueError(f"{args.session}: no sensor of {path.name} has an extrinsics/depth.png")
            if renderer is None:  # one camera for both pictures, framed on the "after" clouds
                center, radius = render.framing(np.concatenate(list(clouds.values())), 1.5, 1.0)
                camera = render.camera_preset(args.view, center, radius, args.size)
                renderer = render.Renderer(args.size)
            image = renderer.render(cloud_primitives(rig, clouds, intrinsics), camera)
            mixing = colour_mixing_of(renderer, rig, clouds, center, radius)
            _caption(image, [(f"{label}: {path.name}  colour mixing {mixing:.2f}", render.FUSED_COLOUR)]
                     + [(name, render.SENSOR_COLOURS[i % 8]) for i, name in enumerate(rig.sensors)])
            panels.append((label, image, mixing, sum(len(c) for c in clouds.values())))
    finally:
        if renderer is not None:
            renderer.close()
    images = [p[1] for p in reversed(panels)]  # before on the left
    if len(images) == 2:
        images = [images[0], np.full((images[0].shape[0], 6, 3), 255, np.uint8), images[1]]
    write_png(args.out, np.concatenate(images, axis=1))
    report = ", ".join(f"{label} colour mixing {mixing:.3f}" for label, _, mixing, _ in reversed(panels))
    print(f"{args.out}: {panels[0][3]} points of {len(clouds)} sensors; {report}; "
          f"{time.perf_counter() - start:.2f} s")
    return 0
