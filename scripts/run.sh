#!/usr/bin/env bash
# Set up, then run the main job: the four components of compose.yaml as local processes (with a stand-in
# Zenoh router), calibrating the iCub right arm end to end; prints the final calibration result.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
exec .venv/bin/bodyschema up "$@"
