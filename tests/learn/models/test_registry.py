import pytest

from egopressure.learn.models import PRESETS, list_models, model_config
from egopressure.learn.models.pressure_former import PressureFormerConfig
from egopressure.learn.models.pressure_vision_net import PressureVisionNetConfig
from egopressure.learn.models.registry import build_model


def test_every_preset_is_a_valid_config():
    for name, presets in list_models().items():
        for preset in presets:
            cfg = model_config(name, preset)
            assert isinstance(cfg, (PressureVisionNetConfig, PressureFormerConfig))
            assert cfg.content_hash() == model_config(name, preset).content_hash()
    assert PRESETS["pressure_vision_net"]["light"]["encoder_name"] == "resnet18"


def test_overrides_and_errors():
    assert model_config("pressure_former", "tiny", decoder_depth=1).decoder_depth == 1
    with pytest.raises(KeyError, match="preset"):
        model_config("pressure_former", "huge")
    with pytest.raises(KeyError, match="model name"):
        model_config("unet", "paper")
    with pytest.raises(Exception, match="not_a_field"):
        model_config("pressure_vision_net", "mobile", not_a_field=1)
    with pytest.raises(ValueError, match="uv_layout"):
        build_model("pressure_former", "tiny", backbone_depth=1, decoder_depth=1)
