"""Gaussians in Blender (bpy module): .ply import as a point cloud, preview render through a camera
in a real subprocess, and the add-on's operators."""
from __future__ import annotations

import importlib
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.core.camera import PinholeCamera, blender_matrix_from_pose, blender_params_from_pinhole, look_at_pose
from pipeline.core.errors import InputError, StageError
from pipeline.gaussians.render import render
from pipeline.gaussians.model import GaussianArrays, read_ply, sh_dc_to_rgb, write_ply_arrays

ROOT = Path(__file__).resolve().parents[1]


def scene_arrays(n=60, degree=1, seed=0) -> GaussianArrays:
    rng = np.random.default_rng(seed)
    K = (degree + 1) ** 2
    return GaussianArrays(
        means=rng.uniform(-0.5, 0.5, (n, 3)).astype(np.float32),
        quats=rng.normal(size=(n, 4)).astype(np.float32),
        log_scales=np.log(rng.uniform(0.06, 0.16, (n, 3))).astype(np.float32),
        opacity_logits=rng.normal(0, 1.5, n).astype(np.float32),
        sh=(rng.normal(0, 0.5, (n, K, 3))).astype(np.float32),
    )


def add_camera(bpy, cam: PinholeCamera, R, t, name="cam"):
    scene = bpy.context.scene
    p = blender_params_from_pinhole(cam)
    data = bpy.data.cameras.new(name)
    data.lens, data.sensor_width, data.sensor_fit = p.lens, p.sensor_width, p.sensor_fit
    data.shift_x, data.shift_y = p.shift_x, p.shift_y
    obj = bpy.data.objects.new(name, data)
    scene.collection.objects.link(obj)
    from mathutils import Matrix

    obj.matrix_world = Matrix(blender_matrix_from_pose(R, t).tolist())
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = p.resolution_x, p.resolution_y, 100
    r.pixel_aspect_x, r.pixel_aspect_y = p.pixel_aspect_x, p.pixel_aspect_y
    scene.camera = obj
    bpy.context.view_layer.update()
    return obj


CAM = PinholeCamera(48, 32, 50.0, 53.0, 23.1, 16.6)
POSE = look_at_pose(np.array([0.5, -2.2, 0.6]), np.zeros(3))


def test_import_creates_point_cloud_with_splat_attributes(fresh_bpy, tmp_path):
    from pipeline.blender.gaussians import COLOR_ATTRIBUTE, arrays_from_object, import_gaussians

    bpy = fresh_bpy
    g = scene_arrays(degree=2)
    path = write_ply_arrays(tmp_path / "splats.ply", g)
    obj = import_gaussians(path)
    mesh = obj.data
    assert obj.name == "splats" and len(mesh.vertices) == 60 and obj["poi_gaussians"] == 2
    co = np.empty(180, np.float32)
    mesh.vertices.foreach_get("co", co)
    np.testing.assert_array_equal(co.reshape(60, 3), g.means)
    v = np.empty(60, np.float32)
    mesh.attributes["f_rest_9"].data.foreach_get("value", v)  # channel 1, coefficient 2 (channel-major)
    np.testing.assert_array_equal(v, g.sh[:, 2, 1])
    mesh.attributes["opacity"].data.foreach_get("value", v)
    np.testing.assert_array_equal(v, g.opacity_logits)
    rgba = np.empty(240, np.float32)
    mesh.attributes[COLOR_ATTRIBUTE].data.foreach_get("color", rgba)
    np.testing.assert_allclose(rgba.reshape(60, 4)[:, :3], sh_dc_to_rgb(g.sh[:, 0]), atol=1e-6)
    back = arrays_from_object(obj)
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        np.testing.assert_array_equal(getattr(back, name), getattr(g, name), err_msg=name)
    # visible in the viewport: Mesh to Points fed by the object's mesh, with the DC-colour material
    mod = obj.modifiers["PoI points"]
    nodes = {n.bl_idname: n for n in mod.node_group.nodes}
    to_points = nodes["GeometryNodeMeshToPoints"]
    assert to_points.inputs["Mesh"].links[0].from_node.bl_idname == "NodeGroupInput"
    mat = nodes["GeometryNodeSetMaterial"].inputs["Material"].default_value
    attr = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeAttribute")
    assert attr.attribute_name == COLOR_ATTRIBUTE and attr.outputs["Color"].links
    dg = bpy.context.evaluated_depsgraph_get()
    assert obj.evaluated_get(dg) is not None


def test_bad_file_creates_nothing(fresh_bpy, tmp_path):
    from pipeline.blender.gaussians import import_gaussians

    bpy = fresh_bpy
    path = write_ply_arrays(tmp_path / "cut.ply", scene_arrays())
    path.write_bytes(path.read_bytes()[:-100])
    before = (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.node_groups))
    with pytest.raises(InputError, match=r"cut\.ply: truncated"):
        import_gaussians(path)
    assert (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.node_groups)) == before


def test_camera_read_back_from_blender(fresh_bpy):
    from pipeline.blender.gaussians import camera_from_blender

    bpy = fresh_bpy
    obj = add_camera(bpy, CAM, *POSE)
    cam, R, t = camera_from_blender(obj, bpy.context.scene)
    np.testing.assert_allclose([cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy],
                               [CAM.width, CAM.height, CAM.fx, CAM.fy, CAM.cx, CAM.cy], rtol=1e-5)
    np.testing.assert_allclose(R, POSE[0], atol=1e-6)
    np.testing.assert_allclose(t, POSE[1], atol=1e-5)


def test_preview_through_camera_renders_in_subprocess_and_shows_image(fresh_bpy, tmp_path):
    from pipeline.blender.gaussians import PREVIEW_IMAGE_NAME, PreviewJob, import_gaussians, preview_through_camera

    bpy = fresh_bpy
    path = write_ply_arrays(tmp_path / "splats.ply", scene_arrays())
    obj = import_gaussians(path)
    cam_obj = add_camera(bpy, CAM, *POSE)
    rgba = preview_through_camera(bpy.context.scene, obj, wait=True)
    assert rgba.shape == (32, 48, 4)
    direct = render(read_ply(path), CAM, *POSE, backend="cpu")
    assert direct["alpha"].mean() > 0.3  # a real picture, not an empty frame
    np.testing.assert_allclose(rgba[..., :3], direct["rgb"].clamp(0, 1).numpy(), atol=0.51 / 255)
    np.testing.assert_allclose(rgba[..., 3], direct["alpha"].numpy(), atol=0.51 / 255)
    img = bpy.data.images[PREVIEW_IMAGE_NAME]
    assert tuple(img.size) == (48, 32)
    px = np.empty(48 * 32 * 4, np.float32)
    img.pixels.foreach_get(px)
    np.testing.assert_allclose(px.reshape(32, 48, 4)[::-1], rgba, atol=1e-6)  # Blender stores the bottom row first
    assert cam_obj.data.show_background_images and cam_obj.data.background_images[0].image == img

    # the non-blocking form (UI) hands back the running job; its result is the same picture
    job = preview_through_camera(bpy.context.scene, obj, wait=False)
    assert isinstance(job, PreviewJob)
    try:
        np.testing.assert_array_equal(job.wait(300), rgba)
    finally:
        job.cleanup()
    assert not job.workdir.exists()


def test_job_python_setting_is_checked(monkeypatch, tmp_path):
    from pipeline.blender.gaussians import job_python

    monkeypatch.setenv("POI_PYTHON", str(tmp_path / "no_python"))
    with pytest.raises(StageError, match="no_python.*not an executable"):
        job_python("")
    monkeypatch.delenv("POI_PYTHON")
    assert job_python("") == sys.executable  # torch imports here
    assert job_python(sys.executable) == sys.executable


@pytest.fixture
def ops_gaussians(fresh_bpy, tmp_path):
    """The add-on module as Blender imports it: inside the package (here via a symlink)."""
    bpy = fresh_bpy
    pkg_root = tmp_path / "pkg"
    pkg_root.mkdir()
    (pkg_root / "poi_filter").symlink_to(ROOT, target_is_directory=True)
    sys.path.insert(0, str(pkg_root))
    try:
        module = importlib.import_module("poi_filter.addon.ops_gaussians")
    finally:
        sys.path.remove(str(pkg_root))
    for cls in module.classes:
        bpy.utils.register_class(cls)
    module.register_extra()
    yield module
    module.unregister_extra()
    for cls in reversed(module.classes):
        bpy.utils.unregister_class(cls)
    for name in [n for n in sys.modules if n == "poi_filter" or n.startswith("poi_filter.")]:
        del sys.modules[name]


def test_operators_import_and_preview(fresh_bpy, ops_gaussians, tmp_path):
    bpy = fresh_bpy
    path = write_ply_arrays(tmp_path / "splats.ply", scene_arrays(degree=0))
    assert bpy.ops.poi.preview_gaussians.poll() is False  # nothing to preview yet
    assert bpy.ops.poi.import_gaussians(filepath=str(path)) == {"FINISHED"}
    obj = bpy.context.view_layer.objects.active
    assert obj.name == "splats" and len(obj.data.vertices) == 60
    assert hasattr(bpy.types, "POI_PT_gaussians")
    add_camera(bpy, CAM, *POSE)
    assert bpy.ops.poi.preview_gaussians() == {"FINISHED"}
    px = np.empty(48 * 32 * 4, np.float32)
    bpy.data.images["PoI Gaussian preview"].pixels.foreach_get(px)
    assert px.reshape(-1, 4)[:, 3].mean() > 0.3
    (tmp_path / "bad.ply").write_bytes(b"not a ply")
    with pytest.raises(RuntimeError, match=r"bad\.ply: not a PLY file"):
        bpy.ops.poi.import_gaussians(filepath=str(tmp_path / "bad.ply"))
