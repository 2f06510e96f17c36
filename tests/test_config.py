import pytest
import yaml

from egopressure.config import (CONFIG_DIR, ConfigError, PipelineConfig, default_config_yaml, load_config,
                                parse_override)


def test_defaults_file_matches_the_models():
    assert (CONFIG_DIR / "default.yaml").read_text() == default_config_yaml()
    assert load_config(CONFIG_DIR / "default.yaml") == PipelineConfig()


def test_override_from_cli_and_file(tmp_path):
    f = tmp_path / "lab.yaml"
    f.write_text("ingest:\n  workers: 4\nruntime:\n  n_workers: 3\n")
    cfg = load_config(f, overrides=["ingest.workers=1", "ingest.compression=gzip"])
    assert cfg.ingest.workers == 1          # CLI wins over the file
    assert cfg.ingest.compression == "gzip"
    assert cfg.runtime.n_workers == 3       # from the file


def test_unknown_key_is_named(tmp_path):
    with pytest.raises(ConfigError, match=r"'ingest\.wrkers'"):
        load_config(overrides=["ingest.wrkers=3"])
    with pytest.raises(ConfigError, match=r"'nosuchstage\.x'"):
        load_config(overrides=["nosuchstage.x=1"])
    f = tmp_path / "bad.yaml"
    f.write_text("ingest:\n  gap_factr: 2\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml.*'ingest\.gap_factr'"):
        load_config(f)


def test_wrong_type_is_named():
    with pytest.raises(ConfigError, match=r"'ingest\.workers'.*integer"):
        load_config(overrides=["ingest.workers=many"])


def test_calibration_stride_must_fit_the_initialized_frames():
    assert load_config(overrides=["init.calibration_frame_stride=2", "calibration.frame_stride=4"])
    with pytest.raises(ConfigError, match=r"calibration\.frame_stride=2.*init\.calibration_frame_stride=3"):
        load_config(overrides=["init.calibration_frame_stride=3"])


def test_override_parsing():
    assert parse_override("pose.lr=0.003") == (["pose", "lr"], 0.003)
    assert parse_override("a.b=[1, 2]") == (["a", "b"], [1, 2])
    with pytest.raises(ConfigError, match="key.path=value"):
        parse_override("pose.lr")


def test_stage_hash_is_stable_and_local():
    a, b = PipelineConfig(), load_config(overrides=["ingest.workers=5"])
    assert a.stage_hashes() == PipelineConfig().stage_hashes()
    changed = {k for k in a.stage_hashes() if a.stage_hashes()[k] != b.stage_hashes()[k]}
    assert changed == {"ingest"}
    # runtime settings never change a stage key
    c = load_config(overrides=["runtime.n_workers=7"])
    assert c.stage_hashes() == a.stage_hashes()


def test_canonical_json_is_sorted_and_compact():
    text = PipelineConfig().ingest.canonical_json()
    assert " " not in text and text.startswith("{") and list(yaml.safe_load(text)) == sorted(yaml.safe_load(text))


def test_unknown_preset_lists_known():
    with pytest.raises(ConfigError, match="unknown preset 'nope'"):
        load_config(preset="nope")
