"""COLMAP import/export in the real bpy module (pipeline/blender/capture.py).

Projection checks use Blender's own bpy_extras.object_utils.world_to_camera_view and
Object.calc_matrix_camera against pycolmap's projection of the same points.
"""
from __future__ import annotations

import os

import numpy as np
import pycolmap
import pytest

bpy = pytest.importorskip("bpy")
from bpy_extras.object_utils import world_to_camera_view  # noqa: E402
from mathutils import Matrix, Vector  # noqa: E402

from pipeline.io import colmap as colmap_io  # noqa: E402

from pipeline.blender import capture as blender_capture
from pipeline.core.camera import pinhole_from_blender_params, pose_from_blender_matrix  # noqa: E402
from pipeline.core.errors import InputError  # noqa: E402
from test_colmap_io import STANDARD, make_model  # noqa: E402

# Blender keeps object matrices and lens/shift in float32: the bound reached on maupertuis
# (points ~13 m away, f = 1847 px) is about 1e-3 px; the tolerance is 0.005 px.
TOL_PX = 0.005


def blender_projections(scene, obj, X):
    """(world_to_camera_view pixels, calc_matrix_camera pixels) for world points X (N, 3)."""
    r = scene.render
    W, H = r.resolution_x, r.resolution_y
    ndc = np.array([tuple(world_to_camera_view(scene, obj, Vector(x))) for x in X])
    a = np.stack([ndc[:, 0] * W, (1 - ndc[:, 1]) * H], axis=1)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    P = np.array(obj.calc_matrix_camera(depsgraph, x=W, y=H, scale_x=r.pixel_aspect_x, scale_y=r.pixel_aspect_y))
    h = np.c_[X, np.ones(len(X))] @ (P @ np.linalg.inv(np.array(obj.matrix_world))).T
    n = h[:, :2] / h[:, 3:4]
    b = np.stack([(n[:, 0] + 1) / 2 * W, (1 - n[:, 1]) / 2 * H], axis=1)
    return a, b


def worst_projection_error(scene, result, model_dir):
    """Max over images of |Blender pixel - pycolmap pixel| for every observed point."""
    rec = pycolmap.Reconstruction(str(model_dir))
    A = result.world_from_colmap
    worst = 0.0
    for obj in result.cameras:
        img = rec.images[obj["colmap_image_id"]]
        cam = rec.cameras[img.camera_id]
        scene.camera = obj
        blender_capture.apply_camera_resolution(scene, obj)
        assert (scene.render.resolution_x, scene.render.resolution_y) == (cam.width, cam.height)
        pids = [p.point3D_id for p in img.points2D if p.has_point3D()]
        assert pids, "every image observes points"
        X = np.array([rec.points3D[p].xyz for p in pids])
        expected = np.array([cam.img_from_cam(img.cam_from_world() * x) for x in X])
        Xb = X @ A[:3, :3].T + A[:3, 3]
        for got in blender_projections(scene, obj, Xb):
            worst = max(worst, float(np.abs(got - expected).max()))
    return worst


def test_maupertuis_projections_match_pycolmap(fresh_bpy, maupertuis):
    scene = bpy.context.scene
    result = blender_capture.import_colmap_model(maupertuis / "reconstruction", scene=scene)
    assert len(result.cameras) == 4 and result.warnings == []
    worst = worst_projection_error(scene, result, maupertuis / "reconstruction")
    print(f"maupertuis: worst Blender-vs-pycolmap projection difference {worst:.2e} px")
    assert worst < TOL_PX


SYNTHETIC = {
    "landscape": [("SIMPLE_PINHOLE", 64, 48, (55.0, 32.0, 24.0))],
    "portrait": [("SIMPLE_PINHOLE", 48, 64, (55.0, 24.0, 32.0))],
    "fy_gt_fx": [("PINHOLE", 64, 48, (50.0, 70.0, 32.0, 24.0))],
    "fx_gt_fy_portrait": [("PINHOLE", 36, 64, (80.0, 56.0, 18.0, 32.0))],
    "off_centre": [("PINHOLE", 80, 40, (70.0, 72.0, 51.3, 12.7))],
    "several_sizes": STANDARD + [("PINHOLE", 96, 32, (90.0, 88.0, 40.0, 17.0))],
}


@pytest.mark.parametrize("case", SYNTHETIC)
def test_synthetic_projections_match_pycolmap(fresh_bpy, tmp_path, case):
    make_model(tmp_path / "m", SYNTHETIC[case], images_per_camera=2, n_points=40)
    scene = bpy.context.scene
    result = blender_capture.import_colmap_model(tmp_path / "m", scene=scene)
    assert worst_projection_error(scene, result, tmp_path / "m") < TOL_PX
    for obj in result.cameras:
        assert obj.data.sensor_fit == "HORIZONTAL"


def test_active_camera_switch_applies_its_resolution(fresh_bpy, tmp_path):
    make_model(tmp_path / "m", STANDARD, images_per_camera=1)
    scene = bpy.context.scene
    blender_capture.install_resolution_handler()
    try:
        result = blender_capture.import_colmap_model(tmp_path / "m", scene=scene)
        portrait = next(o for o in result.cameras if o["colmap_camera_id"] == 2)
        scene.camera = portrait
        bpy.context.view_layer.update()  # fires depsgraph_update_post
        assert (scene.render.resolution_x, scene.render.resolution_y) == (40, 56)
        scene.camera = result.cameras[0]
        scene.frame_set(2)  # frame change fires too (camera markers)
        assert (scene.render.resolution_x, scene.render.resolution_y) == (64, 48)
        assert scene.render.pixel_aspect_x / scene.render.pixel_aspect_y == pytest.approx(66.0 / 60.0)
    finally:
        blender_capture.remove_resolution_handler()


# ---------------------------------------------------------------- regressions of known add-on failures


def _single(tmp_path, camera):
    make_model(tmp_path / "m", [camera], images_per_camera=2, n_points=40)
    scene = bpy.context.scene
    result = blender_capture.import_colmap_model(tmp_path / "m", scene=scene)
    return scene, result


def test_regression_fy_is_not_ignored(fresh_bpy, tmp_path):
    scene, result = _single(tmp_path, ("PINHOLE", 64, 48, (50.0, 65.0, 32.0, 24.0)))
    assert worst_projection_error(scene, result, tmp_path / "m") < TOL_PX
    scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1.0  # what an fx-only importer gives
    assert worst_projection_error_no_apply(scene, result, tmp_path / "m") > 0.5


def test_regression_principal_point_is_not_centred(fresh_bpy, tmp_path):
    scene, result = _single(tmp_path, ("PINHOLE", 64, 48, (60.0, 60.0, 41.0, 17.5)))
    obj = result.cameras[0]
    assert obj.data.shift_x == pytest.approx((32 - 41) / 64) and obj.data.shift_y == pytest.approx((17.5 - 24) / 64)
    assert worst_projection_error(scene, result, tmp_path / "m") < TOL_PX
    for o in result.cameras:
        o.data.shift_x = o.data.shift_y = 0.0  # cx = W/2, cy = H/2
    assert worst_projection_error(scene, result, tmp_path / "m") > 5


def test_regression_portrait_uses_sensor_width(fresh_bpy, tmp_path):
    scene, result = _single(tmp_path, ("SIMPLE_PINHOLE", 48, 64, (55.0, 24.0, 32.0)))
    obj = result.cameras[0]
    assert obj.data.sensor_fit == "HORIZONTAL"  # set explicitly: AUTO would turn vertical for portrait
    assert obj.data.lens == pytest.approx(55.0 * 36.0 / 48, rel=1e-6)
    assert worst_projection_error(scene, result, tmp_path / "m") < TOL_PX
    # A portrait camera in AUTO fit: Blender fits the height to sensor_width (not sensor_height).
    obj.data.sensor_fit = "AUTO"
    scene.camera = obj
    blender_capture.apply_camera_resolution(scene, obj)
    auto = pinhole_from_blender_params(blender_capture.blender_params_of_camera(scene, obj))
    assert auto.fx == pytest.approx(obj.data.lens * 64 / obj.data.sensor_width, rel=1e-6)
    assert auto.fx != pytest.approx(obj.data.lens * 64 / obj.data.sensor_height, rel=1e-2)
    rec = pycolmap.Reconstruction(str(tmp_path / "m"))
    img = rec.images[obj["colmap_image_id"]]
    X = np.array([rec.points3D[p.point3D_id].xyz for p in img.points2D if p.has_point3D()])
    from pipeline.core.camera import project_points

    R, t = pose_from_blender_matrix(np.array(obj.matrix_world))
    expected, _ = project_points(auto, R, t, X)
    for got in blender_projections(scene, obj, X):
        np.testing.assert_allclose(got, expected, atol=TOL_PX)
    # Export writes what Blender renders (the AUTO camera), not the stale imported intrinsics.
    blender_capture.export_colmap_model(tmp_path / "out", cameras=[obj])
    cam = pycolmap.Reconstruction(str(tmp_path / "out")).cameras
    (exported,) = cam.values()
    np.testing.assert_allclose([exported.focal_length_x, exported.focal_length_y], [auto.fx, auto.fy], rtol=1e-9)


def test_regression_field_of_view_comes_from_focal_length(fresh_bpy, tmp_path):
    scene, result = _single(tmp_path, ("SIMPLE_PINHOLE", 64, 48, (30.0, 32.0, 24.0)))
    import math

    fov = result.cameras[0].data.angle_x
    assert math.degrees(fov) == pytest.approx(math.degrees(2 * math.atan(32 / 30.0)), rel=1e-5)
    assert abs(math.degrees(fov) - 45.0) > 20
    assert worst_projection_error(scene, result, tmp_path / "m") < TOL_PX


def worst_projection_error_no_apply(scene, result, model_dir):
    saved = blender_capture.apply_camera_resolution
    blender_capture.apply_camera_resolution = lambda s, o: False  # keep the broken render settings
    try:
        return worst_projection_error(scene, result, model_dir)
    finally:
        blender_capture.apply_camera_resolution = saved


# ---------------------------------------------------------------- point cloud, options, custom properties


def test_point_cloud_attributes_and_ids(fresh_bpy, maupertuis):
    result = blender_capture.import_colmap_model(maupertuis / "reconstruction", background_images=True)
    rec = pycolmap.Reconstruction(str(maupertuis / "reconstruction"))
    mesh = result.points.data
    n = len(mesh.vertices)
    assert n == rec.num_points3D() and len(mesh.edges) == 0
    ids = np.empty(n, np.int32)
    mesh.attributes["colmap_point_id"].data.foreach_get("value", ids)
    counts = np.empty(n, np.int32)
    mesh.attributes["observations"].data.foreach_get("value", counts)
    rgba = np.empty(n * 4, np.float32)
    mesh.color_attributes["Color"].data.foreach_get("color_srgb", rgba)
    co = np.empty(n * 3, np.float32)
    mesh.vertices.foreach_get("co", co)
    for k in range(0, n, 97):
        p = rec.points3D[int(ids[k])]
        assert counts[k] == p.track.length()
        np.testing.assert_array_equal(np.rint(rgba[4 * k:4 * k + 3] * 255).astype(int), p.color)
        np.testing.assert_allclose(co[3 * k:3 * k + 3], p.xyz, rtol=1e-6)
    cam = result.cameras[1]
    img = rec.images[cam["colmap_image_id"]]
    assert cam["colmap_image_name"] == img.name and cam["colmap_camera_id"] == img.camera_id
    bg = cam.data.background_images[0]
    assert cam.data.show_background_images and os.path.basename(bg.image.filepath) == img.name
    assert tuple(bg.image.size) == (1919, 1079)
    assert result.points.name in result.collection.objects and cam.name in result.collection.children[0].objects


def test_up_axis_from_cameras_and_gravity(fresh_bpy, tmp_path):
    make_model(tmp_path / "m", STANDARD)
    rec = pycolmap.Reconstruction(str(tmp_path / "m"))
    # Tilt the whole model so its up is no longer +Z, as SfM output usually is.
    tilt = pycolmap.Sim3d(1.0, pycolmap.Rotation3d(np.array([0.7, -0.4, 0.2])), np.array([1.0, 2.0, 3.0]))
    rec.transform(tilt)
    rec.write_binary(str(tmp_path / "m"))
    scene = bpy.context.scene
    result = blender_capture.import_colmap_model(tmp_path / "m", scene=scene, up_axis="CAMERAS")
    ups = np.array([np.array(o.matrix_world)[:3, 1] for o in result.cameras])  # Blender camera +Y = up
    mean_up = ups.mean(axis=0) / np.linalg.norm(ups.mean(axis=0))
    np.testing.assert_allclose(mean_up, [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(np.array(scene["poi_world_from_colmap"]).reshape(4, 4), result.world_from_colmap)
    # Gravity: the tilted model's "down" is tilt applied to -Z.
    bpy.ops.wm.read_factory_settings(use_empty=True)
    gravity = tilt.rotation.matrix() @ np.array([0.0, 0.0, -1.0])
    result = blender_capture.import_colmap_model(tmp_path / "m", up_axis="GRAVITY", gravity=gravity)
    np.testing.assert_allclose(result.world_from_colmap[:3, :3] @ -gravity, [0, 0, 1], atol=1e-9)  # upright; yaw is free
    # Export undoes it.
    blender_capture.export_colmap_model(tmp_path / "out")
    again, _ = colmap_io.read_model(tmp_path / "out")
    for v in again.views:
        pose = rec.images[v.image_id].cam_from_world()
        np.testing.assert_allclose(v.R, pose.rotation.matrix(), atol=1e-9)
        np.testing.assert_allclose(v.t, pose.translation, atol=1e-9)


def test_distorted_import_warns_and_undistort_option(fresh_bpy, tmp_path):
    import cv2

    make_model(tmp_path / "m", [("OPENCV", 64, 48, (60.0, 60.0, 32.0, 24.0, -0.2, 0.05, 0.0, 0.0))], images_per_camera=2)
    (tmp_path / "images").mkdir()
    for i in (1, 2):
        cv2.imwrite(str(tmp_path / "images" / f"img_{i:03d}.png"), np.full((48, 64, 3), 90, np.uint8))
    result = blender_capture.import_colmap_model(tmp_path / "m")
    assert len(result.warnings) == 1 and "OPENCV" in result.warnings[0] and "k1=-0.2" in result.warnings[0]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    result = blender_capture.import_colmap_model(tmp_path / "m", undistort=True, undistort_dir=tmp_path / "und",
                                                 background_images=True)
    assert "undistorted" in result.warnings[0] and len(result.warnings) == 1
    assert {o["colmap_model"] for o in result.cameras} == {"PINHOLE"}
    assert result.cameras[0].data.background_images[0].image.filepath.startswith(str(tmp_path / "und" / "images"))


# ---------------------------------------------------------------- export


@pytest.mark.parametrize("binary", [True, False])
def test_round_trip_import_export(fresh_bpy, tmp_path, maupertuis, binary):
    source = maupertuis / "reconstruction"
    blender_capture.import_colmap_model(source, up_axis="CAMERAS")
    out = blender_capture.export_colmap_model(tmp_path / "out", binary=binary)
    assert out.num_images == 4 and out.num_points == 1039
    assert os.path.isfile(tmp_path / "out" / ("cameras.bin" if binary else "cameras.txt"))
    a = pycolmap.Reconstruction(str(source))
    b = pycolmap.Reconstruction(str(tmp_path / "out"))
    for iid, img in a.images.items():
        other = b.images[iid]
        assert other.name == img.name and other.camera_id == img.camera_id
        qa = np.asarray(img.cam_from_world().rotation.quat)
        qb = np.asarray(other.cam_from_world().rotation.quat)
        np.testing.assert_allclose(qb, qa / np.linalg.norm(qa), atol=1e-6)
        np.testing.assert_allclose(other.cam_from_world().translation, img.cam_from_world().translation, atol=1e-6)
    for cid, cam in a.cameras.items():
        assert b.cameras[cid].model == cam.model and list(b.cameras[cid].params) == list(cam.params)
        assert (b.cameras[cid].width, b.cameras[cid].height) == (cam.width, cam.height)
    for pid, p in a.points3D.items():
        q = b.points3D[pid]
        np.testing.assert_allclose(q.xyz, p.xyz, rtol=0, atol=1e-5)  # vertices are float32
        assert list(q.color) == list(p.color) and q.track.length() == p.track.length()


def test_moved_and_hand_placed_cameras_export_what_blender_renders(fresh_bpy, tmp_path, maupertuis):
    scene = bpy.context.scene
    result = blender_capture.import_colmap_model(maupertuis / "reconstruction")
    moved = result.cameras[0]
    moved.location.x += 0.5
    moved.data.lens *= 1.1
    data = bpy.data.cameras.new("hand")
    data.lens, data.sensor_width, data.shift_x, data.shift_y, data.sensor_fit = 28.0, 36.0, 0.05, -0.02, "AUTO"
    hand = bpy.data.objects.new("hand", data)
    scene.collection.objects.link(hand)
    hand.matrix_world = Matrix.Translation((1.0, 2.0, 3.0)) @ Matrix.Rotation(0.3, 4, "X")
    scene.camera = hand  # the scene's render settings are what a hand-placed camera renders with
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 320, 200, 50
    scene.render.pixel_aspect_x, scene.render.pixel_aspect_y = 1.0, 1.25
    bpy.context.view_layer.update()
    out = blender_capture.export_colmap_model(tmp_path / "out", binary=False)
    assert out.num_images == 5
    rec = pycolmap.Reconstruction(str(tmp_path / "out"))
    hand_img = rec.find_image_with_name("hand.png")
    cam = rec.cameras[hand_img.camera_id]
    expected = pinhole_from_blender_params(blender_capture.blender_params_of_camera(scene, hand))
    assert cam.model.name == "PINHOLE" and (cam.width, cam.height) == (160, 100)
    np.testing.assert_allclose(cam.params, [expected.fx, expected.fy, expected.cx, expected.cy], rtol=1e-12)
    R, t = pose_from_blender_matrix(np.array(hand.matrix_world))
    np.testing.assert_allclose(hand_img.cam_from_world().rotation.matrix(), R, atol=1e-7)
    # Blender's own projection through the hand camera equals pycolmap's through the exported model.
    X = np.array([[1.2, 2.5, -1.0], [0.8, 2.9, -0.5], [1.0, 3.3, -2.0]])
    expected_px = np.array([cam.img_from_cam(hand_img.cam_from_world() * x) for x in X])
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = 160, 100, 100
    for got in blender_projections(scene, hand, X):
        np.testing.assert_allclose(got, expected_px, atol=TOL_PX)
    # The moved camera got a new pose and its own PINHOLE camera; the others kept camera 1.
    moved_img = rec.images[moved["colmap_image_id"]]
    assert moved_img.camera_id != 1
    assert rec.cameras[moved_img.camera_id].focal_length_x == pytest.approx(1847.53 * 1.1, rel=1e-6)
    assert moved_img.projection_center()[0] == pytest.approx(np.array(moved.matrix_world)[0, 3], abs=1e-5)
    assert rec.images[result.cameras[1]["colmap_image_id"]].camera_id == 1


# ---------------------------------------------------------------- bad input leaves the scene unchanged


def scene_state():
    return (len(bpy.data.objects), len(bpy.data.cameras), len(bpy.data.meshes), len(bpy.data.collections),
            len(bpy.data.images), "poi_world_from_colmap" in bpy.context.scene)


@pytest.mark.parametrize("problem", ["missing", "truncated", "unknown_model", "nan_pose", "missing_image"])
def test_bad_input_leaves_scene_unchanged(fresh_bpy, tmp_path, problem):
    binary = problem in ("truncated",)
    make_model(tmp_path / "m", STANDARD, binary=binary)
    d = tmp_path / "m"
    if problem == "missing":
        os.remove(d / "images.txt")
    elif problem == "truncated":
        with open(d / "points3D.bin", "r+b") as f:
            f.truncate((d / "points3D.bin").stat().st_size - 7)
    elif problem == "unknown_model":
        (d / "cameras.txt").write_text((d / "cameras.txt").read_text().replace("PINHOLE", "PINHOLEX"))
    elif problem == "nan_pose":
        lines = (d / "images.txt").read_text().splitlines()
        k = next(i for i, ln in enumerate(lines) if ln.endswith("img_003.png"))
        lines[k] = lines[k].replace(lines[k].split()[5], "inf", 1)
        (d / "images.txt").write_text("\n".join(lines) + "\n")
    else:
        lines = (d / "points3D.txt").read_text().splitlines()
        k = next(i for i, ln in enumerate(lines) if not ln.startswith("#") and len(ln.split()) > 8)
        tokens = lines[k].split()
        tokens[8] = "4242"
        lines[k] = " ".join(tokens)
        (d / "points3D.txt").write_text("\n".join(lines) + "\n")
    before = scene_state()
    with pytest.raises(InputError) as info:
        blender_capture.import_colmap_model(d, background_images=True)
    assert str(d) in str(info.value)
    assert scene_state() == before
