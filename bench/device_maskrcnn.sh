#!/usr/bin/env bash
# The paper's Mask R-CNN recipe on a GPU machine in one call: simulate the training and test seasons,
# train R50-FPN at 800-1333 px for a wall-clock budget (mixed precision), evaluate it side by side with
# the classical detector (bench/detection.py: AP / AP50 / AP75, recall, precision, the pipeline's leaf
# sizes), and keep the report.
#
#   bash bench/device_maskrcnn.sh --fetch-wheels   # once, on a machine with the package index: the one
#                                                  # package a bare PyTorch image lacks (pycocotools),
#                                                  # for its Python (3.12), into .whl/
#   bash bench/device_maskrcnn.sh [bench/detection.py options]   # on the GPU machine
#
# It needs only python3 with torch, torchvision, numpy, scipy, scikit-image, pillow and tqdm (a stock
# PyTorch image) plus .whl/: the rest of leafgrow is not installed, the repository is put on PYTHONPATH.
# Settings (environment): MINUTES (training budget, default 6: the whole run should then take about 9 min),
# DEVICE (cuda), PYTHON (python3), OUT (where the report goes; default bench/out/device), PY_VERSION
# (the GPU machine's Python for --fetch-wheels, default 3.12). The checkpoint (170 MB) stays in /tmp.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if [[ ${1:-} == --fetch-wheels ]]; then
  mkdir -p .whl
  grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo '/.whl/' >> .git/info/exclude
  "$PYTHON" -m pip download --no-deps --only-binary=:all: --python-version "${PY_VERSION:-3.12}" \
    --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 -d .whl "pycocotools==2.0.11"
  ls -l .whl
  exit 0
fi
OUT=${OUT:-bench/out/device}
mkdir -p "$OUT"
site=/tmp/leafgrow-site
if ! "$PYTHON" -c "import pycocotools" 2>/dev/null; then
  compgen -G ".whl/*.whl" > /dev/null || { echo "no .whl/*.whl: run '$0 --fetch-wheels' first" >&2; exit 2; }
  "$PYTHON" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$site" .whl/*.whl
fi
export PYTHONPATH="$site:$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1 OPENBLAS_NUM_THREADS=1
{ date -u; nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null || true
  "$PYTHON" -c "import torch, torchvision; print('torch', torch.__version__, 'torchvision', torchvision.__version__, 'cuda', torch.cuda.is_available())"
} | tee "$OUT/machine.txt"
"$PYTHON" bench/detection.py --device "${DEVICE:-cuda}" --amp --max-minutes "${MINUTES:-6}" \
  --train-plants 4 --train-weeks 5 --iterations 6000 --batch-size 2 --lr 0.01 \
  --save-weights /tmp/leafgrow-maskrcnn.pt --no-progress "$@" 2>&1 | tee "$OUT/detection.txt"
