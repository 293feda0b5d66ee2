#!/usr/bin/env bash
# The main job on the embedded demo: sets up the environment, then runs the whole PoI pipeline on
# the synthetic room in blend_templates/ and prints where the outputs are.
# Usage: bash scripts/demo.sh [workspace folder, default ./poi_demo] [extra run.py options]
set -euo pipefail
cd "$(dirname "$0")/.."
# the demo needs neither ray (--engine ray) nor Debian's blender and Xvfb (the blender -b -P and
# real-window tests): skipping them saves ~20 s of a fresh set-up, and a minute or more where apt
# would install blender; bash scripts/test.sh installs both (set POI_SKIP_RAY=0 / POI_SKIP_APT=0 to keep them)
POI_SKIP_RAY=${POI_SKIP_RAY:-1} POI_SKIP_APT=${POI_SKIP_APT:-1} bash scripts/setup_env.sh
ws=${1:-poi_demo}
shift || true
exec .venv/bin/python pipeline/run.py demo --workspace "$ws" "$@"
