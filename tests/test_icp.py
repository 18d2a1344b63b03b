"""Depth clouds, multi-scale ICP and the pose graph: simulated truth and real RGB-D frames."""

from __future__ import annotations

import numpy as np
import pytest

from kcapture.calibration import registration as icp
from kcapture.calibration.icp_stage import WEAK_RATIO
from kcapture.formats.camera import Intrinsics
from kcapture.simulator import layout, scene
from kcapture.transforms import (
    T_cv_from_sensor,
    invert,
    make_transform,
    rotation_from_axis_angle,
    transform_difference,
)


def perturb(rng: np.random.Generator, deg: float, metres: float) -> np.ndarray:
    axis, shift = rng.normal(size=3), rng.normal(size=3)
    return make_transform(rotation_from_axis_angle(axis, np.radians(deg)),
                          shift / np.linalg.norm(shift) * metres)


def test_depth_to_cloud_units_frame_and_dropped_pixels():
    intr = Intrinsics((64, 48), 50.0, 50.0, 31.5, 23.5)
    depth_mm = np.full((48, 64), 2000, np.uint16)
    depth_mm[:, 40:] = 4000  # a step: its edge pixels are flying pixels
    depth_mm[:10, :10] = 0  # no depth
    depth_mm[40:, :20] = 4600  # beyond the Kinect v2 range
    cloud = icp.depth_to_cloud(intr, icp.depth_mm_to_m(depth_mm))
    z, x = np.round(cloud[:, 2], 6), cloud[:, 0]
    # a 2 m plane and a 4 m plane, nothing else: mm -> m once, no out-of-range point
    assert set(z) == {2.0, 4.0}

    def column(u, depth):  # Kinect X of pixel column u at that depth (X is the sensor's left: -X_cv)
        return -(u - intr.cx) / intr.fx * depth

    assert np.sum(z == 4.0) == 23 * 48  # columns 41..63; column 40 is the step's far edge
    assert not np.any((z == 2.0) & np.isclose(x, column(39, 2.0)))  # the step's near edge
    assert np.sum((z == 2.0) & np.isclose(x, column(38, 2.0))) == 48
    y_row = -(np.arange(48) - intr.cy) / intr.fy * 2.0  # Kinect Y (up) of each row at 2 m
    at_col5 = cloud[(z == 2.0) & np.isclose(x, column(5, 2.0))]
    kept_rows = [v for v in range(48) if np.any(np.isclose(at_col5[:, 1], y_row[v]))]
    assert kept_rows == list(range(11, 39))  # no depth in rows 0-9, 4.6 m from row 40, their edges dropped


def test_average_depth_median_and_majority():
    a = np.array([[1.0, np.nan, 2.0]])
    b = np.array([[1.2, np.nan, np.nan]])
    c = np.array([[5.0, 3.0, np.nan]])
    avg = icp.average_depth([a, b, c])
    assert avg[0, 0] == pytest.approx(1.2)
    assert np.isnan(avg[0, 1]) and np.isnan(avg[0, 2])  # valid in fewer than half of the frames


@pytest.fixture(scope="module")
def side_by_side():
    """Two sensors of a ring 90 degrees apart: clouds in their own frames and the true T_0_from_1."""
    rng = np.random.default_rng(2)
    poses = layout.sensor_poses("ring", 4, rng)[:2]
    T_room_from_board = scene.world_board_pose(poses)
    room = scene.raycasting_scene(scene.make_room(rng, scene.WORLD_BOARD, T_room_from_board,
                                                  sensors_T_room_from_sensor=poses))
    clouds = []
    for T in poses:
        intr = layout.unit_intrinsics(rng, "k")
        clouds.append(icp.depth_to_cloud(intr, icp.depth_mm_to_m(scene.render_depth(room, intr, T, rng))))
    return clouds, invert(poses[0]) @ poses[1]


def test_multiscale_icp_recovers_truth(side_by_side):
    (c0, c1), T_true = side_by_side
    start = T_true @ perturb(np.random.default_rng(0), 1.5, 0.04)
    stages = []
    res = icp.multiscale_icp(c1, c0, start, progress=lambda i, s: stages.append(s))
    deg, m = transform_difference(res.T_target_from_source, T_true)
    assert deg < 0.1 and m < 0.004, (deg, m)
    assert [s.voxel_m for s in stages] == [0.08, 0.04, 0.02]
    assert res.fitness > 0.4 and res.fitness > res.initial_fitness
    assert res.information.shape == (6, 6) and np.all(np.linalg.eigvalsh(res.information) > 0)


def test_icp_of_unrelated_clouds_has_low_fitness(side_by_side):
    (c0, _), _ = side_by_side
    rng = np.random.default_rng(1)
    blob = rng.normal(size=(20000, 3)) * [0.4, 0.4, 0.4] + [0, 0, 2.5]  # no surface at all
    res = icp.multiscale_icp(blob, c0, np.eye(4))
    assert res.fitness < 0.3


def test_pose_graph_ring_consistent():
    """Four nodes on a ring with exact pairwise edges: the graph moves perturbed starts onto the truth,
    node 0 fixed, and the loop of the edges is the identity."""
    rng = np.random.default_rng(3)
    angles = np.radians([0, 90, 180, 270])
    truth = [make_transform(rotation_from_axis_angle(np.array([0, 1.0, 0]), a),
                            np.array([2 * np.sin(a), 0, 2 * np.cos(a)])) for a in angles]
    info = np.eye(6) * 1e4
    edges = []
    for i in range(4):
        j = (i + 1) % 4
        T = invert(truth[j]) @ truth[i]
        edges.append(icp.PoseGraphEdge(i, j, icp.IcpResult(T, 1.0, 0.0, info, 1.0, 0.0)))
    starts = [truth[0]] + [T @ perturb(rng, 1.0, 0.03) for T in truth[1:]]
    poses = icp.optimize_pose_graph(starts, edges, reference=0)
    for T, T_true in zip(poses, truth):
        deg, m = transform_difference(T, T_true)
        assert deg < 0.01 and m < 0.001
    loop = np.eye(4)
    for e in edges:
        loop = e.result.T_target_from_source @ loop
    assert transform_difference(loop, np.eye(4))[1] < 1e-9


def _slambook(shared_data):
    import cv2
    from scipy.spatial.transform import Rotation

    root = shared_data / "rgbd_slambook2_5frames"
    if not root.is_dir():
        pytest.skip("rgbd_slambook2_5frames not present")
    intr = Intrinsics((640, 480), 518.0, 519.0, 325.5, 253.5)
    poses = []
    for line in (root / "pose.txt").read_text().splitlines():
        v = [float(x) for x in line.split()]
        if len(v) == 7:  # tx ty tz qx qy qz qw, camera (OpenCV) to world
            T = make_transform(Rotation.from_quat(v[3:]).as_matrix(), np.array(v[:3]))
            poses.append(T @ T_cv_from_sensor)  # T_world_from_sensor (Kinect axes)
    clouds = []
    for i in range(1, len(poses) + 1):
        depth = icp.depth_mm_to_m(cv2.imread(str(root / "depth" / f"{i}.pgm"), cv2.IMREAD_UNCHANGED))
        # a Kinect v1-class structured-light sensor: its depth is trustworthy to about 4 m
        clouds.append(icp.depth_to_cloud(intr, depth, max_depth_m=4.0))
    return clouds, poses


def test_real_rgbd_pairs_from_perturbed_starts(shared_data):
    """Consecutive real frames from starts 5 degrees and 10 cm off the reference: each lands within
    2.5 degrees and 10 cm of the reference (good to a few cm) and the starts agree."""
    clouds, poses = _slambook(shared_data)
    rng = np.random.default_rng(0)
    for i in range(len(clouds) - 1):
        ref = invert(poses[i + 1]) @ poses[i]
        ends = [icp.multiscale_icp(clouds[i], clouds[i + 1], ref @ perturb(rng, 5.0, 0.10), voxel_m=0.1)
                .T_target_from_source for _ in range(2)]
        for T in ends:
            deg, m = transform_difference(T, ref)
            assert deg < 2.5 and m < 0.10, (i, deg, m)
        deg, m = transform_difference(ends[0], ends[1])
        assert deg < 0.3 and m < 0.01, (i, deg, m)


def test_weak_correction_along_a_floor_and_a_wall():
    """Points on a floor (normal +Y) and a wall (normal +Z): sliding along X is unconstrained, so a
    correction along X counts in full as weak motion, one along Y or Z not at all."""
    rng = np.random.default_rng(0)
    floor = np.column_stack([rng.uniform(-2, 2, 2000), np.zeros(2000), rng.uniform(1, 4, 2000)])
    wall = np.column_stack([rng.uniform(-2, 2, 2000), rng.uniform(0, 2, 2000), np.full(2000, 4.0)])
    normals = np.repeat([[0, 1.0, 0], [0, 0, 1.0]], 2000, axis=0)
    c = icp.plane_constraint(np.vstack([floor, wall]), normals)
    T_start = make_transform(np.eye(3), np.array([0.3, 0.1, 2.0]))
    for shift, weak in (([0.05, 0, 0], 0.05), ([0, 0.05, 0], 0.0), ([0, 0, 0.05], 0.0)):
        T_icp = make_transform(np.eye(3), np.array(shift)) @ T_start
        assert icp.weak_correction_m(T_start, T_icp, c, WEAK_RATIO) == pytest.approx(weak, abs=1e-9)
