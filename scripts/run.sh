#!/usr/bin/env bash
# Set up (the renderer included), then run the main job: the four components of compose.yaml as local
# processes (with a stand-in Zenoh router), the SAPIEN-rendered worn iCub arm seen by the ArUco vision,
# calibrated end to end; prints a line per sample and the final result. `--setting geometric` is the fast
# option (Table 4.3 noise on the pose, no rendering).
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup-graphical.sh
exec .venv/bin/bodyschema up "$@"
