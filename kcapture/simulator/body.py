"""Body geometry driven by the joints: capsules, a triangle mesh of them, and per-joint occlusion.

A body is CAPSULES: segments between two joints with a radius (metres, for a 1.75 m person, scaled by
height). Occlusion of a joint seen from a sensor: the sight line from the sensor to the joint (stopped
OCCLUSION_MARGIN_M short of it) passes through a capsule that does not contain the joint. The
analytic test (`occluded_joints`) is what the simulator uses; `body_mesh` with Open3D's
RaycastingScene (`occluded_joints_raycast`) is the same test on triangles, kept as its cross-check.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from kcapture.skeleton import Joint as J

REFERENCE_HEIGHT_M: Final = 1.75
OCCLUSION_MARGIN_M: Final = 0.02
# (joint a, joint b, radius m) of a 1.75 m person.
CAPSULES: Final = (
    (J.SpineBase, J.SpineMid, 0.13), (J.SpineMid, J.SpineShoulder, 0.14),
    (J.HipLeft, J.HipRight, 0.09), (J.ShoulderLeft, J.ShoulderRight, 0.06),
    (J.SpineShoulder, J.Neck, 0.06), (J.Neck, J.Head, 0.095),
    (J.ShoulderLeft, J.ElbowLeft, 0.05), (J.ElbowLeft, J.WristLeft, 0.04),
    (J.WristLeft, J.HandTipLeft, 0.035),
    (J.ShoulderRight, J.ElbowRight, 0.05), (J.ElbowRight, J.WristRight, 0.04),
    (J.WristRight, J.HandTipRight, 0.035),
    (J.HipLeft, J.KneeLeft, 0.075), (J.KneeLeft, J.AnkleLeft, 0.055), (J.AnkleLeft, J.FootLeft, 0.045),
    (J.HipRight, J.KneeRight, 0.075), (J.KneeRight, J.AnkleRight, 0.055),
    (J.AnkleRight, J.FootRight, 0.045),
)
_CAP_A: Final = np.array([c[0] for c in CAPSULES])
_CAP_B: Final = np.array([c[1] for c in CAPSULES])
_CAP_R: Final = np.array([c[2] for c in CAPSULES])


def capsules(joints: np.ndarray, heights) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Capsules of bodies `joints` (..., P, 25, 3) with `heights` (P,) m.

    Returns (a (..., P*C, 3), b (..., P*C, 3), radius (P*C,)) with C = len(CAPSULES).
    """
    heights = np.asarray(heights, dtype=np.float64)
    a = joints[..., _CAP_A, :]
    b = joints[..., _CAP_B, :]
    lead = joints.shape[:-3]
    radius = (heights[:, None] / REFERENCE_HEIGHT_M * _CAP_R[None, :]).reshape(-1)
    return a.reshape(lead + (-1, 3)), b.reshape(lead + (-1, 3)), radius


def _segment_distance(p0, p1, q0, q1) -> np.ndarray:
    """Closest distance between segments p0-p1 and q0-q1 (broadcast (..., 3) -> (...))."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.einsum("...i,...i->...", d1, d1)
    e = np.einsum("...i,...i->...", d2, d2)
    f = np.einsum("...i,...i->...", d2, r)
    c = np.einsum("...i,...i->...", d1, r)
    b = np.einsum("...i,...i->...", d1, d2)
    denom = a * e - b * b
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(denom > 1e-12, np.clip((b * f - c * e) / denom, 0, 1), 0.0)
        e_safe = np.where(e > 1e-12, e, 1.0)
        t = np.where(e > 1e-12, (b * s + f) / e_safe, 0.0)
        # Clamp t to [0, 1] and recompute s for the clamped t.
        t_c = np.clip(t, 0, 1)
        s = np.where((t < 0) | (t > 1), np.clip((t_c * b - c) / np.where(a > 1e-12, a, 1.0), 0, 1), s)
    diff = (p0 + d1 * s[..., None]) - (q0 + d2 * t_c[..., None])
    return np.linalg.norm(diff, axis=-1)


def _point_segment_distance(p, q0, q1) -> np.ndarray:
    d = q1 - q0
    dd = np.maximum(np.einsum("...i,...i->...", d, d), 1e-12)
    t = np.clip(np.einsum("...i,...i->...", p - q0, d) / dd, 0, 1)
    return np.linalg.norm(p - (q0 + d * t[..., None]), axis=-1)


def occluded_joints(joints_sensor: np.ndarray, heights) -> np.ndarray:
    """Which joints are hidden from a sensor at the origin of the joints' frame.

    joints_sensor : (N, P, 25, 3) metres in the sensor frame (N frames, P bodies); heights (P,) m.
    Returns (N, P, 25) bool: True where another body part (or body) lies on the sight line.
    """
    N, P = joints_sensor.shape[:2]
    a, b, radius = capsules(joints_sensor, heights)  # (N, M, 3), M = P*C
    pts = joints_sensor.reshape(N, P * 25, 3)
    dist = np.linalg.norm(pts, axis=-1, keepdims=True)
    stop = pts * np.clip(1.0 - OCCLUSION_MARGIN_M / np.maximum(dist, 1e-9), 0.0, 1.0)
    # Pre-filter with each capsule's bounding sphere, on scalars: |c - t stop| < half length + r.
    centre = 0.5 * (a + b)
    bound = 0.5 * np.linalg.norm(b - a, axis=-1) + radius
    cs = stop @ np.swapaxes(centre, 1, 2)  # (N, R, M)
    ss = np.einsum("nri,nri->nr", stop, stop)[..., None]
    tt = np.clip(cs / np.maximum(ss, 1e-12), 0.0, 1.0)
    d2 = np.einsum("nmi,nmi->nm", centre, centre)[:, None, :] - 2 * tt * cs + tt * tt * ss
    n, r, m = np.nonzero(d2 < (bound * bound)[:, None, :])
    # Exact test on the candidates; a capsule that contains the joint is its own flesh.
    near = _segment_distance(np.zeros((len(n), 3)), stop[n, r], a[n, m], b[n, m]) < radius[m]
    own = _point_segment_distance(pts[n, r], a[n, m], b[n, m]) < radius[m] + 0.01
    out = np.zeros((N, P * 25), dtype=bool)
    hit = near & ~own
    out[n[hit], r[hit]] = True
    return out.reshape(N, P, 25)


def _capsule_mesh(p0: np.ndarray, p1: np.ndarray, radius: float, resolution: int):
    """Legacy Open3D TriangleMesh of one capsule (a cylinder with two spheres)."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh()
    length = float(np.linalg.norm(p1 - p0))
    if length > 1e-6:
        cyl = o3d.geometry.TriangleMesh.create_cylinder(radius, length, resolution, 1)
        axis = (p1 - p0) / length
        z = np.array([0.0, 0.0, 1.0])
        v, c = np.cross(z, axis), float(z @ axis)
        K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        R = np.eye(3) + K + K @ K / (1 + c) if c > -1 + 1e-9 else np.diag([1.0, -1.0, -1.0])
        cyl.rotate(R, center=(0, 0, 0))
        cyl.translate((p0 + p1) / 2)
        mesh += cyl
    for end in (p0, p1):
        mesh += o3d.geometry.TriangleMesh.create_sphere(radius, resolution).translate(end)
    return mesh


def body_mesh(joints: np.ndarray, heights, resolution: int = 10):
    """Open3D (legacy) TriangleMesh of the capsules of bodies `joints` (P, 25, 3), one frame, metres."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh()
    for p0, p1, r in zip(*capsules(joints, heights)):
        mesh += _capsule_mesh(p0, p1, float(r), resolution)
    return mesh


def occluded_joints_raycast(joints_sensor: np.ndarray, heights, resolution: int = 12) -> np.ndarray:
    """The test of `occluded_joints` for one frame (P, 25, 3) on triangles, with Open3D's
    RaycastingScene: one ray per joint, all hits listed, the joint's own capsules ignored."""
    import open3d as o3d

    P = joints_sensor.shape[0]
    a, b, radius = capsules(joints_sensor, heights)
    pts = joints_sensor.reshape(P * 25, 3)
    own = _point_segment_distance(pts[:, None], a[None], b[None]) < radius + 0.01
    scene = o3d.t.geometry.RaycastingScene()
    geometry = np.array([scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(
        _capsule_mesh(p0, p1, float(r), resolution))) for p0, p1, r in zip(a, b, radius)])
    capsule_of = np.empty(geometry.max() + 1, dtype=int)
    capsule_of[geometry] = np.arange(len(geometry))
    dist = np.linalg.norm(pts, axis=1)
    rays = np.concatenate([np.zeros_like(pts), pts / dist[:, None]], axis=1).astype(np.float32)
    hits = scene.list_intersections(o3d.core.Tensor(rays))
    ray_ids = hits["ray_ids"].numpy().astype(int)
    cap = capsule_of[hits["geometry_ids"].numpy().astype(int)]
    blocking = (hits["t_hit"].numpy() < dist[ray_ids] - OCCLUSION_MARGIN_M) & ~own[ray_ids, cap]
    out = np.zeros(P * 25, dtype=bool)
    out[ray_ids[blocking]] = True
    return out.reshape(P, 25)
