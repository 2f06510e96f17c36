"""egopressure.hand.prior: an anatomical pose prior disjoint from the simulator's pose sampler.

The simulator's poses (``egopressure.hand.poses``, used by ``egopressure.synth.motion``) are
imported here, in the test only, to check that the prior neither comes from them nor fails
to span them. Residual bounds are from measurement (seeded; values in the comments).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from egopressure.hand import anatomy, prior
from egopressure.hand.lbs import HandLayer
from egopressure.hand.pca import fit_articulation_pca, project_articulation
from egopressure.hand.synthetic import articulation_pca, synthetic_hand

REPO = Path(__file__).resolve().parents[2]
N_PCA = 25  # FitConfig.n_pca and the init's PCA size
TIPS = [4, 8, 12, 16, 20]  # fingertips in the 21-keypoint release order

_BUILD_SCRIPT = """
import json, sys
import numpy as np
from egopressure.hand.prior import anatomical_pca, prior_samples
from egopressure.hand.synthetic import articulation_pca, synthetic_hand
anatomical_pca(); articulation_pca(); prior_samples(np.random.default_rng(0), 10)
synthetic_hand("right"); synthetic_hand("left")
print(json.dumps(sorted(sys.modules)))
"""


def forbidden_modules(modules: list[str]) -> list[str]:
    """The modules of ``modules`` that the prior must not pull in: the simulator and its pose library."""
    return [m for m in modules
            if m == "egopressure.hand.poses" or m == "egopressure.synth" or m.startswith("egopressure.synth.")]


@pytest.fixture(scope="module")
def right():
    return synthetic_hand("right")


@pytest.fixture(scope="module")
def old_components():
    """The PCA the synthetic hand used before: fitted to the simulator's own sampler (seed 0, 6000)."""
    from egopressure.hand.poses import sample_articulations

    return fit_articulation_pca(sample_articulations(np.random.default_rng(0), 6000))[0]


@pytest.fixture(scope="module")
def tips_of(right):
    layer = HandLayer(right)

    def tips(art: np.ndarray) -> np.ndarray:
        """(N, 5, 3) m fingertip positions of articulations (N, 45) with zero shape and orientation."""
        a = torch.as_tensor(np.asarray(art, dtype=np.float64))
        full = torch.cat([torch.zeros(len(a), 3, dtype=torch.float64), a], dim=1)
        with torch.no_grad():
            kp = layer(torch.zeros(len(a), 10, dtype=torch.float64), full).keypoints
        return kp[:, TIPS].numpy()

    return tips


def residuals(art: np.ndarray, components: np.ndarray, tips) -> tuple[np.ndarray, np.ndarray]:
    """Per sample: L2 projection residual (rad) onto the first N_PCA components, and the
    largest fingertip displacement (mm) between the articulation and its projection."""
    proj = project_articulation(art, components, N_PCA)
    rad = np.linalg.norm(proj - art, axis=-1)
    mm = np.linalg.norm(tips(proj) - tips(art), axis=-1).max(axis=-1) * 1000.0
    return rad, mm


def _gesture_key_articulations() -> np.ndarray:
    """(K, 45) rad: the distinct articulations of the simulator's gesture keyframes (noise-free)."""
    from egopressure.hand.poses import angles_to_articulation
    from egopressure.synth.motion import GESTURES, _angles

    keys = [_angles(k.pose) if isinstance(k.pose, str) else np.asarray(k.pose, dtype=np.float64)
            for g in GESTURES.values() for k in g.keys]
    return angles_to_articulation(np.unique(np.round(np.stack(keys), 6), axis=0))


# -- (a) the prior is built without the simulator -----------------------------------------------


def test_building_the_prior_imports_neither_the_simulator_nor_its_pose_library():
    out = subprocess.run([sys.executable, "-c", _BUILD_SCRIPT], cwd=REPO, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    modules = json.loads(out.stdout.strip().splitlines()[-1])
    assert "egopressure.hand.prior" in modules and "egopressure.hand.synthetic" in modules
    assert forbidden_modules(modules) == []


def test_the_import_check_catches_the_pose_library():
    # The filter the subprocess test relies on recognises what it must reject.
    assert forbidden_modules(["egopressure.hand.poses", "egopressure.synth.motion", "egopressure.synth",
                              "egopressure.hand.synthetic", "egopressure.hand.prior", "egopressure.synthesis"]) \
        == ["egopressure.hand.poses", "egopressure.synth.motion", "egopressure.synth"]


def test_synthetic_hand_uses_the_anatomical_pca_not_the_simulators(right, old_components):
    comps, mean, explained, coeffs = prior.anatomical_pca()
    np.testing.assert_array_equal(right.hands_components, comps)
    np.testing.assert_array_equal(right.hands_mean, mean)
    assert articulation_pca()[0] is comps
    assert coeffs.shape == (prior.PRIOR_SAMPLES, 45)
    np.testing.assert_allclose(comps @ comps.T, np.eye(45), atol=1e-10)
    assert explained[N_PCA - 1] > 0.985  # measured 0.9917
    assert np.abs(comps[:N_PCA] - old_components[:N_PCA]).max() > 0.1


def test_prior_is_deterministic_and_read_only():
    a = prior.prior_samples(np.random.default_rng(7), 300)
    b = prior.prior_samples(np.random.default_rng(7), 300)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (300, 45)
    comps = prior.anatomical_pca()[0]
    with pytest.raises(ValueError):
        comps[0, 0] = 1.0


def test_converter_matches_the_joint_frame_convention():
    from egopressure.hand.poses import angles_to_articulation, articulation_to_angles

    ang = prior.prior_angles(np.random.default_rng(5), 200)
    art = prior.angles_to_articulation(ang)
    np.testing.assert_allclose(art, angles_to_articulation(ang), atol=1e-12)
    np.testing.assert_allclose(articulation_to_angles(art), ang, atol=1e-6)
    # A pure MCP flexion of the index is a rotation about its flexion axis (lat) by that angle.
    one = np.zeros((15, 3))
    one[anatomy.DIGIT_JOINTS["index"][0] - 1, 0] = 30.0
    rotvec = prior.angles_to_articulation(one)[:3]
    np.testing.assert_allclose(rotvec, np.deg2rad(30.0) * anatomy.joint_frames()[1][1], atol=1e-12)


def test_bad_input_is_rejected_with_a_clear_error():
    with pytest.raises(ValueError, match="15, 3"):
        prior.angles_to_articulation(np.zeros((14, 3)))
    with pytest.raises(ValueError, match="pinky"):
        prior.digit_angles({"index": (0, 0, 0, 0), "middle": (0, 0, 0, 0), "ring": (0, 0, 0, 0)}, (0, 0, 0, 0, 0))
    with pytest.raises(KeyError, match="known"):
        prior.prior_pose("victory")


# -- (b) joint limits and couplings ---------------------------------------------------------------


def test_samples_respect_joint_limits_and_couplings():
    from egopressure.hand.poses import articulation_to_angles

    lim = anatomy.joint_limits_deg()
    ang = prior.prior_angles(np.random.default_rng(11), 4000)
    assert np.all(ang >= lim[..., 0] - 1e-9) and np.all(ang <= lim[..., 1] + 1e-9)
    # The articulations decode back into the limits (the conversion is the anatomy's).
    back = articulation_to_angles(prior.prior_samples(np.random.default_rng(11), 4000))
    assert np.all(back >= lim[..., 0] - 1e-6) and np.all(back <= lim[..., 1] + 1e-6)
    # All of each joint's range is used (uniform draws reach near the limits).
    span = (ang.max(axis=0) - ang.min(axis=0)) / (lim[..., 1] - lim[..., 0])
    assert span.min() > 0.6
    for name in prior.FINGERS:
        mcp, pip, dip = (d - 1 for d in anatomy.DIGIT_JOINTS[name])
        lo = np.maximum(prior.DIP_PIP_RATIO * ang[:, pip, 0] - prior.DIP_PIP_BAND_DEG, lim[dip, 0, 0])
        hi = np.minimum(prior.DIP_PIP_RATIO * ang[:, pip, 0] + prior.DIP_PIP_BAND_DEG, lim[dip, 0, 1])
        assert np.all(ang[:, dip, 0] >= lo - 1e-9) and np.all(ang[:, dip, 0] <= hi + 1e-9), name
        s = prior.abduction_scale(ang[:, mcp, 0])
        assert np.all(ang[:, mcp, 1] >= lim[mcp, 1, 0] * s - 1e-9), name
        assert np.all(ang[:, mcp, 1] <= lim[mcp, 1, 1] * s + 1e-9), name
    ring, pinky, middle = (ang[:, anatomy.DIGIT_JOINTS[n][0] - 1, 0] for n in ("ring", "pinky", "middle"))
    assert np.all(np.abs(pinky - ring) <= prior.PINKY_RING_MCP_DEG + 1e-9)
    assert np.all(np.abs(ring - middle) <= prior.RING_MIDDLE_MCP_DEG + 1e-9)
    # DIP flexion follows PIP flexion.
    idx = anatomy.DIGIT_JOINTS["index"]
    assert np.corrcoef(ang[:, idx[1] - 1, 0], ang[:, idx[2] - 1, 0])[0, 1] > 0.8


def test_pose_set_is_within_limits_and_couplings():
    for name, ang in prior.PRIOR_POSE_ANGLES.items():
        np.testing.assert_array_equal(prior.apply_couplings(ang), ang, err_msg=name)
        assert prior.prior_pose(name).shape == (45,)


def test_pose_set_is_not_the_simulators():
    from egopressure.hand.poses import NAMED_POSE_ANGLES

    for name, ang in prior.PRIOR_POSE_ANGLES.items():
        closest = min(np.abs(ang - sim).max() for sim in NAMED_POSE_ANGLES.values())
        assert closest >= 5.0, name  # degrees: no pose is copied from the simulator's library


# -- (c) the simulator's poses are not inside the subspace by construction ------------------------


def test_simulator_poses_are_not_reproduced_exactly(old_components, tips_of):
    from egopressure.hand.poses import named_poses, sample_articulations

    comps = prior.anatomical_pca()[0]
    named = np.stack(list(named_poses().values()))
    rad, mm = residuals(named, comps, tips_of)
    assert rad.max() > 0.01  # measured 0.019 rad (old PCA: 0.032)
    assert mm.max() > 0.2  # measured 0.56 mm (old PCA: 1.41)
    sampled = sample_articulations(np.random.default_rng(12345), 1000)
    new_rad, new_mm = residuals(sampled, comps, tips_of)
    old_rad, old_mm = residuals(sampled, old_components, tips_of)
    print(f"\nsimulator samples, {N_PCA}-D residual: old PCA median {np.median(old_rad):.3f} rad "
          f"{np.median(old_mm):.2f} mm (p95 {np.percentile(old_mm, 95):.2f}); anatomical prior median "
          f"{np.median(new_rad):.3f} rad {np.median(new_mm):.2f} mm (p95 {np.percentile(new_mm, 95):.2f})")
    # Measured: old 0.236 rad / 3.9 mm median, new 0.239 rad / 4.3 mm median, 6.9 mm p95.
    assert np.median(new_rad) > 0.2
    assert np.median(new_mm) > 2.0
    # The old PCA is the energy-optimal subspace of these samples; the new one cannot beat it.
    assert np.mean(new_rad ** 2) >= np.mean(old_rad ** 2) * 0.99
    # Still small enough for the fit to reach the pose.
    assert np.median(new_mm) < 6.0 and np.percentile(new_mm, 95) < 9.0


def test_fewer_components_show_the_prior_is_not_tailored_to_the_simulator(old_components):
    # With 15 components the old, simulator-fitted subspace reproduces the simulator's named
    # poses about twice as well as the anatomical one (measured max 0.125 vs 0.245 rad).
    from egopressure.hand.poses import named_poses

    named = np.stack(list(named_poses().values()))
    comps = prior.anatomical_pca()[0]
    worst = {nm: np.linalg.norm(project_articulation(named, c, 15) - named, axis=-1).max()
             for nm, c in (("old", old_components), ("new", comps))}
    assert worst["new"] > 1.5 * worst["old"], worst


# -- (d) the prior still spans the simulator's gestures ------------------------------------------


def test_prior_spans_the_simulators_gesture_poses(tips_of):
    from egopressure.hand.poses import named_poses

    comps = prior.anatomical_pca()[0]
    for label, art in (("named poses", np.stack(list(named_poses().values()))),
                       ("gesture keyframes", _gesture_key_articulations())):
        rad, mm = residuals(art, comps, tips_of)
        # Measured: named 0.019 rad / 0.56 mm max; gesture keyframes 0.018 rad / 0.34 mm max.
        assert rad.max() < 0.05, label
        assert mm.max() < 1.5, label
