#!/usr/bin/env bash
# Set up bodyschema on a fresh Debian machine: system packages, a virtual environment, the project.
# Idempotent: a second run only checks what is there.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

# System packages: docker-compose validates compose.yaml without a Docker engine.
if ! command -v docker-compose >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing docker-compose (apt)" >&2
    apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq docker-compose >/dev/null
  else
    echo "setup: docker-compose not found and cannot be installed here; compose.yaml will not be validated" >&2
  fi
fi

if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.bodyschema-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  # (this machine's pip configuration warns about absent local indexes: keep those lines out of the log)
  .venv/bin/pip install --quiet --upgrade pip 2>&1 | grep -v "is ignored: it is neither" || true
  .venv/bin/pip install --quiet -e ".[dev]" 2>&1 | grep -v "is ignored: it is neither" || true
  .venv/bin/python -c "import zenoh, pinocchio, nlopt, cv2, mcap, rerun" || { echo "setup: install failed" >&2; exit 1; }
  touch "$stamp"
fi
kernels=.venv/.bodyschema-kernels
if [ ! -f "$kernels" ] || [ common/kernels.py -nt "$kernels" ] || [ common/direct_kernels.py -nt "$kernels" ] || [ common/view_kernels.py -nt "$kernels" ] || [ common/body_occlusion.py -nt "$kernels" ]; then
  echo "setup: compiling the numba kernels (once per machine, again when they change)" >&2
  .venv/bin/python -m common.kernels
  touch "$kernels"
fi
