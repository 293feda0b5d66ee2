#!/usr/bin/env bash
# Sets up everything the pipeline and the tests need, idempotently:
#   - a virtual environment in .venv with the pinned packages of requirements.txt;
#   - ray (requirements-ray.txt, optional: `--engine ray` of batch and ablation; POI_SKIP_RAY=1 skips it);
#   - Debian's `blender` package (3.4.1) for the `blender -b -P` path and Xvfb, xdotool, imagemagick
#     for the real-window test (tests/test_blender_window.py), where apt is available and
#     we are root (skipped quietly elsewhere; POI_SKIP_APT=1 skips it; the bpy module covers the Python API).
# Usage: bash scripts/setup_env.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv with $PY"
  "$PY" -m venv .venv
fi
stamp=.venv/.requirements.sha
want=$(sha256sum requirements.txt | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "[setup] installing requirements.txt into .venv"
  .venv/bin/python -m pip install --quiet --disable-pip-version-check -r requirements.txt 2>&1 \
    | grep -v "^WARNING: Location" || true
  .venv/bin/python -c "import bpy, numpy, cv2, OpenEXR, pycolmap, torch" \
    || { echo "[setup] the venv is missing packages (see above)"; exit 1; }
  echo "$want" > "$stamp"
fi
# Optional: ray for `--engine ray` (requirements-ray.txt; the pinned packages as constraints).
if [ "${POI_SKIP_RAY:-0}" != 1 ]; then
  stamp_ray=.venv/.requirements-ray.sha
  want_ray=$(cat requirements.txt requirements-ray.txt | sha256sum | cut -d' ' -f1)
  if [ "$(cat "$stamp_ray" 2>/dev/null)" != "$want_ray" ]; then
    echo "[setup] installing requirements-ray.txt into .venv (--engine ray)"
    .venv/bin/python -m pip install --quiet --disable-pip-version-check -r requirements-ray.txt -c requirements.txt 2>&1 \
      | grep -v "^WARNING: Location" || true
    if .venv/bin/python -c "import ray" 2>/dev/null; then
      echo "$want_ray" > "$stamp_ray"
    else
      echo "[setup] ray did not install (see above): --engine ray and tests/test_engine_ray.py are unavailable"
    fi
  fi
fi
if ! command -v blender >/dev/null 2>&1 || ! command -v Xvfb >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 && [ "${POI_SKIP_APT:-0}" != 1 ]; then
    echo "[setup] installing Debian's blender package (for blender -b -P) and Xvfb (the real-window test)"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq blender libegl1 libgl1-mesa-dri \
      xvfb xdotool imagemagick) \
      >/tmp/poi-apt.log 2>&1 || echo "[setup] apt-get failed (see /tmp/poi-apt.log); blender -b -P tests will skip"
  elif [ "${POI_SKIP_APT:-0}" = 1 ]; then
    echo "[setup] POI_SKIP_APT=1: Debian's blender and Xvfb not installed (only the blender -b -P and window tests need them)"
  else
    echo "[setup] no blender binary and no apt: blender -b -P tests will be skipped"
  fi
fi
echo "[setup] ready: .venv/bin/python"
