#!/usr/bin/env bash
# The test command: sets up the environment, then runs the whole suite (what CI runs).
# Usage: bash scripts/test.sh [--quick] [pytest args]
#   --quick: the loop to run after each change, under 5 minutes on 2 cores: every test not marked
#   slow (the end-to-end files and the long trainings are).
set -euo pipefail
cd "$(dirname "$0")/.."
args=()
if [ "${1:-}" = "--quick" ]; then
  shift
  args=(-m "not slow")  # the end-to-end files and long trainings carry pytest.mark.slow
fi
bash scripts/setup_env.sh
exec .venv/bin/python -m pytest ${args[@]+"${args[@]}"} "$@"
