#!/usr/bin/env bash
# Set up, then run the project's checks: lint, format, types, tests.
set -euo pipefail
cd "$(dirname "$0")/.."
# The graphical setting's renderer (Mesa lavapipe + SAPIEN) is part of what is tested: install it, and
# make the rendering tests fail rather than skip if it is missing after that.
./scripts/setup-graphical.sh
export BODYSCHEMA_REQUIRE_GRAPHICAL=1
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/mypy
.venv/bin/python -m pytest "$@"
