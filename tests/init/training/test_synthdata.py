import numpy as np

from egopressure.init.training.build import training_sample
from egopressure.init.training.nets import CROP
from egopressure.init.training.synthdata import TrainingSpec, fast_sensor, render_training_group
from egopressure.rig.camera import Intrinsics


def test_fast_sensor_matches_the_simulators_sampling_map():
    from egopressure.synth.rig import SensorModel

    intr = Intrinsics(320.0, 321.0, 20.0, -35.0, 96, 80, np.array([-0.06, 0.02, 3e-4, -2e-4, 0.003, 0, 0, 0]))
    exact = SensorModel.build(intr)
    fast = fast_sensor(intr)
    assert np.abs(fast.ideal - exact.ideal).max() < 0.02  # pixels
    assert fast.rays.shape == exact.rays.shape


def test_training_views_and_samples_are_consistent():
    spec = TrainingSpec(seed=3)
    views = render_training_group(spec, 0, n_cameras=2)
    assert views, "a group renders at least one view"
    again = render_training_group(spec, 0, n_cameras=2)
    np.testing.assert_array_equal(views[0].image, again[0].image)  # a pure function of (seed, index)
    v = views[0]
    S = v.image.shape[0]
    assert v.image.shape == (S, S, 3) and v.mask.shape == (S, S) and v.mask.any()
    ys, xs = np.nonzero(v.mask)
    np.testing.assert_allclose(v.box, [xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5, ys.max() + 0.5])
    # The wrist keypoint projects inside the box (grown a little: the wrist is on its edge).
    b = v.box
    assert b[0] - 5 <= v.keypoints_2d[0, 0] <= b[2] + 5 and b[1] - 5 <= v.keypoints_2d[0, 1] <= b[3] + 5
    s = training_sample(v, np.random.default_rng(0), 1.3, augment=False)
    assert s["x"].shape == (3, CROP, CROP) and s["mask"].shape == (1, CROP, CROP)
    assert s["coords"].shape == (3, 2) and s["labels"].tolist() == [1.0, 2.0, 3.0]
    assert np.all(np.abs(s["kp"]) < 0.5)
    assert s["rot"].shape == (16, 3, 3)
    np.testing.assert_allclose(s["rot"] @ np.swapaxes(s["rot"], 1, 2), np.broadcast_to(np.eye(3), (16, 3, 3)),
                               atol=1e-5)
    assert 0.1 < s["mask"].mean() < 0.9  # the hand fills a good part of the 1.3 x box crop
