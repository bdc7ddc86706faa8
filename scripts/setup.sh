#!/usr/bin/env bash
# Set up leafgrow on a fresh Debian machine: system packages (as root), then a .venv with the project.
#   scripts/setup.sh          runtime only (make demo)
#   scripts/setup.sh test     + test tools, torch/torchvision (Mask R-CNN), chromium for browser tests
set -euo pipefail
cd "$(dirname "$0")/.."
MODE=${1:-run}
PY=${PYTHON:-python3.11}

debs=(libusb-1.0-0 libgomp1)   # Open3D needs libusb at import time
[ "$MODE" = test ] && debs+=(redis-server postgresql chromium fonts-dejavu-core)
missing=()
for p in "${debs[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    echo "setup: installing Debian packages: ${missing[*]}"
    apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  else
    echo "setup: please install these Debian packages first: sudo apt-get install ${missing[*]}" >&2
    exit 1
  fi
fi

command -v "$PY" >/dev/null || { echo "setup: $PY not found (leafgrow needs Python 3.11)" >&2; exit 1; }
[ -x .venv/bin/python ] || "$PY" -m venv .venv
extras=""
[ "$MODE" = test ] && extras="[dev,detect]"
stamp=".venv/.installed-$MODE-$(sha256sum pyproject.toml | cut -c1-12)"
if [ ! -f "$stamp" ]; then
  echo "setup: installing leafgrow$extras into .venv"
  .venv/bin/pip install -q --disable-pip-version-check --upgrade pip setuptools wheel
  .venv/bin/pip install -q --disable-pip-version-check -e ".$extras"
  touch "$stamp"
fi
