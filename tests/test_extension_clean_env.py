"""The extension in a Blender with nothing installed by hand: a virtual environment holding only
the bpy module (and what bpy itself pulls in: numpy, requests, ...) installs the built zip for this
platform, enables it, imports a real COLMAP model with the pycolmap wheel the zip brought, samples
novel cameras (with Strategy Auto too), refuses to export them into a folder relative to a
never-saved .blend file (and exports them where it is told), opens a workspace and shows a novel
camera's EXR in the compositor, whose view follows the View menu. Blender 5.2 LTS (Python 3.13):
``.venv-bpy52``, made by scripts/setup_env.sh (missing: the test fails and says so); Blender 5.0: a
fresh venv with bpy 5.0.1. No package of the job environment (torch, OpenCV, OpenEXR, Pillow, ...)
is importable there."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from addon_helpers import make_small_workspace

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
from build_extension import build_extension  # noqa: E402

pytestmark = pytest.mark.slow  # end to end: left out of `scripts/test.sh --quick`

BPY50_VERSION = "5.0.1"
BPY52_PYTHON = ROOT / ".venv-bpy52" / "bin" / "python"
# The job environment's packages (requirements.txt) that Blender's process must never see.
JOB_PACKAGES = ("torch", "cv2", "OpenEXR", "Imath", "PIL", "numba", "scipy", "pycolmap")

CLEAN_SCRIPT = r"""
import json, os, sys
from importlib.util import find_spec
zip_path, model, ws, out = sys.argv[1:5]
res = {"importable": sorted(m for m in JOB_PACKAGES if find_spec(m) is not None)}
import bpy, addon_utils
res["version"] = list(bpy.app.version[:2])
res["python"] = list(sys.version_info[:2])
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
    res["novel"] = sum(1 for o in scene.objects if o.get("poi_role") == "novel")
    # Strategy Auto without a Gaussian model: a strategy that needs none, named in the report
    scene.poi_novel_views.strategy, scene.poi_novel_views.model_path = "auto", ""
    res["auto_sample"] = sorted(bpy.ops.poi.novel_sample())
    res["auto_novel"] = sum(1 for o in scene.objects if o.get("poi_role") == "novel")
    # Export COLMAP in a file never saved: "//novel_colmap" has no place, the export is refused
    res["saved"] = bool(bpy.data.filepath)
    res["export_dir"] = scene.poi_novel_views.export_dir
    for name, call in (("export_unsaved", lambda: bpy.ops.poi.novel_export()),
                       ("file_export_unsaved", lambda: bpy.ops.poi.export_colmap(directory="//colmap"))):
        try:
            res[name] = "no error: " + str(sorted(call()))
        except RuntimeError as exc:
            res[name] = str(exc)
    res["export"] = sorted(bpy.ops.poi.novel_export(directory=out))
    res["export_dir_after"] = scene.poi_novel_views.export_dir
    # Open Workspace, a novel camera's EXR in the compositor, the View menu switches it at once
    res["workspace"] = sorted(bpy.ops.poi.open_workspace(directory=ws))
    novel = sorted((o for o in scene.objects if o.get("poi_exr_path")), key=lambda o: o.name)
    bpy.context.view_layer.objects.active = novel[0]
    res["compositor"] = sorted(bpy.ops.poi.open_exr_in_compositor(view="Overlay"))
    tree = scene.compositing_node_group

    def shown():
        return sorted({l.from_socket.name for l in tree.links
                       if l.to_node.bl_idname in ("NodeGroupOutput", "CompositorNodeViewer")})

    res["tree"] = tree.name if tree else None
    res["shown"] = shown()
    scene.poi_exr.view = "Error Heat Map"
    res["shown_after_menu"] = shown()
res["job_side"] = sorted(m for m in JOB_PACKAGES if m != "pycolmap" and m in sys.modules)
print("RESULT " + json.dumps(res), flush=True)
"""


def _bpy52_python() -> Path:
    """The clean Blender 5.2 LTS environment scripts/setup_env.sh makes; a failure naming the fix
    where it is missing."""
    if not BPY52_PYTHON.is_file():
        pytest.fail(f"{BPY52_PYTHON} is missing: run `bash scripts/setup_env.sh` (it needs a Python 3.13, "
                    "e.g. `pyenv install 3.13`), which makes .venv-bpy52 with only the bpy 5.2 module")
    return BPY52_PYTHON


def _clean_bpy_venv(where: Path) -> Path:
    """A virtual environment with only bpy (and its own requirements). About 40 s with pip's cache."""
    base = shutil.which("python3.11") or getattr(sys, "_base_executable", sys.executable)
    subprocess.run([base, "-m", "venv", str(where)], check=True, timeout=300)
    py = where / "bin" / "python"
    proc = subprocess.run([str(py), "-m", "pip", "install", "--quiet", "--disable-pip-version-check",
                           f"bpy=={BPY50_VERSION}"], capture_output=True, text=True, timeout=900)
    if proc.returncode != 0:
        pytest.fail(f"pip install bpy=={BPY50_VERSION} failed in a clean venv:\n{proc.stderr[-2000:]}")
    return py


@pytest.mark.slow
@pytest.mark.parametrize("blender", ["5.2", "5.0"])
def test_clean_bpy_installs_zip_imports_colmap_exports_and_opens_the_compositor(blender, tmp_path, maupertuis):
    py = _bpy52_python() if blender == "5.2" else _clean_bpy_venv(tmp_path / "venv")
    zip_path = build_extension(tmp_path / "dist")
    names = zipfile.ZipFile(zip_path).namelist()
    assert any(n.startswith("wheels/pycolmap-") and n.endswith(".whl") for n in names), names
    assert not any("win_amd64" in n or "macosx" in n for n in names), "a platform zip holds only its wheels"
    listed = subprocess.run([str(py), "-m", "pip", "list", "--format=json"], capture_output=True, text=True, check=True)
    installed = {p["name"].lower() for p in json.loads(listed.stdout)}
    assert "bpy" in installed and not installed & {"pycolmap", "openexr", "torch", "opencv-python-headless",
                                                    "pillow"}, installed
    ws = make_small_workspace(tmp_path / "ws", maupertuis)
    out = tmp_path / "exported"
    run_dir = tmp_path / "cwd"  # the process's working folder: nothing may be written there
    run_dir.mkdir()
    script = tmp_path / "clean.py"
    script.write_text(f"JOB_PACKAGES = {JOB_PACKAGES!r}\n" + CLEAN_SCRIPT)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "POI_PYTHON", "VIRTUAL_ENV")}
    env["BLENDER_USER_RESOURCES"] = str(tmp_path / "user")
    proc = subprocess.run([str(py), str(script), str(zip_path), str(maupertuis / "reconstruction"), str(ws), str(out)],
                          env=env, capture_output=True, text=True, timeout=600, cwd=run_dir)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    r = json.loads(lines[-1][7:])
    assert r["version"] == [int(x) for x in blender.split(".")], r
    assert r["python"] == ([3, 13] if blender == "5.2" else [3, 11]), r
    assert r["importable"] == [], r  # no job package, and pycolmap only from the zip
    assert r["install"] == ["FINISHED"] and r["enabled"], r
    assert r["problems"] == [], r["problems"]
    assert r["import"] == ["FINISHED"] and r["cameras"] == 4 and r["backgrounds"] == 4, r
    assert Path(r["image_dir"]) == (maupertuis / "images").resolve() or Path(r["image_dir"]).is_dir(), r
    assert str(tmp_path / "user") in r["pycolmap_file"], r["pycolmap_file"]  # the zip's wheel, not a venv's
    assert r["sample"] == ["FINISHED"] and r["novel"] > 0, r
    assert r["auto_sample"] == ["FINISHED"] and r["auto_novel"] > 0, r
    picked = [ln for ln in (proc.stdout + proc.stderr).splitlines() if "Auto: " in ln]
    assert picked and any(s in picked[0] for s in ("Auto: gaps (", "Auto: neighbourhood (")), picked
    # the unsaved file: both exports refused with a message that says why and what to do
    assert not r["saved"] and r["export_dir"] == "//novel_colmap", r
    for key, folder in (("export_unsaved", "//novel_colmap"), ("file_export_unsaved", "//colmap")):
        assert folder in r[key] and "not saved" in r[key] and "choose a folder" in r[key], r[key]
    assert list(run_dir.iterdir()) == [], list(run_dir.iterdir())  # nothing in the working folder
    # told where, it writes there and says so with the absolute folder
    assert r["export"] == ["FINISHED"] and (out / "cameras.bin").is_file() and (out / "images.bin").is_file(), r
    assert f"novel cameras written to {out}" in proc.stdout + proc.stderr, proc.stdout[-2000:]
    assert Path(r["export_dir_after"]) == out, r
    # the compositor shows the EXR's Overlay, and the View menu's choice at once
    assert r["workspace"] == ["FINISHED"] and r["compositor"] == ["FINISHED"], r
    assert r["tree"] == "PoI Inspect View" and r["shown"] == ["Overlay"], r
    assert r["shown_after_menu"] == ["Error Heat Map"], r
    assert r["job_side"] == [], r["job_side"]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
