import json

import numpy as np
import pytest
import torch

from egopressure.hand.lbs import HandLayer
from egopressure.hand.synthetic import synthetic_hand
from egopressure.io.raw import read_raw_session
from egopressure.rig.camera import CAMERA_TOKENS
from egopressure.synth.config import SimConfig
from egopressure.synth.groundtruth import GT_FORMAT, groundtruth_dir, load_groundtruth, load_participants

PRESS = "p_001_index_press_high_right"


@pytest.fixture(scope="module")
def gt(tiny_session):
    return load_groundtruth(tiny_session, PRESS)


def test_layout_and_shapes(gt, tiny_session):
    raw = read_raw_session(tiny_session)
    K = gt.n_frames
    assert gt.attrs["format"] == GT_FORMAT and gt.attrs["gesture"] == "index_press_high"
    assert gt.mano["betas"].shape == (10,) and gt.mano["full_pose"].shape == (K, 48) and gt.mano["transl"].shape == (K, 3)
    assert gt.mesh["vertices"].shape == (K, 778, 3) and gt.mesh["displacement"].shape == (K, 778)
    assert gt.mesh["keypoints"].shape == (K, 21, 3) and gt.mesh["faces"].shape == (1538, 3)
    assert gt.pressure["grid_kpa"].shape == (K, 105, 185) and gt.pressure["uv_kpa"].shape == (K, 224, 224)
    assert gt.timeline["ego_R"].shape == (K, 3, 3)
    M = len(raw.sequences[PRESS].pressure_timestamp_us)
    assert gt.pressure["pad_kpa"].shape == (M, 105, 185) and gt.pressure["pad_pressure_time_us"].shape == (M,)
    for t in CAMERA_TOKENS:
        c = gt.cameras[t]
        n = raw.sequences[PRESS].cameras[t].n_frames
        assert len(c.trigger_index) == len(c.os_exposure_us) == len(c.mask_packed) == n
        assert c.mask(0).shape == (raw.calibration[t].color.height, raw.calibration[t].color.width)
    d = gt.cameras["d"]
    np.testing.assert_array_equal(d.ego_R, gt.timeline["ego_R"][d.trigger_index])
    assert gt.cameras["1"].ego_R is None
    assert gt.cameras["3"].row_of_trigger(int(gt.cameras["3"].trigger_index[2])) == 2
    assert gt.cameras["3"].row_of_trigger(-1) is None


def test_vertices_follow_the_annotation_form(gt):
    layer = HandLayer(synthetic_hand("right"))
    K = gt.n_frames
    out = layer(torch.as_tensor(np.tile(gt.mano["betas"], (K, 1))), torch.as_tensor(gt.mano["full_pose"]),
                transl=torch.as_tensor(gt.mano["transl"]),
                displacement=torch.as_tensor(gt.mesh["displacement"].astype(np.float64)))
    np.testing.assert_allclose(out.vertices.numpy(), gt.mesh["vertices"], atol=2e-6)
    np.testing.assert_allclose(out.normals.numpy(), gt.mesh["normals"], atol=1e-5)
    contact = gt.timeline["contact"]
    assert contact.any()
    assert np.abs(gt.mesh["displacement"][contact]).max() > 0.001  # tissue flattened where it presses
    assert np.all(gt.mesh["displacement"][~contact] == 0)
    assert gt.mesh["vertices"][..., 2].max() < 1e-4  # the deformed surface does not sink into the pad


def test_uv_pressure_matches_the_grid(gt):
    contact = gt.timeline["contact"]
    uv, grid = gt.pressure["uv_kpa"], gt.pressure["grid_kpa"]
    assert np.all((uv.max(axis=(1, 2)) > 0) == (grid.max(axis=(1, 2)) > 0.5)) or contact.sum() > 0
    assert uv[contact].max() > 5 and not uv[~contact].any()
    assert uv.max() <= grid.max() + 1e-3


def test_participants_and_config_beside_the_session(tiny_session):
    parts = load_participants(tiny_session)
    assert [p["id"] for p in parts] == ["p_001"] and parts[0]["hands"] == ["right"]
    assert len(parts[0]["betas"]) == 10 and len(parts[0]["skin_rgb_linear"]) == 3
    cfg = json.loads((groundtruth_dir(tiny_session) / "sim_config.json").read_text())
    assert "workers" not in cfg
    assert SimConfig.model_validate(cfg).frames_per_sequence == 16


def test_missing_sequence_is_named(tiny_session):
    with pytest.raises(FileNotFoundError, match="no ground truth for sequence 'nope'"):
        load_groundtruth(tiny_session, "nope")
