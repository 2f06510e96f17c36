"""process_session's cache keys: every stage's config change invalidates
exactly that stage's section. The flow runs themselves, caching across them
included, run on the lab's services (tests/e2e/test_caching.py)."""

from egopressure.config import SHARED_SECTIONS, load_config
from egopressure.stages.registry import STAGES

CHANGE = {
    "ingest": "ingest.gap_factor=1.6",
    "sync": "sync.pad_mode=linear",
    "tracking": "tracking.pose.max_reprojection_error_px=0.9",
    "init": "init.min_box_px=11.0",
    "calibration": "calibration.weight_betas=0.003",
    "pose": "pose.weight_temporal=0.004",
    "shape": "shape.weight_normal=0.11",
    "qa": "qa.max_mpjpe_mm=31.0",
    "export": "export.png_compression=4",
}
"""A harmless config change per stage, to test per-stage invalidation."""
QUICK = "quick"
"""The preset with the fitting stages' budget cut (configs/presets/quick.yaml)."""


def test_every_stage_change_invalidates_what_depends_on_it():
    """The CHANGE map covers every stage, each override is valid and changes
    exactly its own section's hash (what the cache keys on), and those of the
    sections that read it (calibration fits with the pose section)."""
    assert set(CHANGE) == set(STAGES)
    base = load_config(preset=QUICK).stage_hashes()
    for stage, item in CHANGE.items():
        changed = load_config(overrides=[item], preset=QUICK).stage_hashes()
        section = STAGES[stage].section
        readers = {name for name, fields in SHARED_SECTIONS.items() if section in fields}
        assert {k for k in base if base[k] != changed[k]} == {section} | readers, stage
    assert {name for name, fields in SHARED_SECTIONS.items() if "pose" in fields} == {"calibration"}


def test_an_assets_change_invalidates_every_stage_that_reads_assets_and_nothing_else():
    base = load_config(preset=QUICK).stage_hashes()
    changed = load_config(overrides=["assets.obstacle_boxes=[[[-0.1, -0.1, 0.0], [0.1, 0.1, 0.01]]]"],
                          preset=QUICK).stage_hashes()
    assert {k for k in base if base[k] != changed[k]} == {"assets", "init", "calibration", "pose", "shape", "qa",
                                                          "export"}
