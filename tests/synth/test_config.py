import pytest
from pydantic import ValidationError

from egopressure.synth.config import SIM_PRESETS, SimConfig, sim_preset


def test_demo_preset_is_the_documented_demo_session():
    cfg = SIM_PRESETS["demo"]
    assert cfg.participants == 1 and cfg.hands == ("right",) and cfg.calibration
    assert cfg.gestures == ("press_palm_low", "index_press_high") and cfg.frames_per_sequence == 60
    assert SimConfig().canonical_json() == cfg.canonical_json()


def test_invalid_fields_name_the_field():
    with pytest.raises(ValidationError, match="gestures"):
        SimConfig(gestures=("juggling",))
    with pytest.raises(ValidationError, match="hands"):
        SimConfig(hands=("right", "right"))
    with pytest.raises(ValidationError, match="textures"):
        SimConfig(textures=("marble",))
    with pytest.raises(ValidationError):
        SimConfig(unknown_field=1)
    with pytest.raises(KeyError, match="unknown simulator preset"):
        sim_preset("huge")


def test_textures_cycle_over_participants():
    cfg = SimConfig(participants=5, textures=("white", "green"))
    assert [cfg.texture_of(i) for i in range(5)] == ["white", "green", "white", "green", "white"]
    assert sim_preset("tiny", seed=9).seed == 9
