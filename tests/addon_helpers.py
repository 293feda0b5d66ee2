"""Helpers for the add-on tests: a small real workspace (cheap to make, no training) and a runner
that enables the add-on in a fresh bpy-module process (the in-place extension repository route)
and runs a test body there. A fresh process per test: Blender's add-on state and the modules it
imported (OpenEXR must never be among them) do not leak between tests."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PRELUDE = r"""
import json, os, sys
BLOCK_OPENEXR = {block!r}
if BLOCK_OPENEXR:
    sys.modules["OpenEXR"] = None  # import OpenEXR raises ImportError, whatever is on sys.path
import bpy, addon_utils
prefs = bpy.context.preferences
repo_dir = {repo_dir!r}
os.makedirs(repo_dir, exist_ok=True)
link = os.path.join(repo_dir, "poi_filter")
if not os.path.exists(link):
    os.symlink({root!r}, link)
prefs.extensions.repos.new(name="poi_dev", module="poi_dev", custom_directory=repo_dir, source="USER")
MODULE = "bl_ext.poi_dev.poi_filter"
addon_utils.enable(MODULE, default_set=True, handle_error=None)
assert MODULE in prefs.addons, "the add-on did not enable"
for o in list(bpy.data.objects):  # the startup scene's cube, light and camera
    bpy.data.objects.remove(o)
RESULT = {{}}
"""

EPILOGUE = r"""
RESULT["openexr_loaded"] = sys.modules.get("OpenEXR") is not None
print("RESULT " + json.dumps(RESULT), flush=True)
"""


def run_addon_script(body: str, tmp_path: Path, *, block_openexr: bool = False, args=(), timeout: int = 600,
                     python: str = sys.executable, prelude: str = "") -> dict:
    """Run ``body`` after enabling the add-on in a new bpy-module process; returns its RESULT dict.
    ``prelude``: code run before ``import bpy`` (e.g. :data:`BLOCK_JOB_PACKAGES`)."""
    script = tmp_path / "addon_script.py"
    script.write_text(prelude + PRELUDE.format(block=block_openexr, repo_dir=str(tmp_path / "repo"), root=str(ROOT))
                      + body + EPILOGUE)
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    proc = subprocess.run([python, str(script), *map(str, args)], env=env, capture_output=True, text=True,
                          timeout=timeout, cwd=tmp_path)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    # bpy 5.3.1's module once crashed (SIGSEGV) while Python shut down, after the epilogue had printed the
    # whole result (1 of 3 fresh-clone runs of the native-splat test): a crash at exit, not in the script
    exit_crash = proc.returncode == -11 and lines and '"openexr_loaded"' in lines[-1]
    if (proc.returncode != 0 and not exit_crash) or not lines:
        raise AssertionError(f"exit {proc.returncode}\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
    result = json.loads(lines[-1][7:])
    result["_stderr"] = proc.stderr
    return result


def make_small_workspace(root: Path, maupertuis: Path, n_novel: int = 3) -> Path:
    """A run.py-layout workspace from the Maupertuis model without any training: capture/colmap
    (the real model, one query), novel/views.json (views near the capture), one layered EXR per
    novel view (random colours, constant depth, a PoI mask), a small Gaussian .ply, eval/ results
    and novel/poi_summary.json."""
    import numpy as np

    from pipeline.core.capture import Capture, write_capture_json
    from pipeline.gaussians.model import GaussianArrays, write_ply_arrays
    from pipeline.io import colmap as colmap_io
    from pipeline.io.exr import write_view_exr
    from pipeline.workspace.workspace import Workspace

    ws = Workspace(root)
    ws.colmap_dir.mkdir(parents=True, exist_ok=True)
    for name in ("cameras.txt", "images.txt", "points3D.txt"):
        shutil.copy2(maupertuis / "reconstruction" / name, ws.colmap_dir / name)
    capture, _ = colmap_io.read_model(maupertuis / "reconstruction", image_dir=maupertuis / "images")
    names = [v.name for v in capture.views]
    (ws.colmap_dir / "poi_images.json").write_text(json.dumps({
        "image_dir": str((maupertuis / "images").resolve()), "names": {n: n for n in names},
        "kinds": {n: ("query" if i == len(names) - 1 else "mapping") for i, n in enumerate(names)}}))
    rng = np.random.default_rng(0)
    novel = []
    from dataclasses import replace

    for i in range(n_novel):
        v = capture.views[i % len(capture.views)]
        small = v.camera.scaled(64, max(8, round(64 * v.camera.height / v.camera.width)))
        novel.append(replace(v, name=f"novel_{i:04d}", camera=small, t=v.t + rng.normal(scale=0.05, size=3),
                             image_path=None, kind="mapping"))
    write_capture_json(ws.novel_dir / "views.json", Capture(views=novel))
    ws.exr_dir.mkdir(parents=True, exist_ok=True)
    fractions = {}
    for v in novel:
        W, H = v.camera.width, v.camera.height
        poi = (rng.random((H, W)) > 0.3).astype(np.float32)
        write_view_exr(ws.exr_dir / f"{v.name}.exr", rgb=rng.random((H, W, 3)).astype(np.float32),
                       depth=np.full((H, W), 2.0, np.float32), poi=poi,
                       reproj_error=(rng.random((H, W)) * 20).astype(np.float32), camera=v.camera, R=v.R, t=v.t)
        fractions[v.name] = float(poi.mean())
    (ws.novel_dir / "poi_summary.json").write_text(json.dumps(fractions))
    n = 20
    write_ply_arrays(ws.gaussians_ply, GaussianArrays(
        means=capture.points[:n].astype(np.float32), quats=np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
        log_scales=np.full((n, 3), -3.0, np.float32), opacity_logits=np.zeros(n, np.float32),
        sh=rng.normal(size=(n, 1, 3)).astype(np.float32)))
    ws.eval_dir.mkdir(parents=True, exist_ok=True)
    (ws.eval_dir / "summary.json").write_text(json.dumps({
        "frames": 1, "median_translation_cm": 3.25, "median_rotation_deg": 0.75, "recall_10cm_5deg": 1.0,
        "recall_5cm_5deg": 1.0, "recall_2cm_2deg": 0.0, "recall_1cm_1deg": 0.0, "mean_seconds": 0.1}))
    (ws.eval_dir / "poses.csv").write_text(
        "name,translation_cm,rotation_deg,inliers,correspondences,seconds,est_x,est_y,est_z,gt_x,gt_y,gt_z\n"
        f"{names[-1]},3.2500,0.7500,812,1200,0.1000,0,0,0,0,0,0\n")
    (ws.root / "config.json").write_text(json.dumps({"scene": {"source": "colmap"}, "scr": {"mode": "poi"}}))
    return ws.root


# ---------------------------------------------------------------- Gaussian preview in a Blender process

# Put before ``import bpy``: the job environment's packages fail to import in Blender's process
# (a real Blender has none of them), whatever is on sys.path.
BLOCK_JOB_PACKAGES = r"""
import sys
class _PoIJobPackageBlocker:
    BLOCKED = ("PIL", "torch", "cv2", "OpenEXR")
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in self.BLOCKED:
            raise ImportError(f"No module named {name!r} (blocked: Blender's process has no job packages)")
        return None
sys.meta_path.insert(0, _PoIJobPackageBlocker())
"""

# Script lines: the case's camera as the scene camera at (0, 3, 0) looking along -Y; RESULT gets its R, t.
PREVIEW_CAMERA = r"""
c = case["camera"]
p = camera_mod.blender_params_from_pinhole(camera_mod.PinholeCamera(c[0], c[1], c[2], c[3], c[4], c[5]))
data = bpy.data.cameras.new("preview cam")
data.lens, data.sensor_width, data.sensor_fit, data.shift_x, data.shift_y = (
    p.lens, p.sensor_width, p.sensor_fit, p.shift_x, p.shift_y)
cam = bpy.data.objects.new("preview cam", data)
scene.collection.objects.link(cam)
cam.location, cam.rotation_euler = (0.0, 3.0, 0.0), (math.pi / 2, 0.0, math.pi)  # looking along -Y
r = scene.render
r.resolution_x, r.resolution_y, r.resolution_percentage = p.resolution_x, p.resolution_y, 100
r.pixel_aspect_x, r.pixel_aspect_y = p.pixel_aspect_x, p.pixel_aspect_y
scene.camera = cam
bpy.context.view_layer.update()
_, R, t = bg_mod.camera_from_blender(cam, scene)
RESULT["R"], RESULT["t"] = R.tolist(), t.tolist()
"""

# A body for :func:`run_addon_script` (argv[1]: the JSON of :func:`gaussian_preview_case`): imports
# the .ply with the add-on's operator, adds a camera looking along -Y (its R holds entries like
# -4.4e-08 and -8.7e-08), runs Preview Through Camera with the job Python, saves the preview Image's
# pixels, then runs it again with a job Python that fails and keeps the operator's error.
GAUSSIAN_PREVIEW_BODY = r"""
import importlib, math
import numpy as np
case = json.loads(sys.argv[1])
pkg = sys.modules[MODULE]
camera_mod = importlib.import_module(MODULE + ".pipeline.core.camera")
bg_mod = importlib.import_module(MODULE + ".pipeline.blender.gaussians")
os.environ["POI_PYTHON"] = case["python"]
RESULT["bpy_version"] = list(bpy.app.version)
RESULT["import"] = sorted(bpy.ops.poi.import_gaussians(filepath=case["ply"]))
scene = bpy.context.scene
gobj = bpy.context.active_object


def display_instances():
    dg = bpy.context.evaluated_depsgraph_get()
    kinds = [i.object.type for i in dg.object_instances if i.is_instance and i.parent and i.parent.original == gobj]
    return {k: kinds.count(k) for k in set(kinds)}


RESULT["splat_display"] = [bg_mod.display_state(gobj), display_instances()]
gobj.poi_gaussian_splats, gobj.poi_gaussian_size = False, 2.0  # the Gaussians panel's fields
RESULT["point_display"] = [bg_mod.display_state(gobj), display_instances()]
gobj.poi_gaussian_splats, gobj.poi_gaussian_size = True, 1.0
""" + PREVIEW_CAMERA + r"""RESULT["preview"] = sorted(bpy.ops.poi.preview_gaussians())
img = bpy.data.images[bg_mod.PREVIEW_IMAGE_NAME]
px = np.empty(img.size[0] * img.size[1] * 4, np.float32)
img.pixels.foreach_get(px)
np.save(case["pixels"], px.reshape(img.size[1], img.size[0], 4)[::-1])  # top row first
RESULT["background_image"] = bool(data.show_background_images and data.background_images[0].image == img)
os.environ["POI_PYTHON"] = case["failing_python"]
try:
    bpy.ops.poi.preview_gaussians()
    RESULT["failure"] = ""
except RuntimeError as exc:
    RESULT["failure"] = str(exc)
RESULT["panel_error"] = bg_mod.last_preview_error(scene)
RESULT["job_packages_loaded"] = sorted(m for m in ("PIL", "torch", "cv2", "OpenEXR") if m in sys.modules)
try:
    import PIL  # noqa: F401
    RESULT["pil_importable"] = True
except ImportError:
    RESULT["pil_importable"] = False
"""

FAILING_JOB_MESSAGE = "the GPU caught fire (test job)"


def gaussian_preview_case(tmp_path: Path, *, n: int = 400, seed: int = 0) -> dict:
    """Write a Gaussian model in front of the body's camera and a job Python that exits 1;
    returns the JSON-able case for :data:`GAUSSIAN_PREVIEW_BODY` (pass ``json.dumps(case)`` as arg)."""
    import numpy as np

    from pipeline.gaussians.model import GaussianArrays, write_ply_arrays

    rng = np.random.default_rng(seed)
    g = GaussianArrays(
        means=(rng.uniform(-0.8, 0.8, (n, 3)) * [1.0, 0.5, 0.6]).astype(np.float32),
        quats=rng.normal(size=(n, 4)).astype(np.float32),
        log_scales=np.log(rng.uniform(0.03, 0.12, (n, 3))).astype(np.float32),
        opacity_logits=rng.normal(1.0, 1.0, n).astype(np.float32),
        sh=rng.normal(0, 0.6, (n, 4, 3)).astype(np.float32))
    ply = write_ply_arrays(tmp_path / "preview_splats.ply", g)
    failing = tmp_path / "failing_python"
    failing.write_text(f"#!/bin/sh\necho 'Traceback: ...' >&2\necho 'RuntimeError: {FAILING_JOB_MESSAGE}' >&2\nexit 1\n")
    failing.chmod(0o755)
    return {"ply": str(ply), "camera": [64, 48, 60.0, 62.0, 31.3, 24.6], "python": str(ROOT / ".venv" / "bin" / "python"),
            "failing_python": str(failing), "pixels": str(tmp_path / "preview_pixels.npy"), "n": n}


def psnr(a, b) -> float:
    import numpy as np

    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(1.0 / mse)


def check_gaussian_preview(case: dict, result: dict) -> float:
    """Assert what a user relies on after :data:`GAUSSIAN_PREVIEW_BODY`: the preview Image equals
    the pipeline's own render of that view (the render stage's ``render``, same renderer) to
    PSNR >= 40 dB, with a pose holding small negative entries; the failing job's message is in
    the operator's error and the panel's; no job package was importable; the display made one
    splat per Gaussian, and points after the panel's Splats / Size changed. Returns the PSNR (dB)."""
    import numpy as np
    import torch

    from pipeline.core.camera import PinholeCamera
    from pipeline.gaussians.model import read_ply
    from pipeline.gaussians.render import render

    assert result["import"] == ["FINISHED"] and result["preview"] == ["FINISHED"], result
    (state, kinds), (pstate, pkinds) = result["splat_display"], result["point_display"]
    assert state == [True, 1.0] and kinds.get("MESH") == case["n"], result["splat_display"]  # one splat per Gaussian
    assert pstate == [False, 2.0] and "MESH" not in pkinds and pkinds.get("POINTCLOUD") == 1, result["point_display"]
    R, t = np.array(result["R"]), np.array(result["t"])
    assert ((R < 0) & (R > -1e-6)).any(), R  # an entry argparse would take for an option on argv
    with torch.no_grad():
        out = render(read_ply(case["ply"]), PinholeCamera(*case["camera"]), R, t, backend="cpu")
    want = torch.cat([out["rgb"].clamp(0, 1), out["alpha"][..., None]], -1).numpy()
    got = np.load(case["pixels"])
    assert got.shape == want.shape, (got.shape, want.shape)
    assert want[..., 3].mean() > 0.3, "the view shows little of the model"
    value = psnr(got, want)
    assert value >= 40.0, value
    assert result["background_image"], result
    assert FAILING_JOB_MESSAGE in result["failure"] and "exit 1" in result["failure"], result["failure"]
    assert FAILING_JOB_MESSAGE in result["panel_error"], result["panel_error"]
    assert result["job_packages_loaded"] == [] and result["pil_importable"] is False, result
    return value
