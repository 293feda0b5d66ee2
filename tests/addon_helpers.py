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
                     python: str = sys.executable) -> dict:
    """Run ``body`` after enabling the add-on in a new bpy-module process; returns its RESULT dict."""
    script = tmp_path / "addon_script.py"
    script.write_text(PRELUDE.format(block=block_openexr, repo_dir=str(tmp_path / "repo"), root=str(ROOT))
                      + body + EPILOGUE)
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    proc = subprocess.run([python, str(script), *map(str, args)], env=env, capture_output=True, text=True,
                          timeout=timeout, cwd=tmp_path)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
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
    from pipeline.runner.workspace import Workspace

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
