"""Pins the camera formulas of pipeline/core/camera.py (conventions.md), against Blender itself where
Blender is the reference."""
from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.core.camera import (
    BlenderCameraParams,
    PinholeCamera,
    alignment_from_up,
    blender_matrix_from_pose,
    blender_params_from_pinhole,
    camera_centre,
    look_at_pose,
    matrix_to_quat_wxyz,
    pinhole_from_blender_params,
    pixel_rays,
    pose_from_blender_matrix,
    project_points,
    quat_wxyz_to_matrix,
    rotation_angle_deg,
)

CASES = {
    "landscape": PinholeCamera(64, 48, 60.0, 60.0, 32.0, 24.0),
    "portrait": PinholeCamera(48, 64, 55.0, 55.0, 24.0, 32.0),
    "fy_gt_fx": PinholeCamera(64, 48, 50.0, 65.0, 30.25, 27.5),
    "fx_gt_fy": PinholeCamera(48, 64, 70.0, 52.0, 20.0, 35.0),
    "off_centre": PinholeCamera(80, 40, 90.0, 90.0, 51.3, 12.7),
}


def random_pose(rng):
    q = rng.normal(size=4)
    return quat_wxyz_to_matrix(q), rng.normal(size=3)


@pytest.mark.parametrize("name", CASES)
def test_blender_params_round_trip(name):
    cam = CASES[name]
    p = blender_params_from_pinhole(cam)
    assert p.sensor_fit == "HORIZONTAL"
    assert min(p.pixel_aspect_x, p.pixel_aspect_y) == 1.0  # Blender's minimum
    assert math.isclose(p.pixel_aspect_x / p.pixel_aspect_y, cam.fy / cam.fx)
    back = pinhole_from_blender_params(p)
    assert (back.width, back.height) == (cam.width, cam.height)
    np.testing.assert_allclose([back.fx, back.fy, back.cx, back.cy], [cam.fx, cam.fy, cam.cx, cam.cy], rtol=0, atol=1e-12)


def test_shift_formulas_written_out():
    cam = PinholeCamera(100, 50, 80.0, 40.0, 60.0, 30.0)
    p = blender_params_from_pinhole(cam, sensor_width=36.0)
    assert p.lens == pytest.approx(80.0 * 36.0 / 100)
    assert p.shift_x == pytest.approx((50 - 60) / 100)
    assert p.shift_y == pytest.approx((30 - 25) * (80 / 40) / 100)
    assert (p.pixel_aspect_x, p.pixel_aspect_y) == (1.0, 2.0)


def test_auto_fit_portrait_uses_sensor_width():
    # AUTO fit with a portrait frame is vertical in effect, yet Blender uses sensor_width.
    p = BlenderCameraParams(lens=50.0, sensor_width=36.0, sensor_fit="AUTO", shift_x=0.0, shift_y=0.0,
                            resolution_x=480, resolution_y=640, pixel_aspect_x=1.0, pixel_aspect_y=1.0, sensor_height=24.0)
    cam = pinhole_from_blender_params(p)
    assert cam.fx == pytest.approx(50.0 * 640 / 36.0)
    assert cam.fx != pytest.approx(50.0 * 640 / 24.0)


def test_resolution_percentage_scales_intrinsics():
    p = blender_params_from_pinhole(CASES["off_centre"])
    half = pinhole_from_blender_params(p, resolution_percentage=50)
    assert (half.width, half.height) == (40, 20)
    assert half.fx == pytest.approx(45.0) and half.cx == pytest.approx(51.3 / 2)


def test_pose_blender_matrix_round_trip_and_axes():
    rng = np.random.default_rng(1)
    for _ in range(20):
        R, t = random_pose(rng)
        M = blender_matrix_from_pose(R, t)
        # Camera centre is the translation; the camera looks down local -Z = COLMAP +z.
        np.testing.assert_allclose(M[:3, 3], camera_centre(R, t), atol=1e-12)
        np.testing.assert_allclose(-M[:3, 2], R[2], atol=1e-12)
        np.testing.assert_allclose(M[:3, 1], -R[1], atol=1e-12)  # Blender +Y up = -OpenCV y
        R2, t2 = pose_from_blender_matrix(M)
        np.testing.assert_allclose(R2, R, atol=1e-12)
        np.testing.assert_allclose(t2, t, atol=1e-12)
        # Object scale does not change the pose.
        R3, t3 = pose_from_blender_matrix(M @ np.diag([2.0, 2.0, 2.0, 1.0]))
        np.testing.assert_allclose(R3, R, atol=1e-12)
        np.testing.assert_allclose(t3, t, atol=1e-12)


def test_alignment_is_undone_by_export_formula():
    rng = np.random.default_rng(2)
    A = alignment_from_up(rng.normal(size=3), centre=rng.normal(size=3))
    R, t = random_pose(rng)
    R2, t2 = pose_from_blender_matrix(blender_matrix_from_pose(R, t, A), A)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-12)


def test_alignment_from_up_rotates_up_onto_z():
    for up in ([0, -1, 0], [0.3, 0.2, -0.9], [0, 0, 1], [0, 0, -1]):
        A = alignment_from_up(up)
        u = np.asarray(up, float) / np.linalg.norm(up)
        np.testing.assert_allclose(A[:3, :3] @ u, [0, 0, 1], atol=1e-12)
        np.testing.assert_allclose(A[:3, :3] @ A[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(A[:3, :3]) == pytest.approx(1.0)
    A = alignment_from_up([0, 0, 1], centre=[1, 2, 3])
    np.testing.assert_allclose(A[:3, :3] @ [1, 2, 3] + A[:3, 3], 0, atol=1e-12)


def test_quaternion_round_trip_and_angle():
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        R = quat_wxyz_to_matrix(q)
        np.testing.assert_allclose(matrix_to_quat_wxyz(R), q, atol=1e-10)
    Rz = quat_wxyz_to_matrix([math.cos(math.radians(15)), 0, 0, math.sin(math.radians(15))])
    assert rotation_angle_deg(Rz, np.eye(3)) == pytest.approx(30.0)


def test_projection_and_rays_agree_and_opencv_offset():
    cam = CASES["off_centre"]
    uv = np.array([[0.5, 0.5], [51.3, 12.7], [79.5, 39.5]])
    X = pixel_rays(cam, uv) * 3.0
    back, z = project_points(cam, np.eye(3), np.zeros(3), X)
    np.testing.assert_allclose(back, uv, atol=1e-12)
    np.testing.assert_allclose(z, 3.0)
    np.testing.assert_allclose(cam.K_opencv[:2, 2], [50.8, 12.2])
    s = cam.scaled(160, 80)
    assert (s.fx, s.cx, s.cy) == pytest.approx((180.0, 102.6, 25.4))


def test_look_at_pose_centres_target_with_up_on_top():
    R, t = look_at_pose([4.0, -3.0, 1.0], [0.0, 0.0, 0.5], up=(0, 0, 1))
    cam = PinholeCamera(64, 48, 60, 60, 32, 24)
    uv, z = project_points(cam, R, t, np.array([[0, 0, 0.5], [0, 0, 1.5]]))
    np.testing.assert_allclose(uv[0], [32, 24], atol=1e-9)
    assert z[0] > 0 and uv[1, 1] < uv[0, 1]  # a point above the target appears higher in the image


# ---------------------------------------------------------------- against Blender itself


def blender_pixels(bpy, scene, obj, X):
    """Pixels of world points through Blender's own Object.calc_matrix_camera (COLMAP convention)."""
    r = scene.render
    W = int(r.resolution_x * r.resolution_percentage / 100)
    H = int(r.resolution_y * r.resolution_percentage / 100)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    P = np.array(obj.calc_matrix_camera(depsgraph, x=W, y=H, scale_x=r.pixel_aspect_x, scale_y=r.pixel_aspect_y))
    V = np.linalg.inv(np.array(obj.matrix_world))
    h = np.c_[X, np.ones(len(X))] @ (P @ V).T
    ndc = h[:, :2] / h[:, 3:4]
    return np.stack([(ndc[:, 0] + 1) / 2 * W, (1 - ndc[:, 1]) / 2 * H], axis=1)


@pytest.mark.parametrize("name", CASES)
@pytest.mark.parametrize("fit", ["HORIZONTAL", "AUTO"])
def test_formulas_match_blender_projection(fresh_bpy, name, fit):
    bpy = fresh_bpy
    cam = CASES[name]
    p = blender_params_from_pinhole(cam)
    scene = bpy.context.scene
    data = bpy.data.cameras.new("c")
    obj = bpy.data.objects.new("c", data)
    scene.collection.objects.link(obj)
    data.sensor_width, data.lens, data.shift_x, data.shift_y = p.sensor_width, p.lens, p.shift_x, p.shift_y
    data.sensor_fit = fit
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = cam.width, cam.height, 100
    r.pixel_aspect_x, r.pixel_aspect_y = p.pixel_aspect_x, p.pixel_aspect_y
    R, t = look_at_pose([2.0, -3.0, 1.0], [0.1, 0.2, 0.3])
    from mathutils import Matrix

    obj.matrix_world = Matrix(blender_matrix_from_pose(R, t).tolist())
    bpy.context.view_layer.update()
    # Blender as reference: what it renders with must be what pinhole_from_blender_params says.
    actual = pinhole_from_blender_params(BlenderCameraParams(
        data.lens, data.sensor_width, data.sensor_fit, data.shift_x, data.shift_y, r.resolution_x, r.resolution_y,
        r.pixel_aspect_x, r.pixel_aspect_y, data.sensor_height))
    rng = np.random.default_rng(4)
    X = rng.uniform(-0.5, 0.5, size=(50, 3)) + [0.1, 0.2, 0.3]
    expected, _ = project_points(actual, R, t, X)
    np.testing.assert_allclose(blender_pixels(bpy, scene, obj, X), expected, rtol=0, atol=2e-3)
    if fit == "HORIZONTAL":  # and it is the camera we asked for
        ours, _ = project_points(cam, R, t, X)
        np.testing.assert_allclose(blender_pixels(bpy, scene, obj, X), ours, rtol=0, atol=2e-3)
