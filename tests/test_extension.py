"""The extension package: built and validated with Blender's CLI, installed into the bpy module
with a throw-away BLENDER_USER_RESOURCES (real subprocesses), its COLMAP operators run on a real
model; and Debian's Blender 3.4 loads the same package as a legacy add-on."""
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


@pytest.fixture(scope="module")
def extension_zip(tmp_path_factory):
    return build_extension(tmp_path_factory.mktemp("dist"))


def test_zip_holds_the_extension_and_not_the_environment(extension_zip):
    names = zipfile.ZipFile(extension_zip).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names
    assert "pipeline/io/colmap.py" in names and "addon/ops_colmap.py" in names
    for unwanted in (".venv/", ".venv-bpy52/", ".venv-bpy53/", "tests/", "benchmarks/", ".git/", "__pycache__"):
        assert not any(unwanted in n for n in names), unwanted


INSTALL_SCRIPT = r"""
import json, sys, os
import bpy, addon_utils
zip_path, model, out = sys.argv[1:4]
result = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
module = "bl_ext.user_default.poi_filter"
installed = os.path.join(os.environ["BLENDER_USER_RESOURCES"], "extensions", "user_default", "poi_filter", "__init__.py")
enabled = module in bpy.context.preferences.addons
ops = {}
if enabled:
    for o in list(bpy.data.objects):  # the startup scene's cube, light and camera
        bpy.data.objects.remove(o)
    ops["import"] = sorted(bpy.ops.poi.import_colmap(filepath=os.path.join(model, "cameras.txt")))
    scene = bpy.context.scene
    cams = [o for o in scene.objects if o.type == "CAMERA"]
    ops["cameras"] = len(cams)
    ops["ids"] = sorted(int(o["colmap_image_id"]) for o in cams)
    ops["export"] = sorted(bpy.ops.poi.export_colmap(directory=out, binary=False))
    ops["panel"] = hasattr(bpy.types, "POI_PT_capture")
    ops["file_handler"] = hasattr(bpy.types, "POI_FH_colmap")
    ops["train_defaults"] = [scene.poi_train.iterations, scene.poi_train.gaussian_iterations]
    nv = scene.poi_novel_views
    ops["novel_defaults"] = [nv.strategy, nv.count, nv.seed, round(nv.max_translation, 6), round(nv.max_rotation_deg, 6)]
    try:  # an operator that reports an error raises RuntimeError in scripts
        bpy.ops.poi.import_colmap(filepath=os.path.join(out, "nothing_here"))
        ops["bad"] = "no error"
    except RuntimeError as exc:
        ops["bad"] = str(exc)
print("RESULT " + json.dumps({"install": sorted(result), "installed": os.path.isfile(installed), "enabled": enabled, **ops}))
"""


def test_install_enable_and_run_operators_in_bpy(extension_zip, tmp_path, maupertuis):
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    script = tmp_path / "install.py"
    script.write_text(INSTALL_SCRIPT)
    out = tmp_path / "exported"
    out.mkdir()
    proc = subprocess.run([sys.executable, str(script), str(extension_zip), str(maupertuis / "reconstruction"), str(out)],
                          env=env, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    r = json.loads(lines[-1][7:])
    assert r["install"] == ["FINISHED"] and r["installed"] and r["enabled"], r
    assert r["import"] == ["FINISHED"] and r["cameras"] == 4 and r["ids"] == [1, 2, 3, 4]
    assert r["export"] == ["FINISHED"] and r["panel"] and r["file_handler"]
    assert "nothing_here: no such COLMAP model folder" in r["bad"]
    from pipeline.core.config import DEFAULTS

    # the Train panel starts from the pipeline's defaults (one code path, one set of defaults)
    assert r["train_defaults"] == [DEFAULTS["scr"]["iterations"], DEFAULTS["gaussians"]["iterations"]]
    novel = DEFAULTS["novel"]  # the Novel Views panel offers what run.py samples by default
    assert r["novel_defaults"] == [novel["strategy"], novel["count"], novel["seed"], novel["max_translation"],
                                   novel["max_rotation_deg"]]
    import pycolmap

    a = pycolmap.Reconstruction(str(maupertuis / "reconstruction"))
    b = pycolmap.Reconstruction(str(out))
    assert b.num_images() == 4 and b.num_points3D() == a.num_points3D()
    assert list(b.cameras[1].params) == list(a.cameras[1].params)


LEGACY_SCRIPT = r"""
import sys, json
sys.path.append(SITE)
import bpy, addon_utils
mod = addon_utils.enable("poi_filter", default_set=True, handle_error=None)
res = {"enabled": mod is not None, "op": hasattr(bpy.ops.poi, "import_colmap")}
if mod is not None:
    for o in list(bpy.data.objects):  # factory settings would also disable the add-on
        bpy.data.objects.remove(o)
    res["import"] = sorted(bpy.ops.poi.import_colmap(filepath=MODEL + "/cameras.txt"))
    res["cameras"] = sum(1 for o in bpy.data.objects if o.type == "CAMERA")
print("RESULT " + json.dumps(res), flush=True)
# Known problem (see report): with pycolmap from the venv loaded, Blender 3.4 segfaults in its
# interpreter shutdown, after all work is done. Exit hard so the test checks the add-on itself.
import os
os._exit(0)
"""


@pytest.mark.blender_binary
def test_blender_34_loads_package_as_legacy_addon(extension_zip, tmp_path, maupertuis):
    blender = shutil.which("blender")
    if blender is None:
        pytest.skip("no `blender` executable on PATH (Debian's blender 3.4 package)")
    scripts = tmp_path / "scripts" / "addons" / "poi_filter"
    scripts.mkdir(parents=True)
    zipfile.ZipFile(extension_zip).extractall(scripts)
    site = next((ROOT / ".venv" / "lib").glob("python3*/site-packages"))
    script = tmp_path / "legacy.py"
    script.write_text(LEGACY_SCRIPT.replace("SITE", repr(str(site))).replace("MODEL", repr(str(maupertuis / "reconstruction"))))
    env = dict(os.environ, BLENDER_USER_SCRIPTS=str(tmp_path / "scripts"), BLENDER_USER_CONFIG=str(tmp_path / "config"))
    proc = subprocess.run([blender, "-b", "--factory-startup", "-noaudio", "--python-exit-code", "1", "-P", str(script)],
                          env=env, capture_output=True, text=True, timeout=300)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    r = json.loads(lines[-1][7:])
    assert r == {"enabled": True, "op": True, "import": ["FINISHED"], "cameras": 4}, r
