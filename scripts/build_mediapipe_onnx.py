"""`make models` step: convert MediaPipe's hand landmark model to ONNX.

    python scripts/build_mediapipe_onnx.py [OUT_DIR] [--wheel mediapipe-0.10.14-...whl]

Downloads the mediapipe 0.10.14 wheel from PyPI with `pip download --no-deps`
(build time only; the init stage never downloads anything), extracts
`mediapipe/modules/hand_landmark/hand_landmark_full.tflite` and converts it
with tflite2onnx to OUT_DIR/hand_landmark_full.onnx (default: models/). The
converted file is not committed (models/.gitignore).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from egopressure.init.mediapipe import build_mediapipe_onnx

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out_dir", nargs="?", default=str(Path(__file__).resolve().parents[1] / "models"))
    ap.add_argument("--wheel", default=None, help="use this mediapipe wheel instead of downloading it")
    args = ap.parse_args()
    print(build_mediapipe_onnx(args.out_dir, args.wheel))
