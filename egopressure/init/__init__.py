"""Automatic hand pose initialization (the `init` stage): SAM-style segmenter
and HaMeR-style regressor run through onnxruntime, rig keying boxes, robust
multi-view triangulation, MANO keypoint fitting, MediaPipe landmarks, and the
built-in models trained on the rig simulator.

Modules: `config` (InitConfig, the model files), `initializer` (the
per-frame algorithm, Initializer), `sam` (SAM prompt encoding,
SamSegmenter), `hamer` (HandRegressor, crop camera -> camera translation),
`crops` (CropWindow), `boxes` (rig keying, DetectorBoxes), `triangulation`,
`keypoint_fit`, `mediapipe` (HandLandmarker, build_mediapipe_onnx), `nets`
(the built-in PyTorch models and their ONNX export), `synthdata` (training
views from the simulator), `build` (build_models).

Names are resolved lazily (importing the package loads neither torch nor
onnxruntime).
"""

from __future__ import annotations

_EXPORTS = {
    "InitConfig": "egopressure.init.config",
    "Initializer": "egopressure.init.initializer",
    "resolved_models": "egopressure.init.config",
    "SamSegmenter": "egopressure.init.sam",
    "encode_prompts": "egopressure.init.sam",
    "HandRegressor": "egopressure.init.hamer",
    "triangulate_robust": "egopressure.init.triangulation",
    "fit_mano_to_keypoints": "egopressure.init.keypoint_fit",
    "HandLandmarker": "egopressure.init.mediapipe",
    "build_mediapipe_onnx": "egopressure.init.mediapipe",
    "build_models": "egopressure.init.training.build",
    "BUILTIN_MODEL_DIR": "egopressure.init.training.build",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'egopressure.init' has no attribute {name!r}")
