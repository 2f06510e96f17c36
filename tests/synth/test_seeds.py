"""The dev / test seed split (`egopressure.synth.seeds`): disjoint, the test
split covers every gesture family, both hands and every pad texture (checked
from the configs' own fields), and the demo session is a dev session."""

from __future__ import annotations

import pytest

from egopressure.synth.config import sim_preset
from egopressure.synth.motion import GESTURES
from egopressure.synth.scene import PAD_TEXTURES
from egopressure.synth.seeds import (DEMO_SEED, DEV_SEEDS, TEST_SEEDS, gesture_families, session_config, split_seeds,
                                     split_sessions)
from egopressure.synth.session import plan_sequences


def test_splits_are_disjoint_and_named():
    assert set(split_seeds("dev")).isdisjoint(split_seeds("test"))
    assert split_seeds("dev") == DEV_SEEDS and split_seeds("test") == TEST_SEEDS
    assert len(set(DEV_SEEDS)) == len(DEV_SEEDS) and len(set(TEST_SEEDS)) == len(TEST_SEEDS)
    with pytest.raises(ValueError, match="dev, test"):
        split_seeds("train")


def test_demo_session_is_dev():
    assert sim_preset("demo").seed == DEMO_SEED
    assert DEMO_SEED in split_seeds("dev") and DEMO_SEED not in split_seeds("test")


def test_default_dataset_seed_is_a_test_seed():
    assert 101 in TEST_SEEDS  # flows.build_dataset.DEFAULT_SEEDS


@pytest.mark.parametrize("split", ["dev", "test"])
def test_split_covers_families_hands_textures(split):
    cfgs = split_sessions(split)
    assert [c.seed for c in cfgs] == list(split_seeds(split))
    assert len({c.session_id for c in cfgs}) == len(cfgs)
    families, hands, textures = set(), set(), set()
    for c in cfgs:
        assert c.calibration  # the beta fit runs on every session
        specs = plan_sequences(c)
        assert specs[0].is_calibration
        for s in specs:
            hands.add(s.hand_side)
            textures.add(c.texture_of(s.participant_index))
            if not s.is_calibration:
                families.add(GESTURES[s.gesture.name].family)
    assert families == gesture_families() and len(families) >= 11
    assert hands == {"right", "left"}
    assert textures == set(PAD_TEXTURES)


def test_frames_override_and_tiny_rig():
    c = split_sessions("test", frames=13)[0]
    tiny = sim_preset("tiny")
    assert c.frames_per_sequence == 13 and c.calibration_frames is None
    assert (c.color_scale, c.depth_scale) == (tiny.color_scale, tiny.depth_scale)


def test_too_few_frames_is_refused():
    with pytest.raises(ValueError, match="frames: at least 13"):
        split_sessions("test", frames=12)
    with pytest.raises(ValueError, match="index"):
        session_config("dev", len(DEV_SEEDS))
