"""egopressure.sync.config: typed, documented, hashable stage config."""

import pytest
from pydantic import ValidationError

from egopressure.rig.pad import NOISE_FLOOR_KPA
from egopressure.sync.config import SyncConfig


def test_every_field_is_documented():
    undocumented = [n for n, f in SyncConfig.model_fields.items() if not (f.description or "").strip()]
    assert not undocumented and len(SyncConfig.model_fields) >= 12


def test_defaults_and_validation():
    cfg = SyncConfig()
    assert cfg.noise_floor_kpa == NOISE_FLOOR_KPA and cfg.pad_mode == "nearest" and cfg.timeline == "markers"
    with pytest.raises(ValidationError):
        SyncConfig(pad_mode="cubic")
    with pytest.raises(ValidationError):
        SyncConfig(max_tick_residual=0.7)
    with pytest.raises(ValidationError):
        SyncConfig(unknown=1)
    assert SyncConfig(pad_mode="linear").content_hash() != cfg.content_hash()
    assert SyncConfig.model_validate_json(cfg.canonical_json()) == cfg
