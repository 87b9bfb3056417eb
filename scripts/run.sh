#!/usr/bin/env bash
# Set up, then run the main job: one end-to-end calibration of the iCub right arm on the default settings.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
exec .venv/bin/bodyschema calibrate "$@"
