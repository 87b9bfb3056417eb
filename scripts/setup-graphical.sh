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
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
    cat > /etc/apt/sources.list.d/bookworm-backports.sources <<'SRC'
Types: deb
URIs: http://deb.debian.org/debian
Suites: bookworm-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
SRC
  fi
  apt-get update -qq >/dev/null
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
else
  echo "setup-graphical: not root or no apt-get: install Mesa >= 25 (lavapipe) yourself" >&2
fi
.venv/bin/pip install --quiet -e ".[graphical]" 2>&1 | grep -v "is ignored: it is neither" || true
.venv/bin/pip uninstall --quiet -y opencv-python 2>/dev/null || true
.venv/bin/pip install --quiet --no-deps --force-reinstall opencv-python-headless 2>&1 | grep -v "is ignored: it is neither" || true
.venv/bin/python -c "import sapien, cv2; cv2.aruco.DICT_4X4_50; print('setup-graphical: sapien', sapien.__version__)"
touch "$stamp"
