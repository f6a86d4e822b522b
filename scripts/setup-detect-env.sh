#!/usr/bin/env bash
# Create the detector node's own virtual environment (default: venv-detect at the repo root, git-ignored by venv*/).
#
# The MediaPipe backend needs mediapipe==0.10.21, which pins numpy<2 and protobuf<5 and pulls
# opencv-contrib-python: all of that clashes with the daemon's environment, so the detector
# lives in its own venv. The repository is installed there with --no-deps (the perception
# package imports only numpy, opencv, eclipse-zenoh and the standard library, plus service's
# plain-numpy modules), so torch, casadi and mavsdk are not installed.
#
# Usage: scripts/setup-detect-env.sh [VENV_DIR]     (PYTHON=python3.11 to pick the interpreter)
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${1:-$repo/venv-detect}"
python="${PYTHON:-python3}"
start=$(date +%s)
"$python" -m venv "$venv"
"$venv/bin/python" -m pip install --quiet --upgrade pip
"$venv/bin/python" -m pip install --quiet \
    "mediapipe==0.10.21" "numpy>=1.26,<2" "eclipse-zenoh>=1.0,<2" \
    "onnxruntime>=1.17" "rosbags>=0.10" \
    "scikit-image>=0.22" "pytest>=8" "pytest-timeout>=2.2" "hypothesis>=6.100" "threadpoolctl>=3.1"
# benchmarks/detect.py times the bare landmark network with LiteRT (the floor outside MediaPipe);
# the benchmark skips that figure without it, nothing else imports it. Same numpy/protobuf pins.
"$venv/bin/python" -m pip install --quiet "ai-edge-litert>=2.0" "numpy>=1.26,<2" "protobuf<5"
"$venv/bin/python" -m pip install --quiet --no-deps -e "$repo"
"$venv/bin/python" - <<'PY'
import cv2, mediapipe, numpy, zenoh
assert int(numpy.__version__.split(".")[0]) < 2, numpy.__version__
print(f"detector env ready: mediapipe {mediapipe.__version__}, numpy {numpy.__version__}, opencv {cv2.__version__}")
PY
echo "setup took $(( $(date +%s) - start )) s; run the detector with: $venv/bin/python -m perception detect --help"
