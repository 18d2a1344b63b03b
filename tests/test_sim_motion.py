"""Procedural motion: proportions, feet on the floor, smoothness, the motions doing what they say."""

from __future__ import annotations

import numpy as np
import pytest

from kcapture.simulator.motion import HEIGHT_RANGE_M, MOTIONS, Choreography, check_motions
from kcapture.skeleton import Joint, bone_lengths, facing_direction

FPS = 30.0


def _run(motions, n_people=1, duration=12.0, seed=0):
    choreo = Choreography.random(np.random.default_rng(seed), n_people, motions, 1.0, duration)
    t = 1.0 + np.arange(int(duration * FPS)) / FPS
    return choreo, t, choreo.joints(t)


@pytest.mark.parametrize("motion", MOTIONS)
def test_rigid_bones_feet_on_floor_and_smooth(motion):
    choreo, t, joints = _run((motion,), n_people=2)
    bones = bone_lengths(joints)
    assert np.abs(bones - bones[0]).max() < 1e-9  # bone lengths never change
    for p, height in enumerate(choreo.heights):
        assert HEIGHT_RANGE_M[0] <= height <= HEIGHT_RANGE_M[1]
        ankles = joints[:, p, [Joint.AnkleLeft, Joint.AnkleRight], 1].min(axis=1)
        np.testing.assert_allclose(ankles, 0.039 * height, atol=1e-9)  # the lower foot stands
    assert joints[..., 1].min() > -0.005  # nothing under the floor
    speed = np.linalg.norm(np.diff(joints, axis=0), axis=-1) * FPS
    assert speed.max() < 7.0  # m/s: a fast hand, not a jump
    assert speed[:, :, Joint.SpineBase].max() < 2.0


def test_proportions_follow_height():
    choreo, _, joints = _run(("arms",), n_people=3, duration=2.0, seed=3)
    for p, height in enumerate(choreo.heights):
        standing = joints[0, p]
        # Head centre near 93 % of the height, shoulders near 82 %, arm span near the height.
        assert standing[Joint.Head, 1] == pytest.approx(0.93 * height, abs=0.02 * height)
        assert standing[Joint.ShoulderLeft, 1] == pytest.approx(0.82 * height, abs=0.03 * height)
        chain = [Joint.HandTipLeft, Joint.WristLeft, Joint.ElbowLeft, Joint.ShoulderLeft,
                 Joint.ShoulderRight, Joint.ElbowRight, Joint.WristRight, Joint.HandTipRight]
        span = np.linalg.norm(np.diff(standing[chain], axis=0), axis=1).sum()
        assert span == pytest.approx(height, rel=0.1)  # arm span is about the body height
        leg = np.linalg.norm(standing[Joint.HipLeft] - standing[Joint.AnkleLeft])
        assert leg == pytest.approx(0.49 * height, rel=0.05)


def test_evaluable_at_any_time_and_continuous_across_motions():
    choreo, t, joints = _run(("calib", "walk", "turn"), duration=15.0)
    np.testing.assert_allclose(choreo.joints(t[123:124]), joints[123:124], atol=1e-12)
    a, b = choreo.joints(np.array([6.0, 6.0 + 1e-4]))
    assert np.abs(a - b).max() < 1e-3  # 0.1 ms apart, under a millimetre apart
    pelvis_step = np.linalg.norm(np.diff(joints[:, 0, Joint.SpineBase], axis=0), axis=-1)
    assert pelvis_step.max() < 0.06  # metres per frame, also at the motion boundaries


def test_calibration_motion_moves_along_x_y_and_z():
    _, _, joints = _run(("calib",), duration=15.0)
    pelvis = joints[:, 0, Joint.SpineBase]
    extent = pelvis.max(axis=0) - pelvis.min(axis=0)
    assert extent[0] > 0.6 and extent[2] > 0.6  # side steps and steps forward/back
    assert extent[1] > 0.25  # squats
    wrist = joints[:, 0, Joint.WristLeft, 1] - joints[:, 0, Joint.ShoulderLeft, 1]
    assert wrist.max() > -0.1  # the arms come up to shoulder height


def test_turning_faces_every_direction_and_walk_follows_a_circle():
    _, _, joints = _run(("turn",), duration=7.0)
    facing = facing_direction(joints[:, 0])
    yaw = np.unwrap(np.arctan2(facing[:, 0], facing[:, 2]))
    assert yaw.max() - yaw.min() > 2 * np.pi * 0.95
    _, _, joints = _run(("walk",), duration=10.0)
    pelvis = joints[:, 0, Joint.SpineBase]
    radius = np.hypot(pelvis[:, 0], pelvis[:, 2])
    assert np.abs(radius[60:-60] - 1.0).max() < 0.05
    speed = np.linalg.norm(np.diff(pelvis[:, [0, 2]], axis=0), axis=1) * FPS
    assert np.median(speed) == pytest.approx(0.9, rel=0.1)


def test_three_people_walk_past_each_other():
    _, _, joints = _run(("pass",), n_people=3, duration=8.0)
    x = joints[:, :, Joint.SpineBase, 0]
    order = np.argsort(x, axis=1)
    assert len({tuple(o) for o in order}) >= 2  # the left-to-right order changes: they pass
    gaps = np.linalg.norm(joints[:, :, None, Joint.SpineBase] - joints[:, None, :, Joint.SpineBase], axis=-1)
    assert gaps[:, [0, 0, 1], [1, 2, 2]].min() > 0.3  # and do not walk through each other


def test_unknown_motion_is_rejected():
    with pytest.raises(ValueError, match="unknown motion 'dance'"):
        check_motions(("walk", "dance"))
    with pytest.raises(ValueError, match="at least one"):
        check_motions(())
