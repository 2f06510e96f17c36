import numpy as np
import pytest

from egopressure.synth.motion import (
    GESTURES, base_orientation, build_trajectory, gesture, head_trajectory, sample_head_motion, sample_participant,
)

PAPER_FAMILIES = {"calibration routine", "index press", "pinch thumb-down", "press palm", "press palm-and-fingers",
                  "press fingers", "press flat one-by-one", "press cupped one-by-one", "grasp edge"}


def test_library_covers_the_paper_families():
    assert PAPER_FAMILIES <= {g.family for g in GESTURES.values()}
    for name in ("index_press_high", "index_press_low", "index_press_no_contact", "index_press_pull",
                 "index_press_push", "index_press_rotate_left", "index_press_rotate_right", "press_palm_low",
                 "press_palm_and_fingers_high", "press_fingers_no_contact", "press_flat_onebyone_low",
                 "press_cupped_onebyone_high", "grasp_edge_curled_thumb_up", "pinch_thumb_down_high"):
        assert name in GESTURES
    with pytest.raises(KeyError, match="unknown gesture"):
        gesture("juggling")


def test_press_depth_never_overshoots_its_keys():
    spec = gesture("index_press_high")
    traj = build_trajectory(spec, "right", 2.0, 2, np.random.default_rng(0))
    t = np.linspace(-0.1, 2.1, 2000)
    s = traj.sample(t)
    assert s.depth.max() <= traj.depth.max() + 1e-12
    assert 0.004 <= s.depth.max() <= 0.006
    assert (s.depth > 0).mean() > 0.1  # in contact a good part of the time
    assert np.all(np.isfinite(s.global_orient)) and s.articulation.shape == (2000, 45)


def test_repetitions_are_perturbed():
    traj = build_trajectory(gesture("press_palm_low"), "right", 3.0, 3, np.random.default_rng(1))
    press = traj.depth > 0.001
    assert len(np.unique(np.round(traj.depth[press], 6))) >= 3  # one depth per repetition
    assert len(np.unique(np.round(traj.anchor_xy[press, 0], 6))) >= 3


def test_left_hand_mirrors_right_hand():
    spec = gesture("index_press_pull")
    r = build_trajectory(spec, "right", 2.0, 1, np.random.default_rng(5)).sample(np.linspace(0, 2, 30))
    l = build_trajectory(spec, "left", 2.0, 1, np.random.default_rng(5)).sample(np.linspace(0, 2, 30))
    np.testing.assert_allclose(l.anchor_xy, r.anchor_xy * [-1, 1])
    np.testing.assert_allclose(l.global_orient, r.global_orient * [1, -1, -1], atol=1e-9)
    np.testing.assert_allclose(l.articulation, r.articulation * np.tile([1, -1, -1], 15), atol=1e-9)
    np.testing.assert_allclose(l.depth, r.depth)


def test_rotate_gestures_keep_their_sense_for_the_left_hand():
    spec = gesture("index_press_rotate_right")
    t = np.linspace(0, 2, 60)
    for side in ("right", "left"):
        s = build_trajectory(spec, side, 2.0, 1, np.random.default_rng(2)).sample(t)
        from scipy.spatial.transform import Rotation

        R = Rotation.from_rotvec(s.global_orient).as_matrix()
        # Finger direction (canonical -x for the right hand, +x for the left) in the world.
        f = R @ (np.array([-1.0, 0, 0]) if side == "right" else np.array([1.0, 0, 0]))
        yaw = np.unwrap(np.arctan2(f[:, 0], -f[:, 1]))
        assert yaw[-1] - yaw[0] > np.deg2rad(20)  # clockwise seen from above for both hands


def test_base_orientation_is_palm_down_fingers_away():
    for side, thumb_x in (("right", -1), ("left", 1)):
        R = base_orientation(side)
        assert np.linalg.det(R) == pytest.approx(1.0)
        fingers = R @ (np.array([-1.0, 0, 0]) if side == "right" else np.array([1.0, 0, 0]))
        np.testing.assert_allclose(fingers, [0, -1, 0], atol=1e-12)
        np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, -1], atol=1e-12)  # dorsum up
        assert np.sign((R @ [0, 0, 1])[0]) == thumb_x


def test_participants_plausible_and_seeded():
    a = sample_participant(0, np.random.default_rng(3))
    b = sample_participant(0, np.random.default_rng(3))
    assert a.pid == "p_001" and np.array_equal(a.betas, b.betas)
    assert a.betas.shape == (10,) and np.abs(a.betas).max() <= 2.0
    assert 23 <= a.age <= 32 and 160 <= a.height_cm <= 194 and 51 <= a.weight_kg <= 95
    assert np.all((a.skin_rgb > 0) & (a.skin_rgb < 1))
    block = a.release_block("left", "p_001_press_palm_low_left")
    assert set(block) == {"id", "age", "height", "weight", "gender", "hand_side", "exposure", "light_tubes",
                          "sequence_name"}


def test_head_looks_at_the_pad_and_moves_smoothly():
    K = 60
    t = np.arange(K) / 30
    head = sample_head_motion(np.random.default_rng(0), np.array([0.0, 0.3, -0.4]), K)
    hand = np.tile([0.0, 0.02, -0.05], (K, 1))
    R, T = head_trajectory(head, t, hand)
    eye = -np.einsum("kji,kj->ki", R, T)
    assert np.all(eye[:, 1] > 0.2) and np.all(eye[:, 2] < -0.3)  # above and behind the pad
    fwd = R[:, 2]
    to_pad = -eye / np.linalg.norm(eye, axis=1, keepdims=True)
    assert np.all(fwd @ to_pad.T > 0.97)
    step = np.linalg.norm(np.diff(eye, axis=0), axis=1)
    assert step.max() < 0.005 and step.mean() > 1e-5
