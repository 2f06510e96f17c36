"""The one loader of the hand model a config names (`AssetsConfig.hand_model`):
the platform's synthetic MANO-format hand, or the official MANO model from a
folder (MANO_RIGHT.pkl / MANO_LEFT.pkl) or one of its files."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from egopressure.assets import SYNTHETIC_HAND
from egopressure.hand.model import HandModel


class HandModelError(FileNotFoundError):
    """The configured hand model cannot be found; the message names the path."""


@lru_cache(maxsize=8)
def load_hand_model(spec: str, side: str) -> HandModel:
    """The `side` ("right" / "left") hand of `spec`: "synthetic", a MANO folder
    (its MANO_<SIDE>.pkl), or a MANO pickle (mirrored if it is the other side's).
    Cached per (spec, side): callers must not modify the model."""
    if spec == SYNTHETIC_HAND:
        from egopressure.hand.synthetic import synthetic_hand

        return synthetic_hand(side)
    from egopressure.hand.mano_io import load_mano, mano_file_name

    p = Path(spec)
    if p.is_dir():
        p = p / mano_file_name(side)
    if not p.is_file():
        raise HandModelError(f"assets.hand_model {spec!r}: no MANO file {p}")
    m = load_mano(p)
    return m if m.side == side else m.mirrored()


__all__ = ["HandModelError", "load_hand_model"]
