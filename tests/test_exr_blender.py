"""View EXRs in Blender: the real bpy module loads them as multilayer images, the compositor set-up
shows their layers, and renders (Cycles, 1 sample, at the EXR's size) whose PNG pixels match the
mask, the depth and the error heat map. The add-on's operators are registered and called for real.
"""
from __future__ import annotations

import importlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pipeline.blender import compositor as bc
from pipeline.io import exr as exr_io
from pipeline.core.camera import PinholeCamera, look_at_pose
from pipeline.core.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
H, W = 14, 21  # not multiples of the 8-pixel training cells


def srgb8(linear) -> np.ndarray:
    """8-bit sRGB encoding (Blender's "Standard" view transform on the sRGB display)."""
    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(s * 255.0)


def png(path) -> np.ndarray:
    return np.asarray(Image.open(path).convert("RGB")).astype(np.int32)


def write_rendered_view(path):
    """A view as the renderer writes it (beauty, depth), then the PoI layers added after training."""
    cam = PinholeCamera(W, H, 25.0, 25.0, W / 2, H / 2)
    R, t = look_at_pose([0.5, -2.0, 1.0], [0.0, 0.0, 0.5])
    x = np.linspace(0.05, 0.9, W, dtype=np.float32)
    y = np.linspace(0.1, 0.6, H, dtype=np.float32)
    rgb = np.stack([np.tile(x, (H, 1)), np.tile(y[:, None], (1, W)), np.full((H, W), 0.3, np.float32)], axis=2)
    depth = np.tile(np.linspace(0.5, 6.0, W, dtype=np.float32), (H, 1))
    exr_io.write_view_exr(path, rgb=rgb, depth=depth, camera=cam, R=R, t=t)
    poi_cells = np.array([[1, 0, 1], [0, 1, 0]], dtype=np.float32)  # ceil(14/8) x ceil(21/8)
    err_cells = np.array([[0.0, 5.0, np.nan], [2.5, 20.0, 7.5]], dtype=np.float32)
    exr_io.add_layers(path, stage="train", poi=poi_cells, reproj_error=err_cells)
    return exr_io.read_view_exr(path)


@pytest.fixture
def view_file(tmp_path):
    path = tmp_path / "novel_0007.exr"
    return path, write_rendered_view(path)


def test_blender_reads_view_exr_as_multilayer_with_expected_sockets(fresh_bpy, tmp_path):
    bpy = fresh_bpy
    cam = PinholeCamera(W, H, 25.0, 25.0, W / 2, H / 2)
    R, t = look_at_pose([0.5, -2.0, 1.0], [0.0, 0.0, 0.5])
    ones = np.ones((H, W), np.float32)
    path = exr_io.write_view_exr(tmp_path / "all.exr", rgb=np.ones((H, W, 3)) * 0.5, depth=ones,
                                 refined=np.ones((H, W, 3)), poi=ones, reproj_error=ones,
                                 scene_coords=np.ones((H, W, 3)), camera=cam, R=R, t=t)
    tree = bpy.data.node_groups.new("probe", "CompositorNodeTree")
    bpy.context.scene.compositing_node_group = tree
    node = tree.nodes.new("CompositorNodeImage")
    node.image = bpy.data.images.load(str(path))
    sockets = {s.name: s.type for s in node.outputs if s.enabled}
    assert sockets == {"Combined": "RGBA", "Alpha": "VALUE", "Depth": "VALUE", "Refined": "RGBA",
                       "POI": "VALUE", "ReprojError": "VALUE", "SceneCoord": "VECTOR"}
    assert node.image.type == "MULTILAYER"


def test_compositor_overlay_render_marks_exactly_the_rejected_pixels(fresh_bpy, tmp_path, view_file):
    path, view = view_file
    bc.build_inspect_group()
    out = bc.render_inspect_png(path, tmp_path / "overlay.png", view="Overlay")
    pixels = png(out)
    assert pixels.shape == (H, W, 3)
    rejected = view.layers["POI"] == 0
    assert 0 < rejected.sum() < rejected.size
    magenta = np.all(pixels == [255, 0, 255], axis=2)
    np.testing.assert_array_equal(magenta, rejected)
    beauty = view.layers["Beauty"][..., :3].astype(np.float64)
    diff = np.abs(pixels[~rejected] - srgb8(beauty[~rejected]))
    assert diff.max() <= 1, diff.max()


def test_compositor_depth_view_and_error_heat_map_show_the_layers(fresh_bpy, tmp_path, view_file):
    path, view = view_file
    bc.build_inspect_group()
    scene = fresh_bpy.context.scene
    depth_png = png(bc.render_inspect_png(path, tmp_path / "depth.png", view="Depth View", scene=scene))
    near, far = 0.0, 5.0  # the group's defaults
    expected = srgb8(np.clip((view.layers["Depth"] - near) / (far - near), 0, 1))
    assert np.abs(depth_png - expected[..., None]).max() <= 1
    assert (depth_png[:, -1] == 255).all()  # beyond Far: white

    heat = png(bc.render_inspect_png(path, tmp_path / "heat.png", view="Error Heat Map", scene=scene))
    err = view.layers["ReprojError"]
    nan = np.isnan(err)
    assert nan.any()
    np.testing.assert_array_equal(heat[nan], np.broadcast_to(srgb8(bc.NO_ERROR_COLOUR[:3]), (nan.sum(), 3)))
    assert (heat[err == 0] == [0, 0, 255]).all()  # no error: blue
    assert (heat[err >= 10.0] == [255, 0, 0]).all()  # at or above Error Max (10 px): red
    assert (heat[err == 5.0] == [0, 255, 0]).all()  # half of Error Max: green


def _import_ops_exr(tmp_path):
    """The add-on module as Blender imports it: inside the package (here via a symlink)."""
    pkg_root = tmp_path / "pkg"
    pkg_root.mkdir()
    (pkg_root / "poi_filter").symlink_to(ROOT, target_is_directory=True)
    sys.path.insert(0, str(pkg_root))
    try:
        return importlib.import_module("poi_filter.addon.ops_exr")
    finally:
        sys.path.remove(str(pkg_root))


@pytest.fixture
def ops_exr(fresh_bpy, tmp_path):
    bpy = fresh_bpy
    module = _import_ops_exr(tmp_path)
    for cls in module.classes:
        bpy.utils.register_class(cls)
    module.register_extra()
    yield module
    module.unregister_extra()
    for cls in reversed(module.classes):
        bpy.utils.unregister_class(cls)
    for name in [n for n in sys.modules if n == "poi_filter" or n.startswith("poi_filter.")]:
        del sys.modules[name]


def test_open_in_compositor_operator_uses_the_cameras_exr_and_the_template(fresh_bpy, ops_exr, view_file):
    bpy = fresh_bpy
    path, _ = view_file
    scene = bpy.context.scene
    cam = bpy.data.objects.new("novel_0007", bpy.data.cameras.new("novel_0007"))
    scene.collection.objects.link(cam)
    bpy.context.view_layer.objects.active = cam
    assert not bpy.ops.poi.open_exr_in_compositor.poll()  # no EXR on the camera yet
    cam["poi_exr_path"] = str(path)
    assert bpy.ops.poi.open_exr_in_compositor.poll()

    assert bpy.ops.poi.open_exr_in_compositor(view="Error Heat Map") == {"FINISHED"}
    tree = scene.compositing_node_group
    assert tree is not None and tree.name == bc.VIEW_TREE_NAME
    group_node = tree.nodes["PoI Inspect"]
    # The group came from the committed template file (appended on demand).
    assert group_node.node_tree.name == bc.INSPECT_GROUP_NAME
    assert len(bpy.data.node_groups) == 2
    image_node = tree.nodes["PoI EXR"]
    assert Path(bpy.path.abspath(image_node.image.filepath)) == path
    wired = {(l.from_node.name, l.from_socket.name, l.to_socket.name) for l in tree.links
             if l.to_node == group_node}
    assert wired == {("PoI EXR", "Combined", "Image"), ("PoI EXR", "POI", "POI"),
                     ("PoI EXR", "Depth", "Depth"), ("PoI EXR", "ReprojError", "ReprojError")}
    shown = {l.from_socket.name for l in tree.links if l.to_node.bl_idname in ("NodeGroupOutput", "CompositorNodeViewer")}
    assert shown == {"Error Heat Map"}
    assert bpy.ops.poi.inspect_exr() == {"FINISHED"}

    # A missing file: the operator reports it (RuntimeError from bpy.ops) and changes nothing.
    cam["poi_exr_path"] = str(path.with_name("gone.exr"))
    with pytest.raises(RuntimeError, match="gone.exr: EXR file not found"):
        bpy.ops.poi.open_exr_in_compositor()
    assert scene.compositing_node_group == tree and tree.nodes["PoI EXR"].image.filepath


def test_open_in_compositor_rejects_bad_files_and_keeps_the_scene_compositor(fresh_bpy, tmp_path, view_file):
    bpy = fresh_bpy
    path, view = view_file
    scene = bpy.context.scene
    tree = bc.open_exr_in_compositor(path, scene=scene)
    assert tree.nodes["PoI Inspect"].node_tree.name == bc.INSPECT_GROUP_NAME
    before = bc.describe_node_tree(tree)
    text = tmp_path / "notes.exr"
    text.write_text("hello")
    with pytest.raises(InputError, match="not an OpenEXR file"):
        bc.open_exr_in_compositor(text, scene=scene)
    depth_only = exr_io.write_view_exr(tmp_path / "depth_only.exr", rgb=np.zeros((H, W, 3)),
                                       depth=view.layers["Depth"], camera=view.camera, R=view.R, t=view.t,
                                       layers={"Depth"})
    with pytest.raises(InputError, match="has no beauty"):
        bc.open_exr_in_compositor(depth_only, scene=scene)
    assert scene.compositing_node_group == tree
    assert bc.describe_node_tree(tree) == before
    assert sorted(g.name for g in bpy.data.node_groups) == [bc.INSPECT_GROUP_NAME, bc.VIEW_TREE_NAME]
    # Opening another file replaces the view tree instead of piling up copies.
    bc.open_exr_in_compositor(path, scene=scene, view="Rejected")
    assert sorted(g.name for g in bpy.data.node_groups) == [bc.INSPECT_GROUP_NAME, bc.VIEW_TREE_NAME]
    assert scene.compositing_node_group.name == bc.VIEW_TREE_NAME


@pytest.mark.blender_binary
def test_add_on_under_blender_34_opens_in_compositor_and_inspects_via_job_python(tmp_path):
    blender = shutil.which("blender")
    if blender is None:
        pytest.fail("no `blender` executable on PATH (Debian's blender 3.4 is expected here)")
    pkg_root = tmp_path / "pkg"
    pkg_root.mkdir()
    (pkg_root / "poi_filter").symlink_to(ROOT, target_is_directory=True)
    exr = tmp_path / "v.exr"
    write_rendered_view(exr)
    script = f"""
import sys, bpy
sys.path.insert(0, {str(pkg_root)!r})
import importlib
m = importlib.import_module('poi_filter.addon.ops_exr')
for c in m.classes:
    bpy.utils.register_class(c)
m.register_extra()
cam = bpy.data.objects.new('c', bpy.data.cameras.new('c'))
bpy.context.scene.collection.objects.link(cam)
cam['poi_exr_path'] = {str(exr)!r}
bpy.context.view_layer.objects.active = cam
try:
    print('OPENED', bpy.ops.poi.open_exr_in_compositor())
    print('NODES', sorted(n.bl_idname for n in bpy.context.scene.node_tree.nodes))
except RuntimeError as exc:
    print('REPORTED:', exc)
try:
    import OpenEXR
    print('HAS OPENEXR')
except ImportError:
    pass
print('INSPECT', bpy.ops.poi.inspect_exr())
"""
    # Blender 3.4's Python has no OpenEXR: the summary comes from the job Python ($POI_PYTHON).
    env = dict(os.environ, POI_PYTHON=sys.executable)
    proc = subprocess.run([blender, "-b", "--factory-startup", "--python-expr", script],
                          capture_output=True, text=True, timeout=180, env=env)
    out = proc.stdout + proc.stderr
    # the older compositor API (scene.node_tree, Composite node; the group built in code)
    assert "OPENED {'FINISHED'}" in proc.stdout, out
    assert ("NODES ['CompositorNodeComposite', 'CompositorNodeGroup', 'CompositorNodeImage', "
            "'CompositorNodeViewer']") in proc.stdout, out
    assert "HAS OPENEXR" not in proc.stdout
    assert "INSPECT {'FINISHED'}" in proc.stdout, out
    assert f"PoI fraction: {exr_io.read_view_exr(exr).poi_fraction:.4f}" in out
    assert "Traceback" not in out
