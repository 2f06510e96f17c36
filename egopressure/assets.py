"""The shared `assets` config section: the hand model, the rig's scene
obstacles and the model files, declared once and read by every stage that
uses them (init, β-calibration, pose, shape, QA, export).

`egopressure.config.PipelineConfig` hands its `assets` section to each of
those stages' sections (their `assets` field is derived, never set under the
stage), so it is part of each dependent stage key; the files it names go into
their code versions by sha256 (`StageDef.files`), so replacing a MANO pickle
or an ONNX file in place re-runs what loads it. Ingest, sync and head
tracking read none of it and are not re-run by a change here.
"""

from __future__ import annotations

import hashlib
import re
from functools import lru_cache
from pathlib import Path
from typing import Callable

from pydantic import Field

from egopressure.configbase import ConfigBase

Box = tuple[tuple[float, float, float], tuple[float, float, float]]
"""An axis-aligned box [min corner, max corner], world metres."""

# Scene obstacles of the rig (world metres, +z down through the pad): the
# Sensel Morph body, the marker frame plate under it, the tripod head and the
# pedestal column (paper, supplementary "Depth Culling").
DEFAULT_OBSTACLE_BOXES: tuple[Box, ...] = (
    ((-0.125, -0.08475, 0.0), (0.125, 0.08475, 0.0065)),
    ((-0.175, -0.115, 0.0065), (0.175, 0.102, 0.0125)),
    ((-0.05, -0.05, 0.0125), (0.05, 0.05, 0.0375)),
    ((-0.022, -0.022, 0.0375), (0.022, 0.022, 0.28)),
)

SYNTHETIC_HAND = "synthetic"
"""`AssetsConfig.hand_model` of the platform's own MANO-format hand (`egopressure.hand.synthetic`)."""


class ModelFiles(ConfigBase):
    """The init stage's network files (ONNX); None: the built-in model of that role (egopressure/models/)."""

    segmenter_encoder: str | None = None
    """SAM-format image encoder ONNX (None: models/segmenter_encoder.onnx)."""
    segmenter_decoder: str | None = None
    """SAM-format prompt decoder ONNX (None: models/segmenter_decoder.onnx)."""
    regressor: str | None = None
    """HaMeR-format regressor ONNX, or a registered model version (`models:/egopressure-regressor/3`,
    see `model_path`); None: models/pose_regressor.onnx."""
    landmarks: str | None = None
    """MediaPipe hand_landmark_full ONNX (None: models/hand_landmark_full.onnx, from `make models`)."""
    detector: str | None = None
    """Hand detector ONNX (boxes, scores); None: boxes from the rig keying."""


class AssetsConfig(ConfigBase):
    """What the rig and the hand are: one section, shared by every stage that reads it."""

    hand_model: str = SYNTHETIC_HAND
    """"synthetic" (the platform's MANO-format hand), or the official MANO model: a folder holding
    MANO_RIGHT.pkl / MANO_LEFT.pkl (and MANO_UV_*.obj), or one of those files (the other side is its
    mirror). Loaded by `egopressure.hand.loader.load_hand_model`."""
    obstacle_boxes: tuple[Box, ...] = DEFAULT_OBSTACLE_BOXES
    """Scene obstacles in front of which the rendered hand is cut (depth culling), world metres."""
    pad_box: Box = DEFAULT_OBSTACLE_BOXES[0]
    """The pad's collision box, world metres: hand vertices inside are pushed out through its top."""
    models: ModelFiles = Field(default_factory=ModelFiles)
    """The init stage's network files."""

    def hand_model_files(self) -> dict[str, Path]:
        """The MANO files `hand_model` names, by role (none for the synthetic hand)."""
        if self.hand_model == SYNTHETIC_HAND:
            return {}
        p = Path(self.hand_model)
        if p.is_dir():
            return {f"hand_model_{side}": p / f"MANO_{side.upper()}.pkl" for side in ("right", "left")}
        return {"hand_model": p}


def hand_model_files(cfg) -> dict[str, Path]:
    """`StageDef.files` of a stage whose section carries `assets`: the hand model's files."""
    return AssetsConfig().hand_model_files() if cfg is None else cfg.assets.hand_model_files()


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@lru_cache(maxsize=64)
def _sha256_cached(path: str, size: int, mtime_ns: int) -> str:
    return sha256_file(path)


def file_digest(path: str | Path) -> str:
    """sha256 of a file ("missing:<path>" when it does not exist), cached on size and mtime."""
    p = Path(path)
    if not p.is_file():
        return f"missing:{p}"
    st = p.stat()
    return _sha256_cached(str(p.resolve()), st.st_size, st.st_mtime_ns)


# -- model URIs -----------------------------------------------------------------------------------------------

_URI_RESOLVERS: dict[str, Callable[[str], Path]] = {}
_URI = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]+:/")  # a scheme of two letters or more (not a drive letter)


def register_uri_resolver(prefix: str, resolve: Callable[[str], Path]) -> None:
    """Let `model_path` turn strings starting with `prefix` (e.g. "models:/")
    into local files with `resolve`. The library does not talk to registries
    itself: the orchestration layer registers its resolver
    (`tasks.model_registry` registers MLflow's on import)."""
    _URI_RESOLVERS[prefix] = resolve


def model_path(spec: str | Path) -> Path:
    """The local file a model setting names: a path as it is, or a model URI
    (`models:/<name>/<version>`) through the resolver registered for it, which
    downloads the version once.

    Raises:
        ValueError: a URI whose scheme no resolver handles (the message says
            which module registers one)."""
    s = str(spec)
    for prefix, resolve in _URI_RESOLVERS.items():
        if s.startswith(prefix):
            return Path(resolve(s))
    if _URI.match(s):
        known = ", ".join(sorted(_URI_RESOLVERS)) or "none"
        raise ValueError(f"model {s!r}: no resolver for this URI (registered: {known}); `import tasks.model_registry` "
                         f"registers the MLflow registry's models:/ URIs")
    return Path(s)


__all__ = ["AssetsConfig", "Box", "DEFAULT_OBSTACLE_BOXES", "ModelFiles", "SYNTHETIC_HAND", "file_digest",
           "hand_model_files", "model_path", "register_uri_resolver", "sha256_file"]
