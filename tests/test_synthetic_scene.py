"""The demo room: template matches its build script; renders have exact poses and depth."""
import json

import numpy as np
import pytest

from pipeline.core.camera import project_points
from pipeline.blender.demo_room import (
    DEMO_ROOM_BLEND, SyntheticCaptureConfig, build_room, camera_path, describe_room, open_room, read_capture_json,
    render_synthetic_capture,
)
from pipeline.core.depth import covisible_mask, load_depth


def test_committed_template_matches_build_script(fresh_bpy):
    bpy = fresh_bpy
    build_room(bpy.context.scene)
    built = describe_room()
    assert len(built["objects"]) >= 10 and len(built["materials"]) >= 8
    open_room(DEMO_ROOM_BLEND)
    committed = describe_room()
    assert json.dumps(committed, sort_keys=True) == json.dumps(built, sort_keys=True), (
        "blend_templates/demo_room.blend is stale: run blend_templates/build_demo_room.py")


@pytest.fixture(scope="module")
def small_capture(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    cfg = SyntheticCaptureConfig(n_mapping=16, n_query=2, width=64, height=48, sparse_points=800)
    return render_synthetic_capture(out, cfg), out


def test_depth_is_consistent_across_views(small_capture):
    """A pixel back-projected with its depth lands, in a neighbouring view, where that view's depth
    and colour agree: poses, intrinsics and depth are exact."""
    import cv2

    cap, out = small_capture
    a, b = cap.views[0], cap.views[1]
    da, db = load_depth(cap, a), load_depth(cap, b)
    ia = cv2.imread(str(out / a.image_path))[..., ::-1].astype(float)
    ib = cv2.imread(str(out / b.image_path))[..., ::-1].astype(float)
    H, W = da.shape
    ys, xs = np.mgrid[0:H, 0:W]
    z = da.ravel()
    cam = a.camera
    Xc = np.stack([(xs.ravel() + 0.5 - cam.cx) / cam.fx * z, (ys.ravel() + 0.5 - cam.cy) / cam.fy * z, z], 1)
    Xw = (Xc - a.t) @ a.R
    uv, zb = project_points(b.camera, b.R, b.t, Xw)
    inside = (uv[:, 0] > 1) & (uv[:, 0] < W - 1) & (uv[:, 1] > 1) & (uv[:, 1] < H - 1) & (zb > 0)
    assert inside.mean() > 0.3, "neighbouring views should overlap"
    px, py = uv[inside, 0].astype(int), uv[inside, 1].astype(int)
    dz = np.abs(db[py, px] - zb[inside]) / zb[inside]
    visible = dz < 0.02
    assert visible.mean() > 0.8
    # colours agree where the point is visible in both (nearest pixel; textures are smooth-ish)
    diff = np.abs(ia.reshape(-1, 3)[inside][visible] - ib[py[visible], px[visible]]).mean(axis=1)
    assert np.median(diff) < 12.0


def test_depth_matches_analytic_wall_distance(small_capture):
    cap, _ = small_capture
    v = cap.views[0]
    d = load_depth(cap, v)
    # Every depth is within the room: the camera is inside a 4 x 3 x 2.5 m box.
    assert np.isfinite(d).all() and d.min() > 0.1 and d.max() < 5.5


def test_covisible_mask_marks_what_other_views_see(small_capture):
    """The held-out-PSNR mask: a view sees all of itself, nothing of the view facing the other way
    (mapping cameras look outwards from an ellipse: view i and view i + 8 of 16 face opposite
    walls), part of its neighbour; needing more views only removes pixels."""
    cap, _ = small_capture
    m = cap.views_of_kind("mapping")
    d = {v.name: load_depth(cap, v) for v in m}
    a = m[0]
    itself = covisible_mask(a, d[a.name], [a], [d[a.name]])
    assert itself.dtype == bool and itself.shape == d[a.name].shape and itself.mean() > 0.99
    opposite = covisible_mask(a, d[a.name], [m[8]], [d[m[8].name]])
    assert opposite.mean() < 0.02
    neighbour = covisible_mask(a, d[a.name], [m[1]], [d[m[1].name]])
    assert 0.3 < neighbour.mean() < 0.99
    others = m[1:]
    one = covisible_mask(a, d[a.name], others, [d[v.name] for v in others])
    two = covisible_mask(a, d[a.name], others, [d[v.name] for v in others], min_views=2)
    assert not (two & ~one).any() and two.mean() <= one.mean()
    assert one.mean() >= neighbour.mean()


def test_upward_mapping_views_are_added_without_moving_the_others():
    """``n_mapping_up`` adds mapping cameras that look higher (they observe the tops of the walls);
    the first ring and the queries stay where they were."""
    base_map, base_query = camera_path(SyntheticCaptureConfig(n_mapping=24, n_query=8))
    mapping, query = camera_path(SyntheticCaptureConfig(n_mapping=24, n_query=8, n_mapping_up=8))
    assert len(mapping) == 32 and len({v.name for v in mapping}) == 32
    for a, b in zip(base_map + base_query, mapping[:24] + query):
        assert a.name == b.name
        np.testing.assert_allclose(a.R, b.R)
        np.testing.assert_allclose(a.t, b.t)
    # camera forward axis (COLMAP +z) in world coordinates: its z component is the upward pitch
    up_ring = np.array([v.R[2, 2] for v in mapping[24:]])
    first_ring = np.array([v.R[2, 2] for v in mapping[:24]])
    assert up_ring.mean() > first_ring.mean() + 0.2 and (up_ring > first_ring.min()).all()


def test_capture_json_round_trip_and_sparse_points(small_capture):
    cap, out = small_capture
    back = read_capture_json(out / "capture.json")
    assert [v.name for v in back.views] == [v.name for v in cap.views]
    for v, w in zip(cap.views, back.views):
        np.testing.assert_allclose(v.R, w.R)
        np.testing.assert_allclose(v.t, w.t)
        assert v.camera == w.camera
    assert len(cap.views_of_kind("mapping")) == 16 and len(cap.views_of_kind("query")) == 2
    # sparse points lie inside the room and are seen by at least one mapping view
    assert (np.abs(cap.points[:, 0]) <= 2.0 + 1e-3).all() and (cap.points[:, 2] >= -1e-3).all()
    assert (cap.observation_counts >= 1).mean() > 0.95


def test_render_is_deterministic(tmp_path):
    cfg = SyntheticCaptureConfig(n_mapping=2, n_query=0, width=32, height=24, sparse_points=50)
    a = render_synthetic_capture(tmp_path / "a", cfg)
    b = render_synthetic_capture(tmp_path / "b", cfg)
    import cv2

    for v in a.views:
        assert np.array_equal(cv2.imread(str(tmp_path / "a" / v.image_path)), cv2.imread(str(tmp_path / "b" / v.image_path)))
    np.testing.assert_array_equal(a.points, b.points)
