"""egopressure.tracking.config: typed, documented, hashable stage config."""

import pytest
from pydantic import ValidationError

from egopressure.configbase import ConfigBase
from egopressure.tracking.config import TrackingConfig


def all_fields(model: type[ConfigBase], prefix=""):
    for name, f in model.model_fields.items():
        yield prefix + name, f
        ann = f.annotation
        if isinstance(ann, type) and issubclass(ann, ConfigBase):
            yield from all_fields(ann, prefix + name + ".")


def test_every_field_is_documented():
    fields = list(all_fields(TrackingConfig))
    assert len(fields) > 20
    undocumented = [n for n, f in fields if not (f.description or "").strip()]
    assert not undocumented


def test_defaults_follow_the_paper():
    cfg = TrackingConfig()
    assert cfg.pose.max_reprojection_error_px == 1.0
    assert cfg.identification.min_markers == 4


def test_strict_frozen_and_hashable():
    cfg = TrackingConfig()
    with pytest.raises(ValidationError):
        TrackingConfig(blobs={"threshold_sigmaa": 3})
    with pytest.raises(ValidationError):
        TrackingConfig(identification={"min_markers": 3})
    with pytest.raises(ValidationError):
        cfg.pose = None
    other = TrackingConfig(pose={"max_reprojection_error_px": 0.5})
    assert cfg.content_hash() == TrackingConfig().content_hash() != other.content_hash()
    assert TrackingConfig.model_validate_json(other.canonical_json()) == other
