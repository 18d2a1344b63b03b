import numpy as np
import pytest

from kcapture.skeleton import (
    BONES,
    JOINT_NAMES,
    MIDLINE,
    MIRROR_INDEX,
    MIRROR_PAIRS,
    N_JOINTS,
    PARENT,
    Joint,
    bone_lengths,
    facing_direction,
    swap_left_right,
)


def test_joint_order_matches_sdk():
    assert JOINT_NAMES[:4] == ("SpineBase", "SpineMid", "Neck", "Head")
    assert Joint.SpineShoulder == 20 and Joint.ThumbRight == 24 and len(JOINT_NAMES) == N_JOINTS


def test_mirror_pairs_are_an_involution_covering_every_joint():
    assert np.array_equal(MIRROR_INDEX[MIRROR_INDEX], np.arange(N_JOINTS))
    fixed = set(np.flatnonzero(MIRROR_INDEX == np.arange(N_JOINTS)).tolist())
    assert fixed == set(MIDLINE)
    for left, right in MIRROR_PAIRS:
        assert JOINT_NAMES[left].replace("Left", "Right") == JOINT_NAMES[right]


def test_swap_twice_returns_input():
    rng = np.random.default_rng(0)
    joints = rng.normal(size=(7, 25, 3))
    states = rng.integers(0, 3, size=(7, 25)).astype(np.uint8)
    j1, s1 = swap_left_right(joints, states)
    assert not np.array_equal(j1, joints)
    assert np.array_equal(j1[:, Joint.HandLeft], joints[:, Joint.HandRight])
    j2, s2 = swap_left_right(j1, s1)
    assert np.array_equal(j2, joints) and np.array_equal(s2, states)


def test_bones_form_a_tree_rooted_at_spine_base():
    assert len(BONES) == 24
    children = [c for _, c in BONES]
    assert sorted(children) == list(range(1, N_JOINTS))
    for j in range(1, N_JOINTS):  # every joint reaches the root
        k, steps = j, 0
        while k != 0:
            k, steps = PARENT[k], steps + 1
            assert steps < N_JOINTS


def test_bone_lengths_and_nan():
    joints = np.zeros((25, 3))
    joints[1] = [0, 0.3, 0]
    lengths = bone_lengths(joints)
    assert lengths.shape == (24,)
    assert lengths[BONES.index((0, 1))] == pytest.approx(0.3)
    joints[1] = np.nan
    assert np.isnan(bone_lengths(joints)[BONES.index((0, 1))])
    with pytest.raises(ValueError, match=r"expected shape \.\.\.x25x3, got 24x3"):
        bone_lengths(np.zeros((24, 3)))


def _torso(facing_plus_z: bool) -> np.ndarray:
    # Kinect camera space, person facing +z: their left is on +x.
    sign = 1.0 if facing_plus_z else -1.0
    j = np.zeros((25, 3))
    j[Joint.ShoulderLeft] = [0.2 * sign, 1.4, 0]
    j[Joint.ShoulderRight] = [-0.2 * sign, 1.4, 0]
    j[Joint.HipLeft] = [0.1 * sign, 0.9, 0]
    j[Joint.HipRight] = [-0.1 * sign, 0.9, 0]
    return j


def test_facing_direction_out_of_the_chest():
    assert np.allclose(facing_direction(_torso(True)), [0, 0, 1])
    assert np.allclose(facing_direction(_torso(False)), [0, 0, -1])
    # Swapping the labels of a body flips its apparent facing: the mirrored skeleton from behind.
    assert np.allclose(facing_direction(swap_left_right(_torso(True))), [0, 0, -1])
    assert np.all(np.isnan(facing_direction(np.zeros((25, 3)))))
