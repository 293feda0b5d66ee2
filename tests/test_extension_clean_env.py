"""The extension in a Blender with nothing installed by hand: a fresh virtual environment holding
only the bpy module (and what bpy itself pulls in: numpy, requests, ...) installs the built zip
for this platform, enables it, and imports a real COLMAP model with the pycolmap wheel the zip
brought. Also: the Blender side never imports the job Python's packages (OpenEXR, torch, cv2)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
from build_extension import build_extension  # noqa: E402

BPY_VERSION = "5.0.1"

CLEAN_SCRIPT = r"""
import json, os, sys
import bpy, addon_utils
zip_path, model = sys.argv[1:3]
res = {"pycolmap_before": __import__("importlib.util").util.find_spec("pycolmap") is not None}
res["install"] = sorted(bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default",
                                                                  enable_on_install=True))
module = "bl_ext.user_default.poi_filter"
res["enabled"] = module in bpy.context.preferences.addons
if res["enabled"]:
    prefs_mod = sys.modules[module + ".addon.preferences"]
    res["problems"] = prefs_mod.dependency_problems()
    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o)
    res["import"] = sorted(bpy.ops.poi.import_colmap(filepath=os.path.join(model, "cameras.txt")))
    scene = bpy.context.scene
    res["cameras"] = sum(1 for o in scene.objects if o.type == "CAMERA")
    res["backgrounds"] = sum(1 for o in scene.objects if o.type == "CAMERA" and len(o.data.background_images))
    res["image_dir"] = str(scene.get("poi_image_dir", ""))
    import pycolmap
    res["pycolmap_file"] = pycolmap.__file__
    res["sample"] = sorted(bpy.ops.poi.novel_sample())
res["job_side"] = sorted(m for m in ("OpenEXR", "torch", "cv2", "Imath") if m in sys.modules)
print("RESULT " + json.dumps(res), flush=True)
"""


def _clean_bpy_venv(where: Path) -> Path:
    """A virtual environment with only bpy (and its own requirements). About 40 s with pip's cache."""
    base = shutil.which("python3.11") or getattr(sys, "_base_executable", sys.executable)
    subprocess.run([base, "-m", "venv", str(where)], check=True, timeout=300)
    py = where / "bin" / "python"
    proc = subprocess.run([str(py), "-m", "pip", "install", "--quiet", "--disable-pip-version-check",
                           f"bpy=={BPY_VERSION}"], capture_output=True, text=True, timeout=900)
    if proc.returncode != 0:
        pytest.fail(f"pip install bpy=={BPY_VERSION} failed in a clean venv:\n{proc.stderr[-2000:]}")
    return py


@pytest.mark.slow
def test_clean_bpy_installs_zip_and_imports_colmap_from_bundled_wheel(tmp_path, maupertuis):
    zip_path = build_extension(tmp_path / "dist")
    names = zipfile.ZipFile(zip_path).namelist()
    assert any(n.startswith("wheels/pycolmap-") and n.endswith(".whl") for n in names), names
    assert not any("win_amd64" in n or "macosx" in n for n in names), "a platform zip holds only its wheels"
    py = _clean_bpy_venv(tmp_path / "venv")
    listed = subprocess.run([str(py), "-m", "pip", "list", "--format=json"], capture_output=True, text=True, check=True)
    installed = {p["name"].lower() for p in json.loads(listed.stdout)}
    assert "bpy" in installed and not installed & {"pycolmap", "openexr", "torch", "opencv-python-headless"}
    script = tmp_path / "clean.py"
    script.write_text(CLEAN_SCRIPT)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "POI_PYTHON", "VIRTUAL_ENV")}
    env["BLENDER_USER_RESOURCES"] = str(tmp_path / "user")
    proc = subprocess.run([str(py), str(script), str(zip_path), str(maupertuis / "reconstruction")], env=env,
                          capture_output=True, text=True, timeout=600, cwd=tmp_path)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    r = json.loads(lines[-1][7:])
    assert r["pycolmap_before"] is False
    assert r["install"] == ["FINISHED"] and r["enabled"], r
    assert r["problems"] == [], r["problems"]
    assert r["import"] == ["FINISHED"] and r["cameras"] == 4 and r["backgrounds"] == 4, r
    assert Path(r["image_dir"]) == (maupertuis / "images").resolve() or Path(r["image_dir"]).is_dir(), r
    assert str(tmp_path / "user") in r["pycolmap_file"], r["pycolmap_file"]  # the zip's wheel, not a venv's
    assert r["sample"] == ["FINISHED"]
    assert r["job_side"] == [], r["job_side"]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
