"""Preview Through Camera and the splat display on a demo workspace's Gaussians, through one capture
camera, in the Blenders an artist has (the figures in docs/gaussians.md):

* the clean bpy 5.2 module (``.venv-bpy52``, only bpy): the built zip installed into a fresh user
  folder, Open Workspace, Preview Through Camera; PSNR against ``pipeline.gaussians.render`` (the
  renderer ``run.py`` uses) at the capture view's own pose;
* Debian's Blender 3.4 window under Xvfb (the window test's script, ``tests/test_blender_window.py``):
  the modal preview, then a screenshot of the EEVEE Rendered viewport through that camera;
* Blender 5.3's native splats (``.venv-bpy53``, optional): an EEVEE render through the same camera.

Run: ``.venv/bin/python benchmarks/bench_gaussian_preview_demo.py --workspace W [--view map_017]
[--picture docs/images/X.jpg] [--filmic] [--skip-window] [--skip-bpy53]`` where W is a finished
``run.py demo`` workspace (read only). Prints figures only; ``--picture`` writes photo | preview |
3.4 splats | 5.3 splats, labelled. The 3.4 screenshot uses the Standard view transform unless
``--filmic`` (3.4's default, which flattens the colours).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "scripts")]

import numpy as np  # noqa: E402

from addon_helpers import FAILING_JOB_MESSAGE, psnr  # noqa: E402

JOB_PACKAGES = ("PIL", "torch", "cv2", "OpenEXR")

# bpy 5.2: Open Workspace, the capture camera as scene camera, Preview Through Camera (blocking)
BPY52_BODY = r"""
import importlib
bg_mod = importlib.import_module(MODULE + ".pipeline.blender.gaussians")
cap_mod = importlib.import_module(MODULE + ".pipeline.blender.capture")
os.environ["POI_PYTHON"] = case["python"]
RESULT["bpy_version"] = list(bpy.app.version)
RESULT["open"] = sorted(bpy.ops.poi.open_workspace(directory=case["ws"]))
scene = bpy.context.scene
gobj = next(o for o in scene.objects if bg_mod.is_gaussian_object(o))
RESULT["n"] = bg_mod.num_gaussians(gobj)
cam = next(o for o in scene.objects if o.get("colmap_image_name", "").split(".")[0] == case["view"])
scene.camera = cam
cap_mod.apply_camera_resolution(scene, cam)
bpy.context.view_layer.update()
c, R, t = bg_mod.camera_from_blender(cam, scene)
RESULT["camera"] = [c.width, c.height, c.fx, c.fy, c.cx, c.cy]
t0 = time.monotonic()
RESULT["preview"] = sorted(bpy.ops.poi.preview_gaussians())
RESULT["preview_s"] = time.monotonic() - t0
img = bpy.data.images[bg_mod.PREVIEW_IMAGE_NAME]
px = np.empty(img.size[0] * img.size[1] * 4, np.float32)
img.pixels.foreach_get(px)
np.save(case["pixels"], px.reshape(img.size[1], img.size[0], 4)[::-1])  # top row first
"""

# bpy 5.3: the add-on's import (native GAUSSIAN_SPLAT cloud), the capture camera, an EEVEE render
BPY53_BODY = r"""
from mathutils import Matrix
native = importlib.import_module(MODULE + ".pipeline.blender.gaussians_native")
RESULT["bpy_version"] = list(bpy.app.version)
RESULT["native"] = native.has_native_splats()
RESULT["import"] = sorted(bpy.ops.poi.import_gaussians(filepath=case["ply"]))
scene = bpy.context.scene
gobj = bpy.context.active_object
RESULT["kind"] = [gobj.type, gobj.data.type]
p = case["params"]
data = bpy.data.cameras.new("cam")
data.lens, data.sensor_width, data.sensor_fit, data.shift_x, data.shift_y = (
    p["lens"], p["sensor_width"], p["sensor_fit"], p["shift_x"], p["shift_y"])
cam = bpy.data.objects.new("cam", data)
scene.collection.objects.link(cam)
cam.matrix_world = Matrix(case["matrix"])
r = scene.render
r.resolution_x, r.resolution_y, r.resolution_percentage = p["resolution_x"], p["resolution_y"], 100
scene.camera = cam
r.engine = "BLENDER_EEVEE"
scene.eevee.taa_render_samples = case["samples"]
r.film_transparent = True
scene.view_settings.view_transform = "Standard"
r.image_settings.file_format, r.image_settings.color_depth = "OPEN_EXR", "32"
r.filepath = case["exr"]
t0 = time.monotonic()
bpy.ops.render.render(write_still=True)
RESULT["render_s"] = time.monotonic() - t0
img = bpy.data.images.load(case["exr"])
px = np.empty(img.size[0] * img.size[1] * 4, np.float32)
img.pixels.foreach_get(px)
np.save(case["render"], px.reshape(img.size[1], img.size[0], 4)[::-1])
"""

# the zip installed into the process's user folder (BLENDER_USER_RESOURCES), as an artist installs it
ZIP_PRELUDE = r"""
import importlib, json, os, sys, time
import numpy as np
import bpy
case = json.loads(sys.argv[1])
RESULT = {}
bpy.ops.extensions.package_install_files(filepath=case["zip"], repo="user_default", enable_on_install=True)
MODULE = "bl_ext.user_default.poi_filter"
assert MODULE in bpy.context.preferences.addons, "the add-on did not enable"
for o in list(bpy.data.objects):
    bpy.data.objects.remove(o)
"""
EPILOGUE = r"""
RESULT["job_packages_loaded"] = sorted(m for m in JOB_PACKAGES if m in sys.modules)
print("RESULT " + json.dumps(RESULT), flush=True)
"""


def run_bpy(python: Path, body: str, case: dict, tmp: Path) -> dict:
    script = tmp / "script.py"
    script.write_text(ZIP_PRELUDE + f"JOB_PACKAGES = {JOB_PACKAGES!r}\n" + body + EPILOGUE)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "POI_PYTHON", "VIRTUAL_ENV")}
    env["BLENDER_USER_RESOURCES"] = str(tmp / "user")
    proc = subprocess.run([str(python), str(script), json.dumps(case)], env=env, capture_output=True, text=True,
                          timeout=1200, cwd=tmp)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        raise SystemExit(f"{python}: exit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    r = json.loads(lines[-1][7:])
    r["traceback"] = "Traceback" in proc.stderr
    return r


def reference(ply: Path, camera, view):
    """``pipeline.gaussians.render`` at the capture view's pose, RGBA (H, W, 4) in [0, 1]."""
    import torch

    from pipeline.gaussians.model import read_ply
    from pipeline.gaussians.render import render

    with torch.no_grad():
        out = render(read_ply(ply), camera, view.R, view.t, backend="cpu")
    return torch.cat([out["rgb"].clamp(0, 1), out["alpha"][..., None]], -1).numpy()


def window34(ws: Path, view_name: str, tmp: Path, standard: bool) -> dict:
    """The window test's script in Debian's Blender 3.4 under Xvfb; returns its RESULT and the
    screenshot's camera frame (BGR uint8) resized to the camera's size."""
    import cv2

    import test_blender_window as tbw

    blender = shutil.which("blender")
    if blender is None or shutil.which("Xvfb") is None or shutil.which("xdotool") is None:
        raise SystemExit("needs blender (Debian's 3.4), Xvfb and xdotool: scripts/setup_env.sh installs them")
    scripts = tmp / "scripts"
    (scripts / "addons").mkdir(parents=True)
    (scripts / "addons" / "poi_filter").symlink_to(ROOT, target_is_directory=True)  # the legacy add-on route
    site = next((ROOT / ".venv" / "lib").glob("python3*/site-packages"))
    modules = scripts / "addons" / "modules"
    modules.mkdir()
    for name in os.listdir(site):
        if name.split("-")[0].split(".")[0] in ("numpy", "pycolmap"):
            (modules / name).symlink_to(site / name)  # only these two importable in Blender
    failing = tmp / "failing_python"
    failing.write_text(f"#!/bin/sh\necho 'RuntimeError: {FAILING_JOB_MESSAGE}' >&2\nexit 1\n")
    failing.chmod(0o755)
    names = {k: str(tmp / k) for k in ("ready", "shot_done", "failed", "done")}
    wargs = dict(names, model=str(ws / "capture" / "colmap"), ply=str(ws / "gaussians" / "model.ply"),
                 view=view_name + ".png", pixels=str(tmp / "preview.npy"), failing_python=str(failing),
                 failing_timer_python=str(failing), failing_message=FAILING_JOB_MESSAGE)
    text = tbw.GAUSSIAN_WINDOW_SCRIPT.replace('"/cameras.txt"', '"/cameras.bin"')  # the demo's model is binary
    if standard:  # Standard view transform; no header, gizmo or toolbar over the camera frame
        text = text.replace('        space.shading.type = "RENDERED"\n', '        space.shading.type = "RENDERED"\n'
                            '        scene.view_settings.view_transform = "Standard"\n'
                            '        space.show_region_header = False\n        space.show_gizmo = False\n')
        assert "Standard" in text
    script = tmp / "gaussian_window.py"
    script.write_text(text)
    display = ":%d" % (150 + os.getpid() % 80)
    xvfb = subprocess.Popen(["Xvfb", display, "-screen", "0", "1600x1000x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    env = dict(os.environ, DISPLAY=display, BLENDER_USER_SCRIPTS=str(scripts), BLENDER_USER_CONFIG=str(tmp / "config"),
               LIBGL_ALWAYS_SOFTWARE="1", POI_PYTHON=str(ROOT / ".venv" / "bin" / "python"),
               POI_WINDOW_ARGS=json.dumps(wargs))
    env.pop("PYTHONPATH", None)
    console = tmp / "blender_console.txt"
    shot = tmp / "splats_window.png"
    proc = None
    t0 = time.monotonic()
    with open(console, "w") as log:
        try:
            time.sleep(1.0)
            proc = subprocess.Popen([blender, "--factory-startup", "-noaudio", "--window-geometry", "0", "0", "1600",
                                     "1000", "--python", str(script)], env=env, stdout=log, stderr=subprocess.STDOUT)
            deadline = time.time() + 900
            xenv = dict(os.environ, DISPLAY=display)
            time.sleep(5.0)
            for xy in (("600", "400"), ("700", "500")):  # Blender draws a new window on its first events
                subprocess.run(["xdotool", "mousemove", *xy], env=xenv, timeout=30)
                time.sleep(1.0)
            subprocess.run(["xdotool", "key", "Escape"], env=xenv, timeout=30)  # the first-run splash
            r = tbw._wait_for(Path(names["ready"]), proc, deadline, console)
            if "error" in r:
                raise SystemExit(r["error"])
            preview_s = time.monotonic() - t0
            x0, y0, x1, y1 = (max(int(round(v)), 0) for v in r["frame"])
            previous = None
            for _ in range(60):  # software GL: EEVEE compiles its shaders, then accumulates 8 samples
                time.sleep(5.0)
                tbw._screenshot(display, shot)
                frame = cv2.imread(str(shot))[y0:y1, x0:x1].astype(np.float32)
                if previous is not None and frame.mean() > 10 and np.abs(frame - previous).mean() < 0.5:
                    break
                previous = frame
            Path(names["shot_done"]).write_text("1")
            r["after"] = tbw._wait_for(Path(names["failed"]), proc, deadline, console)
            Path(names["done"]).write_text("1")
            proc.wait(timeout=60)
        finally:
            if proc is not None and proc.poll() is None:
                proc.kill()
            xvfb.terminate()
            xvfb.wait(timeout=30)
    w, h = r["camera"][:2]
    r["splats"] = cv2.resize(cv2.imread(str(shot))[y0:y1, x0:x1], (w, h), interpolation=cv2.INTER_AREA)
    r["preview_s"] = preview_s
    r["traceback"] = "Traceback" in console.read_text()
    return r


def main() -> None:
    import cv2
    import torch

    from build_extension import build_extension
    from pipeline.core.camera import PinholeCamera, blender_matrix_from_pose, blender_params_from_pinhole
    from pipeline.core.capture import read_capture_json
    from pipeline.core.color import linear_to_srgb

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workspace", required=True, type=Path)
    ap.add_argument("--view", default="map_017", help="a capture view's name (capture/capture.json)")
    ap.add_argument("--picture", type=Path, help="write photo | preview | splats here (JPEG)")
    ap.add_argument("--samples", type=int, default=64, help="EEVEE samples of the 5.3 render")
    ap.add_argument("--filmic", action="store_true", help="3.4 screenshot with the default Filmic view transform")
    ap.add_argument("--skip-window", action="store_true")
    ap.add_argument("--skip-bpy53", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(1)
    ws = a.workspace.resolve()
    ply = ws / "gaussians" / "model.ply"
    view = next(v for v in read_capture_json(ws / "capture" / "capture.json").views if v.name == a.view)
    image = Path(view.image_path) if view.image_path else Path("images") / f"{a.view}.png"
    photo = cv2.imread(str(image if image.is_absolute() else ws / "capture" / image))[..., ::-1] / 255.0
    tmp = Path(tempfile.mkdtemp(prefix="bench_gaussian_demo_"))
    zip_path = build_extension(tmp / "dist")
    panels = [(f"photo ({a.view})", photo)]
    want = reference(ply, view.camera, view)
    print(f"workspace {ws}, view {a.view} ({view.camera.width}x{view.camera.height}); "
          f"run.py renderer vs photo {psnr(want[..., :3], photo):.2f} dB")

    py52 = ROOT / ".venv-bpy52" / "bin" / "python"
    (tmp / "b52").mkdir()
    case = {"zip": str(zip_path), "ws": str(ws), "view": a.view, "python": str(ROOT / ".venv" / "bin" / "python"),
            "pixels": str(tmp / "b52" / "preview.npy")}
    r = run_bpy(py52, BPY52_BODY, case, tmp / "b52")
    got = np.load(case["pixels"])
    ref = reference(ply, PinholeCamera(*r["camera"]), view)
    print(f"bpy {'.'.join(map(str, r['bpy_version']))} (clean, zip): {r['n']} Gaussians, Open Workspace {r['open']}, "
          f"preview {r['preview']} {r['preview_s']:.1f} s; vs run.py renderer {psnr(got, ref):.2f} dB (RGBA), "
          f"vs photo {psnr(got[..., :3], photo):.2f} dB; job packages loaded {r['job_packages_loaded']}, "
          f"traceback {r['traceback']}")
    panels.append(("Preview Through Camera", got[..., :3]))

    if not a.skip_window:
        (tmp / "w34").mkdir()
        r = window34(ws, a.view, tmp / "w34", standard=not a.filmic)
        got34 = np.load(tmp / "w34" / "preview.npy")
        ref = reference(ply, PinholeCamera(*r["camera"]), view)
        splats = r["splats"][..., ::-1] / 255.0
        after = r["after"]
        print(f"blender 3.4 window: preview {r['preview']} error {r['preview_error']!r} ({r['preview_s']:.0f} s to "
              f"ready); vs run.py renderer {psnr(got34, ref):.2f} dB (RGBA), vs photo {psnr(got34[..., :3], photo):.2f} dB; "
              f"splat display ({'Filmic' if a.filmic else 'Standard'}) vs photo {psnr(splats, photo):.2f} dB, "
              f"correlation {np.corrcoef(splats.ravel(), photo.ravel())[0, 1]:.3f}; points {after.get('points_display')}, "
              f"failing job shown {FAILING_JOB_MESSAGE in after.get('failed_error', '')}; traceback {r['traceback']}")
        panels.append(("3.4 splats (EEVEE viewport)", splats))

    py53 = ROOT / ".venv-bpy53" / "bin" / "python"
    if not a.skip_bpy53 and py53.is_file():
        (tmp / "b53").mkdir()
        p = blender_params_from_pinhole(view.camera)
        case = {"zip": str(zip_path), "ply": str(ply), "samples": a.samples, "exr": str(tmp / "b53" / "eevee.exr"),
                "render": str(tmp / "b53" / "eevee.npy"), "matrix": blender_matrix_from_pose(view.R, view.t).tolist(),
                "params": {k: getattr(p, k) for k in ("lens", "sensor_width", "sensor_fit", "shift_x", "shift_y",
                                                      "resolution_x", "resolution_y")}}
        r = run_bpy(py53, BPY53_BODY, case, tmp / "b53")
        got = np.load(case["render"])
        alpha = got[..., 3:]
        shown = linear_to_srgb(np.clip(got[..., :3] / np.maximum(alpha, 1e-6), 0, 1)) * alpha  # display values on black
        print(f"bpy {'.'.join(map(str, r['bpy_version']))} native splats {r['kind']}: EEVEE {a.samples} samples "
              f"{r['render_s']:.0f} s; vs photo {psnr(shown, photo):.2f} dB, vs run.py renderer "
              f"{psnr(shown, want[..., :3]):.2f} dB (alpha {psnr(alpha, want[..., 3:]):.2f} dB)")
        panels.append(("5.3 native splats (EEVEE)", shown))

    if a.picture:
        row = []
        for label, img in panels:
            img = cv2.cvtColor(np.round(np.clip(img, 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
            bar = np.full((26, img.shape[1], 3), 255, np.uint8)
            cv2.putText(bar, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
            row += [np.concatenate([bar, img], 0), np.full((img.shape[0] + 26, 4, 3), 255, np.uint8)]
        cv2.imwrite(str(a.picture), np.concatenate(row[:-1], 1), [cv2.IMWRITE_JPEG_QUALITY, 88])
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
