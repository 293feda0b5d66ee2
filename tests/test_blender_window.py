"""The artist's path in a real Blender window: Debian's Blender 3.4 (the GUI Blender these machines
run) opens a window under Xvfb, enables the add-on the legacy way (the package in the user scripts'
addons folder, its two Blender-side packages numpy and pycolmap in addons/modules, which
Blender puts on sys.path), imports ../shared/data/maupertuis through the operator, samples novel cameras, opens a
small workspace, shows the PoI sidebar and saves a screenshot under the test's tmp folder.
Skipped with a reason where no blender binary or no Xvfb exists (scripts/setup_env.sh installs
both where apt is available)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest

from addon_helpers import ROOT, make_small_workspace

pytestmark = pytest.mark.slow  # end to end: left out of `scripts/test.sh --quick`

# What both window scripts define: a log line the test reads, and the window's 3D view.
WINDOW_HELPERS = r"""

def log(msg):
    print("POI-WINDOW " + msg, flush=True)


def view3d():
    for window in bpy.context.window_manager.windows:
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                return window, area
    return None, None
"""


WINDOW_SCRIPT = r"""
import json, os, sys, traceback
import bpy, addon_utils

args = json.loads(os.environ["POI_WINDOW_ARGS"])
state = {"step": 0}
RESULT = {}

""" + WINDOW_HELPERS + r"""


def step():
    try:
        return _step()
    except Exception:
        traceback.print_exc()
        RESULT["error"] = traceback.format_exc()
        open(args["ready"], "w").write(json.dumps(RESULT))
        return None


def _step():
    s = state["step"]
    state["step"] += 1
    if s == 0:
        mod = addon_utils.enable("poi_filter", default_set=True, handle_error=None)
        RESULT["enabled"] = mod is not None
        for o in list(bpy.data.objects):
            bpy.data.objects.remove(o)
        window, area = view3d()
        with bpy.context.temp_override(window=window, area=area):  # the file browser with the import options
            RESULT["browser"] = sorted(bpy.ops.poi.import_colmap("INVOKE_DEFAULT"))
        open(args["browser"], "w").write("1")
        return 0.5
    if s == 1:
        if not os.path.exists(args["browser_done"]):
            state["step"] = 1
            return 0.5
        RESULT["import"] = sorted(bpy.ops.poi.import_colmap(filepath=args["model"] + "/cameras.txt"))
        RESULT["sample"] = sorted(bpy.ops.poi.novel_sample())
        scene = bpy.context.scene
        RESULT["sampled"] = sum(1 for o in scene.objects if o.get("poi_role") == "novel")
        return 0.5
    if s == 2:
        RESULT["workspace"] = sorted(bpy.ops.poi.open_workspace(directory=args["workspace"]))
        scene = bpy.context.scene
        cams = [o for o in scene.objects if o.type == "CAMERA"]
        novel = [o for o in cams if o.get("poi_role") == "novel"]
        coll = bpy.data.collections.get("PoI Novel Cameras")
        RESULT["cameras"] = len(cams)
        RESULT["capture_cameras"] = sum(1 for o in cams if o.get("poi_role") == "colmap_camera")
        RESULT["novel"] = len(novel)
        RESULT["novel_collection"] = coll is not None and len(coll.all_objects)
        RESULT["exr_paths"] = sorted(str(o.get("poi_exr_path", "")) for o in novel)
        RESULT["images"] = sorted(i.name for i in bpy.data.images)
        RESULT["gaussians"] = [o.name for o in scene.objects if "Gaussians" in o.name]
        RESULT["results"] = json.loads(scene.get("poi_results", "{}")).get("summary", {})
        for o in bpy.context.view_layer.objects:
            o.select_set(False)
        novel[0].select_set(True)
        bpy.context.view_layer.objects.active = novel[0]
        window, area = view3d()
        space = area.spaces.active
        space.show_region_ui = True
        space.region_3d.view_perspective = "CAMERA"
        scene.camera = novel[0]
        with bpy.context.temp_override(window=window, area=area):
            RESULT["compositor"] = sorted(bpy.ops.poi.open_exr_in_compositor())
            RESULT["inspect"] = sorted(bpy.ops.poi.inspect_exr())
        RESULT["summary"] = scene.poi_exr.summary
        scene.poi_novel_views.strategy = "auto"  # the screenshot shows the fields auto may use (every strategy's)
        RESULT["gap_factor"] = round(scene.poi_novel_views.gap_factor, 6)
        RESULT["openexr_loaded"] = sys.modules.get("OpenEXR") is not None
        for a in window.screen.areas:
            a.tag_redraw()
        return 1.0
    if s == 3:  # Open in Compositor switched to the Compositing workspace: the test takes its picture
        window = bpy.context.window_manager.windows[0]
        RESULT["compositor_workspace"] = window.workspace.name
        RESULT["compositor_editors"] = sum(1 for a in window.screen.areas if a.type == "NODE_EDITOR"
                                           and a.spaces.active.tree_type == "CompositorNodeTree")
        RESULT["backdrop_zoom"] = [[a.width, a.height, a.spaces.active.backdrop_zoom] for a in window.screen.areas
                                   if a.type == "NODE_EDITOR"]
        open(args["compositor"], "w").write("1")
        return 0.5
    if s == 4:  # the View menu: the compositor shows the heat map at once, no button pressed
        if not os.path.exists(args["compositor_done"]):
            state["step"] = 4
            return 0.5
        scene = bpy.context.scene
        scene.poi_exr.view = "Error Heat Map"
        RESULT["shown_after_menu"] = sorted({l.from_socket.name for l in scene.node_tree.links
                                             if l.to_node.bl_idname == "CompositorNodeViewer"})
        return 2.0
    if s == 5:
        open(args["heat"], "w").write("1")
        return 0.5
    if s == 6:  # back to the Layout workspace for the sidebar's pictures
        if not os.path.exists(args["heat_done"]):
            state["step"] = 6
            return 0.5
        window = bpy.context.window_manager.windows[0]
        window.workspace = bpy.data.workspaces["Layout"]
        return 1.5
    if s == 7:
        window, area = view3d()  # the sidebar's place once it has been drawn
        for a in window.screen.areas:
            a.tag_redraw()
        if state.setdefault("drawn", 0) < 1:  # one more round: the restored screen draws its sidebar first
            state["drawn"] += 1
            state["step"] = 7
            return 1.0
        ui = next(r for r in area.regions if r.type == "UI")
        RESULT["sidebar"] = [window.x + ui.x + ui.width // 2, window.height - (ui.y + ui.height // 2),
                             window.x + ui.x + ui.width - 10, window.height - (ui.y + ui.height)]
        RESULT["sidebar_width"] = ui.width
        RESULT["window"] = [window.width, window.height]
        open(args["ready"], "w").write(json.dumps(RESULT))
        log("ready")
        return 0.5
    if os.path.exists(args["done"]):
        log("quit")
        sys.stdout.flush()
        os._exit(0)  # Blender 3.4 may crash in its shutdown with pycolmap loaded (see test_extension)
    return 0.5


bpy.app.timers.register(step, first_interval=1.0)
"""


def _xvfb_and_blender():
    blender = shutil.which("blender")
    if blender is None:
        pytest.skip("no `blender` executable (Debian's blender 3.4: scripts/setup_env.sh installs it)")
    if shutil.which("Xvfb") is None:
        pytest.skip("no Xvfb (apt-get install xvfb; scripts/setup_env.sh installs it)")
    return blender


def _screenshot(display: str, path: Path) -> bool:
    env = dict(os.environ, DISPLAY=display)
    for cmd in (["import", "-window", "root", str(path)], ["xwd", "-root", "-silent", "-out", str(path) + ".xwd"]):
        if shutil.which(cmd[0]) is None:
            continue
        subprocess.run(cmd, env=env, capture_output=True, timeout=60)
        if path.is_file() or Path(str(path) + ".xwd").is_file():
            return True
    return False


def _differ(a: Path, b: Path) -> bool:
    """Whether two screenshots differ visibly: over 5000 pixels changed by more than 40 of 255."""
    import cv2
    import numpy as np

    x, y = cv2.imread(str(a)), cv2.imread(str(b))
    if x is None or y is None or x.shape != y.shape:
        return False
    return int((np.abs(x.astype(np.int16) - y.astype(np.int16)).max(axis=2) > 40).sum()) > 5000


def _switch_sidebar_to_poi(display: str, x: int, y: int, tabs_x: int, top: int) -> None:
    """Close the first-run splash and click the sidebar's PoI tab (the fourth, after Item, Tool
    and View; about 150 px below the region's top at the default UI scale): Blender 3.4's Python
    cannot choose the tab."""
    if shutil.which("xdotool") is None:
        return
    env = dict(os.environ, DISPLAY=display)
    subprocess.run(["xdotool", "mousemove", "700", "500"], env=env, timeout=30)
    subprocess.run(["xdotool", "key", "Escape"], env=env, timeout=30)  # the first-run splash
    time.sleep(0.5)
    # hover first: Blender takes a click only in the region the pointer has been seen in
    subprocess.run(["xdotool", "mousemove", str(tabs_x), str(top + 153)], env=env, timeout=30)
    time.sleep(1.0)
    subprocess.run(["xdotool", "click", "1"], env=env, timeout=30)
    time.sleep(1.0)
    subprocess.run(["xdotool", "mousemove", str(x), str(y)], env=env, timeout=30)
    time.sleep(0.5)


@pytest.mark.blender_binary
@pytest.mark.slow
def test_real_window_import_sample_open_workspace_screenshot(tmp_path, maupertuis):
    blender = _xvfb_and_blender()
    ws = make_small_workspace(tmp_path / "ws", maupertuis)
    scripts = tmp_path / "scripts"
    addon = scripts / "addons" / "poi_filter"
    addon.mkdir(parents=True)
    sys.path.insert(0, str(ROOT / "scripts"))
    from build_extension import build_extension

    zipfile.ZipFile(build_extension(tmp_path / "dist", wheels=False)).extractall(addon)
    # the legacy route: numpy and pycolmap (the only Blender-side packages) in <scripts>/addons/modules,
    # as `pip install --target <scripts>/addons/modules numpy==1.26.4 pycolmap==4.2.1` puts them
    site = next((ROOT / ".venv" / "lib").glob("python3*/site-packages"))
    modules = scripts / "addons" / "modules"
    modules.mkdir()
    for name in os.listdir(site):
        if name.split("-")[0].split(".")[0] in ("numpy", "pycolmap"):
            src = site / name
            (shutil.copytree if src.is_dir() else shutil.copy2)(src, modules / name)
    display = ":%d" % (90 + os.getpid() % 100)
    xvfb = subprocess.Popen(["Xvfb", display, "-screen", "0", "1600x1000x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ready, done = tmp_path / "ready.json", tmp_path / "done"
    browser, browser_done = tmp_path / "browser", tmp_path / "browser_done"
    shots = {k: tmp_path / k for k in ("compositor", "compositor_done", "heat", "heat_done")}
    env = dict(os.environ, DISPLAY=display, BLENDER_USER_SCRIPTS=str(scripts),
               BLENDER_USER_CONFIG=str(tmp_path / "config"), LIBGL_ALWAYS_SOFTWARE="1",
               POI_PYTHON=str(ROOT / ".venv" / "bin" / "python"),
               POI_WINDOW_ARGS=json.dumps({"model": str(maupertuis / "reconstruction"), "workspace": str(ws),
                                           "ready": str(ready), "done": str(done),
                                           "browser": str(browser), "browser_done": str(browser_done),
                                           **{k: str(v) for k, v in shots.items()}}))
    script = tmp_path / "window.py"
    script.write_text(WINDOW_SCRIPT)
    log = open(tmp_path / "blender_console.txt", "w")
    proc = None
    try:
        time.sleep(1.0)
        proc = subprocess.Popen([blender, "--factory-startup", "-noaudio", "--window-geometry", "0", "0", "1600",
                                 "1000", "--python", str(script)], env=env, stdout=log, stderr=subprocess.STDOUT)
        deadline = time.time() + 240
        while not browser.is_file() and time.time() < deadline and proc.poll() is None:
            time.sleep(0.5)
        if shutil.which("xdotool") is not None:  # Blender draws a new window on its first events
            for xy in (("600", "400"), ("700", "500"), ("800", "450")):
                subprocess.run(["xdotool", "mousemove", *xy], env=dict(os.environ, DISPLAY=display), timeout=30)
                time.sleep(1.0)
        time.sleep(2.0)
        _screenshot(display, tmp_path / "blender_file_browser.png")
        if shutil.which("xdotool") is not None:
            subprocess.run(["xdotool", "key", "Escape"], env=dict(os.environ, DISPLAY=display), timeout=30)
        browser_done.write_text("1")
        # Open in Compositor's workspace (Overlay), then the heat map the View menu switched to
        for signal, picture, answer in (("compositor", "blender_compositor.png", "compositor_done"),
                                        ("heat", "blender_compositor_heat.png", "heat_done")):
            while not shots[signal].is_file() and time.time() < deadline and proc.poll() is None:
                time.sleep(0.5)
            if shutil.which("xdotool") is not None:  # events make Blender redraw the new screen
                for xy in (("700", "450"), ("800", "500")):
                    subprocess.run(["xdotool", "mousemove", *xy], env=dict(os.environ, DISPLAY=display), timeout=30)
                    time.sleep(1.0)
            time.sleep(1.5)
            _screenshot(display, tmp_path / picture)
            shots[answer].write_text("1")
        while not ready.is_file() and time.time() < deadline and proc.poll() is None:
            time.sleep(0.5)
        assert ready.is_file(), f"Blender ended or timed out (exit {proc.poll()}):\n" + \
            (tmp_path / "blender_console.txt").read_text()[-4000:]
        time.sleep(1.0)
        r = json.loads(ready.read_text())
        if "sidebar" in r:
            _switch_sidebar_to_poi(display, *r["sidebar"])
        time.sleep(2.0)
        shot = tmp_path / "blender_window.png"
        assert _screenshot(display, shot), "no screenshot tool (imagemagick's import or xwd)"
        if shutil.which("xdotool") is not None and "sidebar" in r:  # the lower panels too
            xenv = dict(os.environ, DISPLAY=display)
            for clicks, picture in (("12", "blender_window_middle.png"), ("30", "blender_window_lower.png")):
                subprocess.run(["xdotool", "click", "--repeat", clicks, "--delay", "50", "5"], env=xenv, timeout=60)
                time.sleep(1.5)
                _screenshot(display, tmp_path / picture)
        done.write_text("1")
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
        xvfb.terminate()
        xvfb.wait(timeout=30)
        log.close()
    console = (tmp_path / "blender_console.txt").read_text()
    print(f"screenshot: {shot}\nconsole: {tmp_path / 'blender_console.txt'}")
    assert "error" not in r, r.get("error")
    assert r["browser"] == ["RUNNING_MODAL"], r
    assert r["enabled"] and r["import"] == ["FINISHED"] and r["sample"] == ["FINISHED"] and r["sampled"] > 0, r
    assert r["workspace"] == ["FINISHED"], r
    assert r["capture_cameras"] == 8 and r["novel"] == 3 and r["novel_collection"] == 3, r  # 4 imported + 4 loaded
    assert [Path(p).name for p in r["exr_paths"]] == ["novel_0000.exr", "novel_0001.exr", "novel_0002.exr"], r
    assert all(Path(p).is_file() and Path(p).parent == ws / "novel" / "exr" for p in r["exr_paths"]), r
    assert {"00.jpg", "01.jpg", "02.jpg", "03.jpg"} <= set(r["images"]), r["images"]
    assert r["gaussians"] and r["results"]["median_translation_cm"] == 3.25, r
    assert r["compositor"] == ["FINISHED"] and r["inspect"] == ["FINISHED"] and "POI" in r["summary"], r
    # Open in Compositor brings the Compositing workspace; the View menu relinks the backdrop's Viewer
    assert r["compositor_workspace"] == "Compositing" and r["compositor_editors"] >= 1, r
    assert r["shown_after_menu"] == ["Error Heat Map"], r
    assert r["backdrop_zoom"] and all(zoom > 5 for *_, zoom in r["backdrop_zoom"]), r  # the 64x36 EXR fills it
    assert _differ(tmp_path / "blender_compositor.png", tmp_path / "blender_compositor_heat.png"), \
        f"the compositor's picture did not change with the View menu: {r}"
    assert not r["openexr_loaded"], r
    assert r["gap_factor"] == 3.0, r  # the auto strategy in Blender 3.4's enum, its default from the schema
    assert "Traceback" not in console, console[-4000:]
    assert shot.is_file() and shot.stat().st_size > 10000


MISSING_SCRIPT = r"""
import sys, json
import bpy, addon_utils
mod = addon_utils.enable("poi_filter", default_set=True, handle_error=None)
prefs = sys.modules["poi_filter.addon.preferences"]
print("RESULT " + json.dumps({"enabled": mod is not None, "problems": prefs.dependency_problems(),
                              "panels": sorted(n for n in dir(bpy.types) if n.startswith("POI_PT_"))}), flush=True)
"""


@pytest.mark.blender_binary
def test_missing_packages_are_a_preferences_message_not_an_enable_traceback(tmp_path):
    """Blender 3.4's own Python has neither numpy nor pycolmap: the add-on still enables, leaves the
    UI that needs them out, and its preferences name what is missing."""
    blender = shutil.which("blender")
    if blender is None:
        pytest.skip("no `blender` executable (Debian's blender 3.4: scripts/setup_env.sh installs it)")
    probe = subprocess.run([blender, "-b", "--factory-startup", "--python-expr", "import numpy"],
                           capture_output=True, text=True, timeout=120)
    if "No module named 'numpy'" not in probe.stdout + probe.stderr:
        pytest.skip("this Blender's Python has numpy: nothing is missing")
    addon = tmp_path / "scripts" / "addons" / "poi_filter"
    addon.parent.mkdir(parents=True)
    addon.symlink_to(ROOT, target_is_directory=True)
    script = tmp_path / "missing.py"
    script.write_text(MISSING_SCRIPT)
    env = dict(os.environ, BLENDER_USER_SCRIPTS=str(tmp_path / "scripts"), BLENDER_USER_CONFIG=str(tmp_path / "cfg"))
    proc = subprocess.run([blender, "-b", "--factory-startup", "-noaudio", "--python-exit-code", "1", "-P", str(script)],
                          env=env, capture_output=True, text=True, timeout=300)
    out = proc.stdout + proc.stderr
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, out[-3000:]
    r = json.loads(lines[-1][7:])
    assert r["enabled"], r
    assert any("'numpy'" in p for p in r["problems"]) and any("'pycolmap'" in p for p in r["problems"]), r
    assert "POI_PT_refine" in r["panels"] and "POI_PT_capture" not in r["panels"], r
    assert "Traceback" not in out, out[-3000:]


# ---------------------------------------------------------------- Gaussians through a capture camera

GAUSSIAN_WINDOW_SCRIPT = r"""
import json, os, sys, traceback
import bpy, addon_utils
import numpy as np

args = json.loads(os.environ["POI_WINDOW_ARGS"])
state = {"step": 0, "waited": 0}
RESULT = {}

""" + WINDOW_HELPERS + r"""


def finish(name):
    open(args[name], "w").write(json.dumps(RESULT))
    log(name)


def step():
    try:
        return _step()
    except Exception:
        traceback.print_exc()
        RESULT["error"] = traceback.format_exc()
        finish("ready")
        return None


def camera_frame(window, area, cam):
    # the camera frame's corners in screen pixels (x right, y down): where the splats are drawn
    from bpy_extras.view3d_utils import location_3d_to_region_2d
    region = next(r for r in area.regions if r.type == "WINDOW")
    rv3d = area.spaces.active.region_3d
    pts = [location_3d_to_region_2d(region, rv3d, cam.matrix_world @ v)
           for v in cam.data.view_frame(scene=bpy.context.scene)]
    xs = [window.x + region.x + p.x for p in pts]
    ys = [window.height - (region.y + p.y) for p in pts]
    return [min(xs), min(ys), max(xs), max(ys)]


def _step():
    s = state["step"]
    state["step"] += 1
    gmod = sys.modules.get("poi_filter.pipeline.blender.gaussians")
    if s == 0:
        RESULT["enabled"] = addon_utils.enable("poi_filter", default_set=True, handle_error=None) is not None
        gmod = sys.modules["poi_filter.pipeline.blender.gaussians"]
        for o in list(bpy.data.objects):
            bpy.data.objects.remove(o)
        scene = bpy.context.scene
        RESULT["import"] = sorted(bpy.ops.poi.import_colmap(filepath=args["model"] + "/cameras.txt"))
        RESULT["gaussians"] = sorted(bpy.ops.poi.import_gaussians(filepath=args["ply"]))
        gobj = bpy.context.active_object
        RESULT["display"] = list(gmod.display_state(gobj))
        cam = next(o for o in scene.objects if o.get("colmap_image_name") == args["view"])
        scene.camera = cam
        RESULT["camera_name"] = cam.name
        window, area = view3d()
        space = area.spaces.active
        space.show_region_ui = False
        space.show_region_toolbar = False
        space.overlay.show_overlays = False
        space.region_3d.view_perspective = "CAMERA"
        region = next(r for r in area.regions if r.type == "WINDOW")
        with bpy.context.temp_override(window=window, area=area, region=region):
            bpy.ops.view3d.view_center_camera()
            RESULT["preview"] = sorted(bpy.ops.poi.preview_gaussians("INVOKE_DEFAULT"))  # the UI's modal job
        return 0.5
    scene = bpy.context.scene
    window, area = view3d()
    space = area.spaces.active
    cam = scene.camera
    if s == 1:  # wait for the job; the operator loads the image when it ends
        img = bpy.data.images.get(gmod.PREVIEW_IMAGE_NAME)
        if (img is None or not img.has_data) and state["waited"] < 600:
            state["waited"] += 1
            state["step"] = 1
            return 0.5
        RESULT["preview_error"] = gmod.last_preview_error(scene)
        RESULT["background_is_preview"] = bool(cam.data.show_background_images and img is not None
                                               and any(b.image == img for b in cam.data.background_images))
        px = np.empty(img.size[0] * img.size[1] * 4, np.float32)
        img.pixels.foreach_get(px)
        np.save(args["pixels"], px.reshape(img.size[1], img.size[0], 4)[::-1])  # top row first
        c, R, t = gmod.camera_from_blender(cam, scene)  # the view the preview rendered
        RESULT["camera"] = [c.width, c.height, c.fx, c.fy, c.cx, c.cy]
        # the splats alone through the capture camera: no photo or preview behind, black world, EEVEE
        cam.data.show_background_images = False
        if scene.world is None:
            scene.world = bpy.data.worlds.new("World")
        scene.world.use_nodes = False
        scene.world.color = (0.0, 0.0, 0.0)
        scene.render.engine = "BLENDER_EEVEE"
        scene.eevee.taa_samples = 8
        space.shading.type = "RENDERED"
        region = next(r for r in area.regions if r.type == "WINDOW")
        with bpy.context.temp_override(window=window, area=area, region=region):
            bpy.ops.view3d.view_center_camera()
        for a in window.screen.areas:
            a.tag_redraw()
        return 1.0
    if s == 2:
        RESULT["frame"] = camera_frame(window, area, cam)
        finish("ready")
        return 0.5
    if s == 3:  # the test took the splat screenshot: points, then a failing job
        if not os.path.exists(args["shot_done"]):
            state["step"] = 3
            return 0.5
        gobj = next(o for o in scene.objects if gmod.is_gaussian_object(o))
        gobj.poi_gaussian_splats, gobj.poi_gaussian_size = False, 2.0  # the Gaussians panel's fields
        space.shading.type = "SOLID"  # EEVEE before 4.2 draws no point clouds; Solid (and Cycles) does
        RESULT["points_display"] = list(gmod.display_state(gobj))
        # the path Novel Views > Next takes in the UI (a timer loads the result), its job failing
        os.environ["POI_PYTHON"] = args["failing_timer_python"]
        gmod.preview_through_camera(scene, gobj, cam)
        state["waited"] = 0
        return 1.0
    if s == 4:
        if not gmod.last_preview_error(scene) and state["waited"] < 120:
            state["waited"] += 1
            state["step"] = 4
            return 0.5
        RESULT["timer_error"] = gmod.last_preview_error(scene)
        os.environ["POI_PYTHON"] = args["failing_python"]  # the button's modal job, failing
        with bpy.context.temp_override(window=window, area=area):
            RESULT["failing_preview"] = sorted(bpy.ops.poi.preview_gaussians("INVOKE_DEFAULT"))
        state["waited"] = 0
        return 1.0
    if s == 5:
        if args["failing_message"] not in gmod.last_preview_error(scene) and state["waited"] < 120:
            state["waited"] += 1
            state["step"] = 5
            return 0.5
        RESULT["failed_error"] = gmod.last_preview_error(scene)
        # the operator's report, as the Info editor lists it
        info = next(a for a in window.screen.areas if a.type != "VIEW_3D")
        old = info.type
        info.type = "INFO"
        with bpy.context.temp_override(window=window, area=info, region=info.regions[-1]):
            bpy.ops.info.select_all(action="SELECT")
            bpy.ops.info.report_copy()
        RESULT["info_log"] = bpy.context.window_manager.clipboard
        info.type = old
        space.show_region_ui = True
        for a in window.screen.areas:
            a.tag_redraw()
        return 1.0
    if s == 6:
        ui = next(r for r in area.regions if r.type == "UI")
        RESULT["sidebar"] = [window.x + ui.x + ui.width // 2, window.height - (ui.y + ui.height // 2),
                             window.x + ui.x + ui.width - 10, window.height - (ui.y + ui.height)]
        finish("failed")
        return 0.5
    if os.path.exists(args["done"]):
        log("quit")
        sys.stdout.flush()
        os._exit(0)
    return 0.5


bpy.app.timers.register(step, first_interval=1.0)
"""


def _train_small_maupertuis_model(maupertuis: Path, out: Path) -> Path:
    """A 3DGS model of Maupertuis trained briefly on its four photos (300 iterations at 128 px: about
    30 s on one core): enough to look like the photos through their cameras."""
    from pipeline.gaussians.model import write_ply
    from pipeline.gaussians.config import TrainConfig
    from pipeline.gaussians.train import train_gaussians
    from pipeline.io import colmap as colmap_io

    capture, _ = colmap_io.read_model(maupertuis / "reconstruction", image_dir=maupertuis / "images")
    config = TrainConfig.for_iterations(300, max_side=128, sh_degree=0, backend="cpu", num_threads=1,
                                        max_gaussians=30000, exposure=False, densify_from=5, densify_every=20)
    model, _, _ = train_gaussians(capture, config)
    return write_ply(out, model)


def _wait_for(path: Path, proc, deadline: float, console: Path) -> dict:
    while not path.is_file() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.5)
    assert path.is_file(), f"Blender ended or timed out (exit {proc.poll()}):\n" + console.read_text()[-4000:]
    time.sleep(0.5)
    return json.loads(path.read_text())


@pytest.mark.blender_binary
@pytest.mark.slow
def test_real_window_gaussian_preview_and_splats_through_a_capture_camera(tmp_path, maupertuis):
    """Blender 3.4's window: import Maupertuis and a Gaussian model of it, look through the capture
    camera of 00.jpg, press Preview Through Camera (the modal job, as an artist does): the preview
    Image equals the pipeline's render of that COLMAP view (PSNR >= 40 dB); the splat display is
    screenshotted through the camera and resembles the photo; then point display, and failing jobs
    of the Next path (a timer) and of the button (modal): their messages in the Info log and the
    Gaussians panel."""
    import cv2
    import numpy as np
    import torch

    from addon_helpers import FAILING_JOB_MESSAGE, psnr
    from pipeline.core.camera import PinholeCamera
    from pipeline.gaussians.model import read_ply
    from pipeline.gaussians.render import render
    from pipeline.io import colmap as colmap_io

    blender = _xvfb_and_blender()
    ply = _train_small_maupertuis_model(maupertuis, tmp_path / "maupertuis_gaussians.ply")
    scripts = tmp_path / "scripts"
    addon = scripts / "addons" / "poi_filter"
    addon.parent.mkdir(parents=True)
    addon.symlink_to(ROOT, target_is_directory=True)  # the working tree (the zip route: the test above)
    site = next((ROOT / ".venv" / "lib").glob("python3*/site-packages"))
    modules = scripts / "addons" / "modules"
    modules.mkdir()
    for name in os.listdir(site):
        if name.split("-")[0].split(".")[0] in ("numpy", "pycolmap"):
            (modules / name).symlink_to(site / name)  # only these two importable in Blender
    timer_message = "the timer job failed too (test job)"
    failing, failing_timer = tmp_path / "failing_python", tmp_path / "failing_timer_python"
    for path, message in ((failing, FAILING_JOB_MESSAGE), (failing_timer, timer_message)):
        path.write_text(f"#!/bin/sh\necho 'RuntimeError: {message}' >&2\nexit 1\n")
        path.chmod(0o755)
    names = {k: str(tmp_path / k) for k in ("ready", "shot_done", "failed", "done")}
    wargs = dict(names, model=str(maupertuis / "reconstruction"), ply=str(ply), view="00.jpg",
                 pixels=str(tmp_path / "preview.npy"), failing_python=str(failing),
                 failing_timer_python=str(failing_timer), failing_message=FAILING_JOB_MESSAGE)
    display = ":%d" % (90 + (os.getpid() + 37) % 100)
    xvfb = subprocess.Popen(["Xvfb", display, "-screen", "0", "1600x1000x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    env = dict(os.environ, DISPLAY=display, BLENDER_USER_SCRIPTS=str(scripts),
               BLENDER_USER_CONFIG=str(tmp_path / "config"), LIBGL_ALWAYS_SOFTWARE="1",
               POI_PYTHON=str(ROOT / ".venv" / "bin" / "python"), POI_WINDOW_ARGS=json.dumps(wargs))
    env.pop("PYTHONPATH", None)
    script = tmp_path / "gaussian_window.py"
    script.write_text(GAUSSIAN_WINDOW_SCRIPT)
    console = tmp_path / "blender_console.txt"
    log = open(console, "w")
    proc = None
    shot, shot_failed = tmp_path / "gaussian_splats_window.png", tmp_path / "gaussian_failed_panel.png"
    try:
        time.sleep(1.0)
        proc = subprocess.Popen([blender, "--factory-startup", "-noaudio", "--window-geometry", "0", "0", "1600",
                                 "1000", "--python", str(script)], env=env, stdout=log, stderr=subprocess.STDOUT)
        deadline = time.time() + 420
        xenv = dict(os.environ, DISPLAY=display)
        if shutil.which("xdotool") is not None:  # Blender draws a new window on its first events
            time.sleep(5.0)
            for xy in (("600", "400"), ("700", "500")):
                subprocess.run(["xdotool", "mousemove", *xy], env=xenv, timeout=30)
                time.sleep(1.0)
            subprocess.run(["xdotool", "key", "Escape"], env=xenv, timeout=30)  # the first-run splash
        r = _wait_for(Path(names["ready"]), proc, deadline, console)
        assert "error" not in r, r.get("error")
        x0, y0, x1, y1 = (int(round(v)) for v in r["frame"])
        previous = None
        for _ in range(40):  # software GL: EEVEE compiles its shaders, then accumulates 8 samples
            time.sleep(5.0)
            assert _screenshot(display, shot), "no screenshot tool (imagemagick's import or xwd)"
            frame = cv2.imread(str(shot))[max(y0, 0):y1, max(x0, 0):x1].astype(np.float32)
            if previous is not None and frame.mean() > 10 and np.abs(frame - previous).mean() < 0.5:
                break
            previous = frame
        Path(names["shot_done"]).write_text("1")
        r = _wait_for(Path(names["failed"]), proc, deadline, console)
        if "sidebar" in r:
            _switch_sidebar_to_poi(display, *r["sidebar"])
            if shutil.which("xdotool") is not None:  # away from the button: no tooltip over the panel
                subprocess.run(["xdotool", "mousemove", "300", "300"], env=xenv, timeout=30)
        time.sleep(5.0)
        _screenshot(display, shot_failed)
        Path(names["done"]).write_text("1")
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
        xvfb.terminate()
        xvfb.wait(timeout=30)
        log.close()
    text = console.read_text()
    print(f"screenshots: {shot} {shot_failed}\nconsole: {console}")
    assert "error" not in r, r.get("error")
    assert r["enabled"] and r["import"] == ["FINISHED"] and r["gaussians"] == ["FINISHED"], r
    assert r["display"] == [True, 1.0] and r["preview"] == ["RUNNING_MODAL"], r
    assert r["preview_error"] == "" and r["background_is_preview"], r
    # the preview against the pipeline's render of the COLMAP view (its own pose, not Blender's)
    capture, _ = colmap_io.read_model(maupertuis / "reconstruction", image_dir=maupertuis / "images")
    view = next(v for v in capture.views if v.name == "00.jpg")
    cam = PinholeCamera(*r["camera"])
    np.testing.assert_allclose([cam.fx, cam.cx], [view.camera.fx * cam.width / view.camera.width,
                                                   view.camera.cx * cam.width / view.camera.width], rtol=2e-3)
    with torch.no_grad():
        out = render(read_ply(ply), cam, view.R, view.t, backend="cpu")
    want = torch.cat([out["rgb"].clamp(0, 1), out["alpha"][..., None]], -1).numpy()
    got = np.load(tmp_path / "preview.npy")
    assert got.shape == want.shape and want[..., 3].mean() > 0.5, (got.shape, want.shape)
    value = psnr(got, want)
    print(f"preview PSNR against the pipeline's render of {view.name}: {value:.1f} dB")
    assert value >= 40.0, value
    # the splats through the camera resemble the photo (the screenshot's camera frame)
    x0, y0, x1, y1 = (int(round(v)) for v in r["frame"])
    screen = cv2.imread(str(shot))
    splats = cv2.resize(screen[max(y0, 0):y1, max(x0, 0):x1], (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    photo = cv2.resize(cv2.imread(str(maupertuis / "images" / "00.jpg")), (cam.width, cam.height),
                       interpolation=cv2.INTER_AREA)
    preview = cv2.cvtColor(np.round(got[..., :3] * 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
    cv2.imwrite(str(tmp_path / "gaussians_photo_preview_splats.png"), np.concatenate([photo, preview, splats], 1))
    splat_psnr = psnr(splats / 255.0, photo / 255.0)
    preview_psnr = psnr(preview / 255.0, photo / 255.0)
    print(f"against the photo: preview {preview_psnr:.1f} dB, splat display {splat_psnr:.1f} dB")
    assert splat_psnr > 14.0 and np.corrcoef(splats.ravel(), photo.ravel())[0, 1] > 0.6, splat_psnr
    assert r["points_display"] == [False, 2.0] and r["failing_preview"] == ["RUNNING_MODAL"], r
    assert FAILING_JOB_MESSAGE in r["failed_error"], r["failed_error"]
    assert timer_message in r["timer_error"], r["timer_error"]
    assert FAILING_JOB_MESSAGE in r["info_log"] and timer_message in r["info_log"], r["info_log"][-2000:]
    assert "Traceback" not in text, text[-4000:]
