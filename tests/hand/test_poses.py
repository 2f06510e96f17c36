"""egopressure.hand.poses: named gesture poses, angle conversion, joint limits, the sampler."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from egopressure.hand import anatomy
from egopressure.hand.poses import (
    NAMED_POSE_ANGLES,
    angles_to_articulation,
    articulation_to_angles,
    clip_to_joint_limits,
    named_pose,
    named_poses,
    sample_articulations,
)

GESTURE_FAMILIES = ("flat", "spread", "relaxed", "index_point", "pinch", "cupped", "palm_press", "fingers_press",
                    "grasp_edge_curled_thumb_down", "grasp_edge_curled_thumb_up", "grasp_edge_uncurled_thumb_down",
                    "fist")


def test_library_covers_the_gesture_families_within_joint_limits():
    lim = anatomy.joint_limits_deg()
    assert set(GESTURE_FAMILIES) <= set(NAMED_POSE_ANGLES)
    for name, ang in NAMED_POSE_ANGLES.items():
        assert ang.shape == (15, 3)
        assert np.all(ang >= lim[..., 0]) and np.all(ang <= lim[..., 1]), name
        assert named_pose(name).shape == (45,)
    assert np.all(named_pose("flat") == 0)
    assert set(named_poses()) == set(NAMED_POSE_ANGLES)
    with pytest.raises(KeyError, match="unknown pose"):
        named_pose("victory")


def test_angles_round_trip_and_flexion_axis():
    rng = np.random.default_rng(0)
    lim = anatomy.joint_limits_deg()
    ang = rng.uniform(lim[..., 0], lim[..., 1], size=(20, 15, 3))
    np.testing.assert_allclose(articulation_to_angles(angles_to_articulation(ang)), ang, atol=1e-8)
    # A pure flexion is a rotation about the joint's lat axis by that angle.
    one = np.zeros((15, 3))
    one[4, 0] = 70.0  # middle PIP (joint 5)
    aa = angles_to_articulation(one).reshape(15, 3)
    np.testing.assert_allclose(aa[4], np.deg2rad(70.0) * anatomy.joint_frames()[5][1], atol=1e-12)
    assert np.all(aa[np.arange(15) != 4] == 0)


def test_finger_flexion_curls_toward_the_palm():
    # Rotating the index MCP by its flexion moves the fingertip to -y (palm side).
    frame = anatomy.joint_frames()[1]
    tip = anatomy.digit_points("index")[3] - anatomy.digit_points("index")[0]
    bent = Rotation.from_rotvec(frame[1] * np.pi / 3).apply(tip)
    assert bent[1] < -0.05 and abs(bent[2] - tip[2]) < 0.01


def test_sampler_is_seeded_and_stays_within_limits():
    a = sample_articulations(np.random.default_rng(3), 200)
    b = sample_articulations(np.random.default_rng(3), 200)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (200, 45)
    ang = articulation_to_angles(a)
    lim = anatomy.joint_limits_deg()
    assert np.all(ang >= lim[..., 0] - 1e-6) and np.all(ang <= lim[..., 1] + 1e-6)
    # Samples vary around the poses: not all identical, not wild.
    assert a.std(axis=0).max() > 0.1 and np.abs(a).max() < np.pi
    only = sample_articulations(np.random.default_rng(4), 50, names=["fist"], blend_prob=0.0)
    fist = articulation_to_angles(named_pose("fist"))
    assert np.abs(articulation_to_angles(only) - fist).mean() < 10.0


def test_clip_to_joint_limits():
    lim = anatomy.joint_limits_deg()
    big = np.full((15, 3), 500.0)
    np.testing.assert_array_equal(clip_to_joint_limits(big), lim[..., 1])
    np.testing.assert_array_equal(clip_to_joint_limits(-big), lim[..., 0])
