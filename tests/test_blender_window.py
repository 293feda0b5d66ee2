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

WINDOW_SCRIPT = r"""
import json, os, sys, traceback
import bpy, addon_utils

args = json.loads(os.environ["POI_WINDOW_ARGS"])
state = {"step": 0}
RESULT = {}


def log(msg):
    print("POI-WINDOW " + msg, flush=True)


def view3d():
    for window in bpy.context.window_manager.windows:
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                return window, area
    return None, None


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
        scene.poi_novel_views.strategy = "gaps+neighbourhood"  # the screenshot shows both strategies' fields
        RESULT["gap_factor"] = round(scene.poi_novel_views.gap_factor, 6)
        RESULT["openexr_loaded"] = sys.modules.get("OpenEXR") is not None
        for a in window.screen.areas:
            a.tag_redraw()
        return 1.0
    if s == 3:
        window, area = view3d()  # the sidebar's place once it has been drawn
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
    env = dict(os.environ, DISPLAY=display, BLENDER_USER_SCRIPTS=str(scripts),
               BLENDER_USER_CONFIG=str(tmp_path / "config"), LIBGL_ALWAYS_SOFTWARE="1",
               POI_PYTHON=str(ROOT / ".venv" / "bin" / "python"),
               POI_WINDOW_ARGS=json.dumps({"model": str(maupertuis / "reconstruction"), "workspace": str(ws),
                                           "ready": str(ready), "done": str(done),
                                           "browser": str(browser), "browser_done": str(browser_done)}))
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
            subprocess.run(["xdotool", "click", "--repeat", "25", "--delay", "50", "5"], env=xenv, timeout=60)
            time.sleep(1.5)
            _screenshot(display, tmp_path / "blender_window_lower.png")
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
    assert not r["openexr_loaded"], r
    assert r["gap_factor"] == 3.0, r  # the gaps+neighbourhood strategy in Blender 3.4's enum, its default from the schema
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
