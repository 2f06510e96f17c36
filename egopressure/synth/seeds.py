"""The simulator seeds, split into a tuning (dev) and a reporting (test) set.

Every accuracy figure used to be measured on the demo session, the session
the defaults were tuned on. This module fixes the protocol:

- **dev** (`DEV_SEEDS`): the seeds settings are tuned on. The demo session
  (`sim_preset("demo")`, seed `DEMO_SEED` = 0, `SimConfig.seed`'s default) is
  a dev session: the defaults of configs/default.yaml were tuned on it, and so
  are the tests' and benchmarks' small seeds (0..11, 21);
- **test** (`TEST_SEEDS`): the seeds figures are reported on, never tuned on.
  It holds `flows.build_dataset.DEFAULT_SEEDS` (101): the default dataset is a
  test-split capture.

A seed fixes every random draw of a session (rig, participants, motion,
noise; `egopressure.synth.config.SimConfig.seed`), so sessions of different
seeds have different participants (shape, skin, articulation noise) even
where they reuse the participant id p_001.

`split_sessions(split)` gives the split's sessions: one `SimConfig` per seed,
the "tiny" rig preset (16 frames a sequence, small images: fast), one
participant recording the calibration routine first (so the pipeline's
β-calibration runs) and then two gestures (`SESSION_GESTURES`). Session i
records hand `HANDS[i % 2]` on pad texture `PAD_TEXTURES[i % 4]`, so over the
six sessions of a split every gesture family of the library
(`egopressure.synth.motion.GESTURES`, calibration routine aside), both hands
and every pad texture appear; the first two sessions already give both hands
and two textures. Session ids: `<split>-s<seed>`.

The split's sessions render the fine simulated hand by default
(`egopressure.synth.fine_hand`: its own skeleton, skinning, nails, creases
and soft tissue; `SimConfig.hand_surface = "fine"`), and every session
carries the simulator's default calibration and clock errors: the
conditions figures are reported under.
"""

from __future__ import annotations

from egopressure.synth.config import SimConfig, sim_preset
from egopressure.synth.motion import GESTURES
from egopressure.synth.scene import PAD_TEXTURES

SPLITS: tuple[str, ...] = ("dev", "test")
"""The accepted split names."""
DEMO_SEED: int = 0
"""The demo session's seed (`sim_preset("demo").seed`): a dev seed."""
DEV_SEEDS: tuple[int, ...] = (0, 1, 2, 3, 4, 5)
"""Seeds for tuning (the demo's seed first)."""
TEST_SEEDS: tuple[int, ...] = (101, 102, 103, 104, 105, 106)
"""Seeds for reporting; 101 is `flows.build_dataset.DEFAULT_SEEDS`."""
HANDS: tuple[str, str] = ("right", "left")
"""Hand of session i: HANDS[i % 2]."""
SESSION_GESTURES: tuple[tuple[str, str], ...] = (
    ("index_press_high", "press_palm_low"),
    ("pinch_thumb_down_high", "press_fingers_low"),
    ("press_palm_and_fingers_high", "press_flat_onebyone_low"),
    ("press_cupped_onebyone_high", "pull_towards"),
    ("push_away", "pinch_zoom"),
    ("grasp_edge_curled_thumb_up", "index_press_no_contact"),
)
"""Gestures of session i (after its calibration routine): one per gesture
family, plus a no-contact index press in the last session."""
MIN_FRAMES: int = 13
"""Fewest trigger pulses a sequence can have: `build_trajectory` needs more
than 0.2 s between its 0.12 s lead-in and 0.10 s tail (13 pulses = 0.43 s at
30 Hz); `SimConfig.frames_per_sequence` accepts 12, which then fails there."""


def split_seeds(split: str) -> tuple[int, ...]:
    """The simulator seeds of `split` ("dev" or "test")."""
    if split == "dev":
        return DEV_SEEDS
    if split == "test":
        return TEST_SEEDS
    raise ValueError(f"split: unknown split {split!r}; accepted: {', '.join(SPLITS)}")


def session_config(split: str, index: int, frames: int | None = None, hand_surface: str = "fine") -> SimConfig:
    """The `SimConfig` of session `index` (0-based) of `split`; `frames`:
    trigger pulses per sequence, the calibration routine's too (None: the
    tiny preset's 16); `hand_surface`: the hand the simulator renders
    (`SimConfig.hand_surface`; the protocol's "fine": a surface the fitter's
    778-vertex model cannot represent exactly, `egopressure.synth.fine_hand`)."""
    seeds = split_seeds(split)
    if not 0 <= index < len(seeds):
        raise ValueError(f"index: split {split!r} has sessions 0..{len(seeds) - 1}, got {index}")
    if frames is not None and frames < MIN_FRAMES:
        raise ValueError(f"frames: at least {MIN_FRAMES} trigger pulses per sequence, got {frames}")
    seed = seeds[index]
    over = {} if frames is None else {"frames_per_sequence": int(frames)}
    return sim_preset("tiny", seed=seed, session_id=f"{split}-s{seed}", participants=1,
                      hands=(HANDS[index % len(HANDS)],), textures=(PAD_TEXTURES[index % len(PAD_TEXTURES)],),
                      gestures=SESSION_GESTURES[index % len(SESSION_GESTURES)], calibration=True,
                      hand_surface=hand_surface, **over)


def split_sessions(split: str, frames: int | None = None, hand_surface: str = "fine") -> list[SimConfig]:
    """The `SimConfig`s of the sessions of `split`, in seed order (see the module docstring)."""
    return [session_config(split, i, frames, hand_surface) for i in range(len(split_seeds(split)))]


def gesture_families() -> set[str]:
    """Every gesture family of the library except the calibration routine."""
    return {g.family for name, g in GESTURES.items() if name != "calibration_routine"}


__all__ = ["DEMO_SEED", "DEV_SEEDS", "HANDS", "MIN_FRAMES", "SESSION_GESTURES", "SPLITS", "TEST_SEEDS", "gesture_families",
           "session_config", "split_seeds", "split_sessions"]
