"""The artist's path through the add-on's operators, each in a fresh bpy-module process
with the extension enabled: Train right after a plain import (the import records the photo folder;
the Refine choice reaches the job), Clear keeps a valid scene camera, Open Workspace, the import
options in the file browser, Open in Compositor, the panels' order and reasons, and the OpenEXR
guard (the pip OpenEXR module is never imported inside Blender's process)."""
from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from addon_helpers import ROOT, make_small_workspace, run_addon_script

pytestmark = pytest.mark.slow  # end to end: left out of `scripts/test.sh --quick`

pytest.importorskip("bpy")


@pytest.fixture(scope="module")
def small_workspace(tmp_path_factory, maupertuis):
    return make_small_workspace(tmp_path_factory.mktemp("ws") / "ws", maupertuis)


IMPORT_AND_TRAIN = r"""
import signal
model, ws = sys.argv[1:3]
scene = bpy.context.scene
bpy.ops.poi.import_colmap(filepath=os.path.join(model, "cameras.txt"))
RESULT["image_dir"] = str(scene.get("poi_image_dir", ""))
bpy.ops.poi.novel_sample()
scene.poi_refine.backend = "warp"
scene.poi_train.workspace_dir = ws
prefs.addons[MODULE].preferences.python_executable = sys.executable
RESULT["train"] = sorted(bpy.ops.poi.train_start(wait="DETACH"))
slot = scene.poi_train
RESULT["capture_written"] = os.path.isfile(os.path.join(ws, "capture", "capture.json"))
job = json.load(open(os.path.join(slot.workdir, "job.json")))
RESULT["refiner"] = job["params"]["config"]["render"]["refiner"]
RESULT["stages"] = job["params"]["stages"]
if slot.pid:
    try:
        os.kill(slot.pid, signal.SIGKILL)  # the job this test started: no need to train here
    except OSError:
        pass
"""


def test_train_works_right_after_a_plain_import_and_gets_the_refine_choice(tmp_path, maupertuis):
    ws = tmp_path / "train_ws"
    r = run_addon_script(IMPORT_AND_TRAIN, tmp_path, args=[maupertuis / "reconstruction", ws])
    assert Path(r["image_dir"]) == (maupertuis / "images").resolve(), r
    assert r["train"] == ["FINISHED"] and r["capture_written"], r
    assert r["refiner"] == "warp" and r["stages"][0] == "gaussians", r


NO_NOVEL = r"""
model, ws = sys.argv[1:3]
bpy.ops.poi.import_colmap(filepath=os.path.join(model, "cameras.txt"))
bpy.context.scene.poi_train.workspace_dir = ws
try:
    bpy.ops.poi.train_start(wait="DETACH")
    RESULT["error"] = ""
except RuntimeError as exc:
    RESULT["error"] = str(exc)
RESULT["written"] = os.path.exists(ws)
"""


def test_train_refusal_writes_nothing(tmp_path, maupertuis):
    ws = tmp_path / "refused_ws"
    r = run_addon_script(NO_NOVEL, tmp_path, args=[maupertuis / "reconstruction", ws])
    assert "no novel cameras" in r["error"] and not r["written"], r


CLEAR = r"""
model = sys.argv[1]
scene = bpy.context.scene
bpy.ops.poi.import_colmap(filepath=os.path.join(model, "cameras.txt"))
bpy.ops.poi.novel_sample()
bpy.ops.poi.novel_step(step=1)
RESULT["before"] = scene.camera.get("poi_role", "")
bpy.ops.poi.novel_clear()
RESULT["after"] = scene.camera.name if scene.camera else None
RESULT["after_role"] = scene.camera.get("poi_role", "") if scene.camera else None
RESULT["resolution"] = [scene.render.resolution_x, scene.render.resolution_y]
RESULT["novel_left"] = sum(1 for o in scene.objects if o.get("poi_role") == "novel")
"""


def test_clear_keeps_a_valid_scene_camera(tmp_path, maupertuis):
    r = run_addon_script(CLEAR, tmp_path, args=[maupertuis / "reconstruction"])
    assert r["before"] == "novel" and r["novel_left"] == 0, r
    assert r["after"] is not None and r["after_role"] == "colmap_camera", r


OPEN_WS = r"""
ws = sys.argv[1]
scene = bpy.context.scene
RESULT["op"] = sorted(bpy.ops.poi.open_workspace(directory=ws))
cams = [o for o in scene.objects if o.type == "CAMERA"]
novel = [o for o in cams if o.get("poi_role") == "novel"]
RESULT["capture"] = sum(1 for o in cams if o.get("poi_role") == "colmap_camera")
RESULT["novel"] = len(novel)
RESULT["exrs"] = sorted(os.path.basename(o["poi_exr_path"]) for o in novel if o.get("poi_exr_path"))
RESULT["fractions"] = [float(o.get("poi_fraction", -1)) for o in novel]
RESULT["gaussians"] = [o.name for o in scene.objects if o.get("poi_gaussians") is not None or "Gaussians" in o.name]
RESULT["results"] = json.loads(scene.get("poi_results", "{}"))
RESULT["errors"] = {o.name: o.get("poi_error_cm") for o in cams if o.get("poi_error_cm") is not None}
RESULT["train_ws"] = scene.poi_train.workspace_dir
RESULT["image_dir"] = scene.get("poi_image_dir", "")
RESULT["backgrounds"] = sum(1 for o in cams if o.get("poi_role") == "colmap_camera" and len(o.data.background_images))
RESULT["camera"] = scene.camera.name if scene.camera else None
# the Results panel draws with these; the View EXR panel opens a loaded EXR
bpy.context.view_layer.objects.active = novel[0]
RESULT["compositor"] = sorted(bpy.ops.poi.open_exr_in_compositor())
"""


def test_open_workspace_loads_cameras_exrs_gaussians_and_results(tmp_path, small_workspace, maupertuis):
    r = run_addon_script(OPEN_WS, tmp_path, args=[small_workspace])
    assert r["op"] == ["FINISHED"], r
    assert r["capture"] == 4 and r["novel"] == 3 and r["backgrounds"] == 4, r
    assert r["exrs"] == ["novel_0000.exr", "novel_0001.exr", "novel_0002.exr"], r
    assert all(0.5 < f < 0.9 for f in r["fractions"]), r
    assert r["gaussians"], r
    assert r["results"]["summary"]["median_translation_cm"] == 3.25 and r["results"]["mode"] == "poi", r
    assert len(r["errors"]) == 1 and list(r["errors"].values()) == [3.25], r
    assert Path(r["train_ws"]) == small_workspace and Path(r["image_dir"]) == (maupertuis / "images").resolve()
    assert r["camera"] is not None and r["compositor"] == ["FINISHED"], r


INSPECT = r"""
exr = sys.argv[1]
cam = bpy.data.objects.new("novel_x", bpy.data.cameras.new("novel_x"))
bpy.context.scene.collection.objects.link(cam)
cam["poi_exr_path"] = exr
bpy.context.view_layer.objects.active = cam
# every add-on module imports (none pulls in OpenEXR)
import importlib, pkgutil
pkg = sys.modules[MODULE + ".addon"]
RESULT["modules"] = sorted(m.name for m in pkgutil.iter_modules(pkg.__path__))
for m in RESULT["modules"]:
    importlib.import_module(MODULE + ".addon." + m)
for m in ("capture", "compositor", "gaussians", "jobs", "novel_views", "pipeline_job", "workspace"):
    importlib.import_module(MODULE + ".pipeline.blender." + m)
RESULT["openexr_after_imports"] = sys.modules.get("OpenEXR") is not None
RESULT["op"] = sorted(bpy.ops.poi.inspect_exr())
RESULT["summary"] = bpy.context.scene.poi_exr.summary
RESULT["compact"] = sys.modules[MODULE + ".addon.ops_exr"].compact_summary(RESULT["summary"])
RESULT["compositor"] = sorted(bpy.ops.poi.open_exr_in_compositor())
"""


@pytest.mark.parametrize("block", [True, False], ids=["OpenEXR-blocked", "OpenEXR-on-path"])
def test_inspect_exr_never_imports_openexr_in_blender(tmp_path, small_workspace, block):
    exr = small_workspace / "novel" / "exr" / "novel_0000.exr"
    r = run_addon_script(INSPECT, tmp_path, block_openexr=block, args=[exr])
    assert "ops_workspace" in r["modules"] and "ops_exr" in r["modules"], r
    assert not r["openexr_after_imports"] and not r["openexr_loaded"], r
    assert r["op"] == ["FINISHED"] and "POI" in r["summary"], r
    assert r["compact"][0] == "64x36, 7 channels" and r["compact"][-1].startswith("PoI: "), r["compact"]
    assert all(len(x) <= 31 for x in r["compact"]), r["compact"]
    assert r["compositor"] == ["FINISHED"], r
    assert "Traceback" not in r["_stderr"], r["_stderr"][-3000:]


UI = r"""
addon = sys.modules[MODULE + ".addon"]
ops_colmap = sys.modules[MODULE + ".addon.ops_colmap"]
ops_gaussians = sys.modules[MODULE + ".addon.ops_gaussians"]
from bpy_extras.io_utils import ImportHelper


class Recorder:
    def __init__(self, log):
        self.log = log
    def prop(self, data, name, **kw):
        self.log.append(name)
    def label(self, **kw):
        self.log.append("label:" + kw.get("text", ""))
    def column(self, **kw):
        return self
    row = box = column
    def split(self, **kw):
        return self
    def operator(self, idname, **kw):
        self.log.append("op:" + idname)
        return type("P", (), {})()


class Fake:
    pass


scene = bpy.context.scene
dialog, panel = [], []
fake = Fake(); fake.layout = Recorder(dialog)
ops_colmap.POI_OT_import_colmap.draw(fake, bpy.context)
fake = Fake(); fake.layout = Recorder(panel)
ops_colmap.POI_PT_capture.draw(fake, bpy.context)
RESULT["dialog"] = [x for x in dialog if not x.startswith(("label:", "op:"))]
RESULT["panel"] = [x for x in panel if not x.startswith(("label:", "op:"))]
RESULT["import_helper"] = issubclass(ops_colmap.POI_OT_import_colmap, ImportHelper)
panels = [getattr(bpy.types, n) for n in dir(bpy.types) if n.startswith("POI_PT_")]
RESULT["order"] = [p.bl_label for p in sorted(panels, key=lambda p: p.bl_order)]
RESULT["places"] = sorted({(p.bl_space_type, p.bl_region_type, p.bl_category) for p in panels})
RESULT["preview_poll"] = bpy.types.POI_OT_preview_gaussians.poll(bpy.context)
RESULT["preview_reason"] = ops_gaussians.preview_unavailable_reason(bpy.context)
RESULT["problems"] = sys.modules[MODULE + ".addon.preferences"].dependency_problems()
RESULT["missing"] = dict(addon.missing_dependencies)
labels = []
for cls in panels:
    log = []
    fake = Fake(); fake.layout = Recorder(log)
    try:
        cls.draw(fake, bpy.context)
    except Exception as exc:
        log.append("label:DRAW FAILED " + repr(exc))
    labels += [x[6:] for x in log if x.startswith("label:")]
RESULT["labels"] = labels
"""


def test_import_options_in_file_browser_panel_order_and_reasons(tmp_path):
    r = run_addon_script(UI, tmp_path)
    assert r["import_helper"] and r["dialog"] == r["panel"], r
    assert {"image_dir", "up_axis", "background_images", "point_cloud", "undistort", "centre"} <= set(r["dialog"])
    assert r["order"] == ["Capture", "Gaussians", "Novel Views", "Refine", "Train", "View EXR", "Results"], r
    assert r["places"] == [["VIEW_3D", "UI", "PoI"]], r  # all in the viewport sidebar's PoI tab
    assert r["preview_poll"] is False and "Gaussian model" in r["preview_reason"], r
    assert r["problems"] == [] and r["missing"] == {}, r
    assert not any("DRAW FAILED" in x for x in r["labels"]), r["labels"]
    # that every label fits the default sidebar width is measured in pixels: tests/test_addon_ui_text.py


def test_manifest_declares_network_permission_and_stays_valid():
    m = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    assert "network" in m["permissions"] and len(m["permissions"]["network"]) <= 64
    assert "wheels" not in m, "wheels are added to the built zip only (scripts/build_extension.py)"
    assert "/wheels/" in m["build"]["paths_exclude_pattern"]


OLD_COMPOSITOR = INSPECT + r"""
tree = bpy.context.scene.node_tree
RESULT["version"] = list(bpy.app.version)
RESULT["nodes"] = sorted(n.bl_idname for n in tree.nodes)
RESULT["links"] = sorted((l.from_socket.name, l.to_node.name) for l in tree.links)
"""


def test_open_in_compositor_with_the_older_compositor_api(tmp_path, small_workspace):
    """Blender 4.2-4.5 (scene.node_tree, Composite node): a bpy 4.x module in another venv, named by
    $POI_BPY4_PYTHON (e.g. ``python3.11 -m venv v && v/bin/pip install 'bpy==4.2.*'``)."""
    import os

    python = os.environ.get("POI_BPY4_PYTHON", "")
    if not python or not os.path.isfile(python):
        pytest.skip("set $POI_BPY4_PYTHON to a Python with the bpy 4.x module to test the older compositor API")
    exr = small_workspace / "novel" / "exr" / "novel_0000.exr"
    r = run_addon_script(OLD_COMPOSITOR, tmp_path, args=[exr], python=python)
    assert r["version"][0] == 4 and r["compositor"] == ["FINISHED"] and r["op"] == ["FINISHED"], r
    assert r["nodes"] == ["CompositorNodeComposite", "CompositorNodeGroup", "CompositorNodeImage",
                          "CompositorNodeViewer"], r
    assert ("POI", "PoI Inspect") in [tuple(x) for x in r["links"]], r
    assert not r["openexr_loaded"]
