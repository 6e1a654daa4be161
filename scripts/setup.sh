#!/usr/bin/env bash
# One idempotent setup for both README commands: system packages, .venv/, Python packages.
# Fast (a few dpkg/hash checks) when everything is already in place.
# Usage: scripts/setup.sh [--with-browser]
set -euo pipefail
cd "$(dirname "$0")/.."

scripts/setup-system.sh "$@"

VENV=.venv
PY=${PYTHON:-python3}
[[ -x $VENV/bin/python ]] || "$PY" -m venv "$VENV"

# Re-install only when the requirements or this script changed.
stamp=$VENV/.wmaudit-installed
want=$(cat pyproject.toml example_suites/extra_tasks/pyproject.toml scripts/setup.sh | sha256sum | cut -d' ' -f1)
[[ -f $stamp && "$(cat "$stamp")" == "$want" ]] && exit 0

echo "setup: installing Python packages into $VENV (one-time)..." >&2
pip() { "$VENV/bin/python" -m pip --disable-pip-version-check -q "$@"; }
pip install --upgrade pip >/dev/null
if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
    pip install "torch>=2.4"          # a CUDA build where an NVIDIA GPU is present
  else
    pip install "torch==2.13.0"       # the CPU build; a bare `torch` would pull a multi-GB CUDA build
  fi
fi
pip install -e ".[sim,test,ray,onnx,docs]"
pip install -e example_suites/extra_tasks   # the example plug-in: PullCube-v1 and StackPyramid-v1 via entry points
echo "$want" > "$stamp"
