#!/usr/bin/env bash
# What the graphical setting (SAPIEN rendering on the CPU) needs on top of scripts/setup.sh, as verified
# here: Mesa >= 25 lavapipe from Debian's bookworm-backports (the stock Mesa 22.3 finds no rendering
# device), then SAPIEN, whose dependency on the GUI build of OpenCV is replaced by the headless one again.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
stamp=.venv/.bodyschema-graphical
if [ -f "$stamp" ] && [ ! pyproject.toml -nt "$stamp" ] && .venv/bin/python -c "import sapien" 2>/dev/null; then
  exit 0
fi
./scripts/renderer-packages.sh
.venv/bin/pip install --quiet -e ".[graphical]" 2>&1 | grep -v "is ignored: it is neither" || true
.venv/bin/pip uninstall --quiet -y opencv-python 2>/dev/null || true
.venv/bin/pip install --quiet --no-deps --force-reinstall opencv-python-headless 2>&1 | grep -v "is ignored: it is neither" || true
.venv/bin/python -c "import sapien, cv2; cv2.aruco.DICT_4X4_50; print('setup-graphical: sapien', sapien.__version__)"
touch "$stamp"
