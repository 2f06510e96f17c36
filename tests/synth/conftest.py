"""Simulated sessions shared by the synth tests (generated once per test run)."""

from __future__ import annotations

import pytest

from egopressure.synth.config import sim_preset


def tiny_config(**overrides):
    """The small test session: calibration routine + index_press_high, 16 frames, low resolution."""
    return sim_preset("tiny", **overrides)


@pytest.fixture(scope="session")
def tiny_session(tmp_path_factory):
    """A tiny simulated session (forearm on, rendered in-process)."""
    from egopressure.synth.session import simulate_session

    return simulate_session(tmp_path_factory.mktemp("synth") / "session", tiny_config(workers=1))


@pytest.fixture(scope="session")
def tiny_session_pool(tmp_path_factory):
    """The same session rendered by a 2-process pool (must be byte-identical)."""
    from egopressure.synth.session import simulate_session

    return simulate_session(tmp_path_factory.mktemp("synth_pool") / "session", tiny_config(workers=2))


@pytest.fixture(scope="session")
def bare_hand_session(tmp_path_factory):
    """One short index press without the forearm sleeve (masks = the hand's full projection)."""
    from egopressure.synth.session import simulate_session

    cfg = tiny_config(forearm=False, calibration=False, frames_per_sequence=14, workers=1)
    return simulate_session(tmp_path_factory.mktemp("synth_bare") / "session", cfg)
