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

pytestmark = pytest.mark.slow  # end to end: left out of `scripts/test.sh --quick`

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
    back = arrays_from_object(obj)
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        np.testing.assert_array_equal(getattr(back, name), getattr(g, name), err_msg=name)
    # the display: one splat per Gaussian at its mean, rotated by its quaternion and scaled by its
    # per-axis scale (x the 2-sigma reach), with its DC colour (scene linear) and opacity
    from mathutils import Quaternion

    from pipeline.blender.gaussians import DISPLAY_MODIFIER, SPLAT_SIGMAS, display_state, set_display
    from pipeline.core.color import srgb_to_linear

    np.testing.assert_allclose(rgba.reshape(60, 4)[:, :3], srgb_to_linear(np.clip(sh_dc_to_rgb(g.sh[:, 0]), 0, 1)),
                               atol=1e-6)
    np.testing.assert_allclose(rgba.reshape(60, 4)[:, 3], 1 / (1 + np.exp(-g.opacity_logits)), atol=1e-6)
    mesh.attributes["poi_alpha"].data.foreach_get("value", v)
    np.testing.assert_allclose(v, 1 / (1 + np.exp(-g.opacity_logits)), atol=1e-6)
    assert display_state(obj) == (True, 1.0)  # 60 Gaussians: splats
    dg = bpy.context.evaluated_depsgraph_get()
    splats = [np.array(i.matrix_world) for i in dg.object_instances
              if i.is_instance and i.parent and i.parent.original == obj and i.object.type == "MESH"]
    assert len(splats) == 60
    centres = np.array([m[:3, 3] for m in splats])
    for k in (0, 7, 33):
        want = np.eye(4)
        rot = np.array(Quaternion((g.quats[k] / np.linalg.norm(g.quats[k])).tolist()).to_matrix())
        want[:3, :3] = rot * np.exp(g.log_scales[k]) * SPLAT_SIGMAS
        want[:3, 3] = g.means[k]
        m = splats[int(np.argmin(np.linalg.norm(centres - g.means[k], axis=1)))]
        np.testing.assert_allclose(m, want, atol=1e-5, err_msg=f"Gaussian {k}")
    inst = next(n for n in obj.modifiers[DISPLAY_MODIFIER].node_group.nodes
                if n.bl_idname == "GeometryNodeInstanceOnPoints")
    mat = inst.outputs["Instances"].links[0].to_node.inputs["Material"].default_value
    attrs = {n.attribute_name: n.attribute_type for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeAttribute"}
    assert attrs == {COLOR_ATTRIBUTE: "INSTANCER", "poi_alpha": "INSTANCER"}
    # point display and the size multiplier
    set_display(obj, splats=False, size=2.5)
    assert display_state(obj) == (False, 2.5)
    dg = bpy.context.evaluated_depsgraph_get()
    kinds = [i.object.type for i in dg.object_instances if i.is_instance and i.parent and i.parent.original == obj]
    assert "MESH" not in kinds and "POINTCLOUD" in kinds
    cloud = next(i.object for i in dg.object_instances if i.is_instance and i.parent
                 and i.parent.original == obj and i.object.type == "POINTCLOUD")
    assert len(cloud.data.points) == 60
    assert obj.modifiers[DISPLAY_MODIFIER].node_group is not None


def test_quaternion_to_euler_matches_blender(fresh_bpy):
    from mathutils import Euler, Quaternion

    from pipeline.blender.gaussians import quats_to_euler_xyz

    rng = np.random.default_rng(3)
    q = np.concatenate([rng.normal(size=(200, 4)), [[1, 0, 0, 0], [0, 1, 0, 0], [0.7071, 0, 0.7071, 0],
                                                      [0.7071, 0, -0.7071, 0]]]).astype(np.float32)
    e = quats_to_euler_xyz(q)
    for qk, ek in zip(q, e):
        want = np.array(Quaternion((qk / np.linalg.norm(qk)).tolist()).to_matrix())
        np.testing.assert_allclose(np.array(Euler(ek.tolist(), "XYZ").to_matrix()), want, atol=2e-6)


def test_large_models_start_as_points(fresh_bpy, tmp_path, monkeypatch):
    import pipeline.blender.gaussians as bg

    monkeypatch.setattr(bg, "SPLAT_LIMIT", 50)
    obj = bg.import_gaussians(write_ply_arrays(tmp_path / "big.ply", scene_arrays(n=60)))
    assert bg.display_state(obj) == (False, 1.0)
    with pytest.raises(InputError, match="display size must be > 0"):
        bg.set_display(obj, size=0)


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
    from pipeline.blender.gaussians import camera_from_blender

    # the pose Blender hands over (its float32 matrix), rendered directly: the same float32 picture
    direct = render(read_ply(path), *camera_from_blender(cam_obj, bpy.context.scene), backend="cpu")
    assert direct["alpha"].mean() > 0.3  # a real picture, not an empty frame
    np.testing.assert_array_equal(rgba[..., :3], direct["rgb"].clamp(0, 1).numpy())
    np.testing.assert_array_equal(rgba[..., 3], direct["alpha"].numpy())
    img = bpy.data.images[PREVIEW_IMAGE_NAME]
    assert tuple(img.size) == (48, 32)
    px = np.empty(48 * 32 * 4, np.float32)
    img.pixels.foreach_get(px)
    np.testing.assert_allclose(px.reshape(32, 48, 4)[::-1], rgba, atol=0.51 / 255)  # 8-bit; bottom row first
    assert cam_obj.data.show_background_images and cam_obj.data.background_images[0].image == img

    # the non-blocking form (UI) hands back the running job; its result is the same picture
    job = preview_through_camera(bpy.context.scene, obj, wait=False)
    assert isinstance(job, PreviewJob)
    try:
        np.testing.assert_array_equal(job.wait(300), rgba)
    finally:
        job.cleanup()
    assert not job.workdir.exists()
    from pipeline.blender.gaussians import last_preview_error

    assert last_preview_error(bpy.context.scene) == ""


def test_render_cli_takes_negative_numbers_and_pose_json(tmp_path):
    """The job's command line: a rotation entry like -4.37e-08 after --R is a value, not an option;
    --pose-json gives the same picture; a bad pose file is a one-line error naming it."""
    import json
    import subprocess

    from pipeline.gaussians.render import main

    path = write_ply_arrays(tmp_path / "splats.ply", scene_arrays())
    R = np.array([[1, 0, 0], [0, -4.371138828673793e-08, -1], [0, 1, -4.371138828673793e-08]])
    t = np.array([0.0, 0.0, 2.5])
    cam = [48, 32, 50.0, 53.0, 23.1, 16.6]
    assert main(["--ply", str(path), "--camera", *map(repr, cam), "--R", *map(repr, R.ravel().tolist()),
                 "--t", *map(repr, t.tolist()), "--out", str(tmp_path / "a.npy"), "--backend", "cpu"]) == 0
    (tmp_path / "pose.json").write_text(json.dumps({"camera": dict(zip(["width", "height", "fx", "fy", "cx", "cy"],
                                                                       cam)), "R": R.tolist(), "t": t.tolist()}))
    assert main(["--ply", str(path), "--pose-json", str(tmp_path / "pose.json"), "--out", str(tmp_path / "b.npy"),
                 "--backend", "cpu"]) == 0
    a, b = np.load(tmp_path / "a.npy"), np.load(tmp_path / "b.npy")
    direct = render(read_ply(path), PinholeCamera(48, 32, 50.0, 53.0, 23.1, 16.6), R, t, backend="cpu")
    assert a.dtype == np.float32 and a.shape == (32, 48, 4) and direct["alpha"].mean() > 0.1
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a[..., :3], direct["rgb"].clamp(0, 1).numpy())
    (tmp_path / "bad.json").write_text('{"camera": {}}')
    proc = subprocess.run([sys.executable, "-m", "pipeline.gaussians.render", "--ply", str(path), "--pose-json",
                           str(tmp_path / "bad.json"), "--out", str(tmp_path / "c.npy")], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "bad.json: not a pose file" in proc.stderr, proc.stderr


def test_preview_in_a_blender_process_without_job_packages(tmp_path):
    """The add-on's Preview Through Camera in a bpy process where PIL, torch, cv2 and OpenEXR do
    not import (as in a real Blender), the job in .venv/bin/python: the preview Image equals the
    pipeline's render of that view (PSNR >= 40 dB) through a camera whose R holds -4.4e-08
    entries; a job that exits 1 puts its message in the operator's error and the panel's."""
    import json

    from addon_helpers import BLOCK_JOB_PACKAGES, GAUSSIAN_PREVIEW_BODY, check_gaussian_preview, gaussian_preview_case
    from addon_helpers import run_addon_script

    pytest.importorskip("bpy")
    case = gaussian_preview_case(tmp_path)
    result = run_addon_script(GAUSSIAN_PREVIEW_BODY, tmp_path, args=[json.dumps(case)], prelude=BLOCK_JOB_PACKAGES,
                              timeout=900)
    value = check_gaussian_preview(case, result)
    print(f"preview PSNR against the pipeline's render: {value:.1f} dB")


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
