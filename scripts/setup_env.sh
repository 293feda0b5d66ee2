#!/usr/bin/env bash
# Sets up everything the pipeline and the tests need, idempotently:
#   - a virtual environment in .venv with the pinned packages of requirements.txt;
#   - ray (requirements-ray.txt, optional: `--engine ray` of batch and ablation; POI_SKIP_RAY=1 skips it);
#   - Debian's `blender` package (3.4.1) for the `blender -b -P` path and Xvfb, xdotool, imagemagick
#     for the real-window test (tests/test_blender_window.py), where apt is available and
#     we are root (skipped quietly elsewhere; POI_SKIP_APT=1 skips it; the bpy module covers the Python API);
#   - .venv-bpy52: a clean Python 3.13 environment holding only the bpy 5.2 module (Blender 5.2 LTS)
#     and what bpy itself requires, where the extension tests install the built zip
#     (tests/test_extension_clean_env.py). Python 3.13 is found as $POI_PYTHON313, python3.13 on PATH,
#     `pyenv prefix 3.13` or ~/.pyenv/versions/3.13*; POI_SKIP_BPY52=1 skips it (those tests then fail).
#   - .venv-bpy53 (~1.1 GB, made by default where Python 3.13 is found): the same with the bpy 5.3 module,
#     whose native Gaussian splats tests/test_gaussian_native_bpy53.py checks (it skips without it);
#     POI_SKIP_BPY53=1 skips it.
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
# The current Blender LTS as a clean module environment (bpy 5.2 needs Python 3.13).
BPY52_VERSION=5.2.6
find_python313() {
  local c
  for c in "${POI_PYTHON313:-}" "$(command -v python3.13 2>/dev/null || true)" \
           "$(pyenv prefix 3.13 2>/dev/null | head -1)/bin/python3" "$HOME"/.pyenv/versions/3.13*/bin/python3; do
    if [ -n "$c" ] && [ -x "$c" ] && "$c" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 13))' 2>/dev/null; then
      echo "$c"; return 0
    fi
  done
  return 1
}
# make_bpy_venv DIR VERSION WHAT IF_MISSING: a clean Python 3.13 environment holding only bpy==VERSION
# (remade when its stamp names another version); IF_MISSING: what a missing one means for the tests.
make_bpy_venv() {
  local dir=$1 version=$2 what=$3 if_missing=$4 py
  [ "$(cat "$dir/.bpy.version" 2>/dev/null)" = "$version" ] && return 0
  if ! py=$(find_python313); then
    echo "[setup] no Python 3.13 found (\$POI_PYTHON313, python3.13, pyenv prefix 3.13, ~/.pyenv/versions/3.13*):" \
         "$dir not made, $if_missing; install one (e.g. pyenv install 3.13) and rerun"
    return 0
  fi
  echo "[setup] creating $dir (only bpy==$version, $what) with $py"
  rm -rf "$dir"
  "$py" -m venv "$dir"
  if "$dir/bin/python" -m pip install --quiet --disable-pip-version-check "bpy==$version" \
       2> >(grep -v "^WARNING: Location" >&2) && "$dir/bin/python" -c "import bpy"; then
    echo "$version" > "$dir/.bpy.version"
  else
    echo "[setup] bpy==$version did not install into $dir (see above): $if_missing"
  fi
}
[ "${POI_SKIP_BPY52:-0}" = 1 ] || make_bpy_venv .venv-bpy52 "$BPY52_VERSION" "Blender 5.2 LTS" "the Blender 5.2 tests will fail"
# Optional: Blender 5.3 (native Gaussian splats), ~1.1 GB.
BPY53_VERSION=5.3.1
[ "${POI_SKIP_BPY53:-0}" = 1 ] || make_bpy_venv .venv-bpy53 "$BPY53_VERSION" "Blender 5.3" "the Blender 5.3 test will skip"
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
