#!/usr/bin/env bash
# The system packages the renderer needs, for this machine's set-up (scripts/setup-graphical.sh) and the
# image (Dockerfile) alike, so they cannot drift apart: Mesa >= 25 lavapipe from Debian's bookworm-backports
# (the stock Mesa 22.3 finds no rendering device for SAPIEN on the CPU).
set -euo pipefail
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null 2>&1; then
  echo "renderer-packages: not root or no apt-get: install Mesa >= 25 (lavapipe) and libvulkan1 yourself" >&2
  exit 0
fi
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
