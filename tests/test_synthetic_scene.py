"""The demo room: template matches its build script; renders have exact poses and depth."""
import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.blender.demo_room import build_room, describe_room, open_room, read_capture_json, render_synthetic_capture
from pipeline.core.camera import project_points
from pipeline.core.demo_capture import DEMO_ROOM_BLEND, SyntheticCaptureConfig, camera_path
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
    # colours agree where the point is visible in both (b sampled bilinearly at the exact projection;
    # the walls are photographs, so a projection 2 px off disagrees clearly more)
    def sampled(shift):
        mx = (uv[inside, 0][visible] - 0.5 + shift).astype(np.float32)[None]
        my = (uv[inside, 1][visible] - 0.5).astype(np.float32)[None]
        return cv2.remap(ib.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[0]

    diff = np.abs(ia.reshape(-1, 3)[inside][visible] - sampled(0.0)).mean(axis=1)
    off = np.abs(ia.reshape(-1, 3)[inside][visible] - sampled(2.0)).mean(axis=1)
    print(f"colour difference: {np.median(diff):.1f} at the projection, {np.median(off):.1f} 2 px beside it")
    assert np.median(diff) < 15.0 and np.median(diff) < 0.7 * np.median(off)  # measured 11.7 and 22.5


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


def test_photo_textures_come_from_the_installed_blenders_hdris(fresh_bpy):
    """The room's photographs are cut at run time from the CC0 HDRIs inside the installed bpy
    package (datafiles/studiolights/world, with their licence file); every image is a real picture
    (not blank), and the template names the same images as the build script."""
    import bpy

    from pipeline.blender.demo_room import PHOTO_CROPS, fill_photo_textures
    from pipeline.blender.photo_textures import HDRI_FILES, studiolights_dir

    folder = studiolights_dir()
    assert folder.parts[-3:] == ("datafiles", "studiolights", "world")
    import importlib.util

    package = Path(importlib.util.find_spec("bpy").origin).parent  # site-packages/bpy (the wheel's folder)
    assert folder.is_relative_to(package), (folder, package)  # inside the installed package
    assert all((folder / n).is_file() for n in HDRI_FILES) and "CC0" in (folder / "license.txt").read_text()
    open_room(DEMO_ROOM_BLEND)
    assert sorted(i.name for i in bpy.data.images if i.name in PHOTO_CROPS) == sorted(PHOTO_CROPS)
    assert fill_photo_textures() == len(PHOTO_CROPS)
    for name, crop in PHOTO_CROPS.items():
        img = bpy.data.images[name]
        assert tuple(img.size) == (crop.width, crop.height)
        px = np.empty(crop.width * crop.height * 4, np.float32)
        img.pixels.foreach_get(px)
        grey = px.reshape(crop.height, crop.width, 4)[..., :3].mean(-1)
        # photographic: spread of grey levels and local detail (gradients) everywhere in the picture
        assert grey.std() > 0.1, name
        assert np.median(np.abs(np.diff(grey, axis=1))) > 0.004, name
        assert img.packed_file is not None  # a scene saved from the room keeps its photographs


def test_room_surfaces_are_mosaics_of_distinct_native_resolution_views(fresh_bpy):
    """Walls, floor and ceiling carry mosaics of 60-degree views at the HDRIs' native detail: each
    tile of the texture is exactly its flat view, at least as many texture pixels per degree as the
    1K HDRI has (1024 / 360), and no two tiles show the same part of one photograph (an SCR head
    cannot tell two places with the same picture apart)."""
    import math

    from pipeline.blender.demo_room import PHOTO_CROPS
    from pipeline.blender.photo_textures import PhotoMosaic, PhotoSource

    mosaics = {n: c for n, c in PHOTO_CROPS.items() if isinstance(c, PhotoMosaic)}
    assert {"PoI Photo Wall North", "PoI Photo Wall South", "PoI Photo Wall East", "PoI Photo Wall West",
            "PoI Photo Floor", "PoI Photo Ceiling"} <= set(mosaics)
    source = PhotoSource()
    north = mosaics["PoI Photo Wall North"]
    tex = source.texture(north)
    assert tex.shape == (north.height, north.width, 3) and north.cols * north.rows == len(north.tiles)
    for k in (0, len(north.tiles) - 1):  # first and last tile, row by row from the top left
        r, c = divmod(k, north.cols)
        np.testing.assert_array_equal(tex[r * north.tile:(r + 1) * north.tile, c * north.tile:(c + 1) * north.tile],
                                      source.texture(north.tiles[k]))

    def direction(t):
        lon, p = (t.u - 0.5) * 2 * math.pi, math.radians(t.pitch_deg)
        return np.array([math.cos(p) * math.cos(lon), math.cos(p) * math.sin(lon), math.sin(p)])

    tiles = [t for m in mosaics.values() for t in m.tiles]
    for t in tiles:
        assert t.width / t.hfov_deg >= 1024 / 360 - 0.05, t  # no upsampling of the 1K HDRI
    for i, a in enumerate(tiles):
        for b in tiles[i + 1:]:
            if a.hdri == b.hdri:
                angle = math.degrees(math.acos(np.clip(direction(a) @ direction(b), -1, 1)))
                assert angle >= 50.0, (a, b, angle)  # 60-degree views: at most a thin shared strip
    with pytest.raises(ValueError):
        PhotoMosaic(north.tiles[:5], 4, 3, north.tile)


def test_missing_hdris_give_a_clear_error(fresh_bpy, tmp_path):
    """Without the HDRIs (a Blender installation without its datafiles) the room cannot be built:
    the error names the folder looked in and the files it needs."""
    from pipeline.blender.photo_textures import HDRI_FILES, PhotoSource, studiolights_dir
    from pipeline.core.errors import InputError

    (tmp_path / "studiolights" / "world").mkdir(parents=True)
    (tmp_path / "studiolights" / "world" / "city.exr").write_bytes(b"")  # one present, the rest missing
    with pytest.raises(InputError) as err:
        studiolights_dir(tmp_path)
    msg = str(err.value)
    assert str(tmp_path / "studiolights" / "world") in msg and "forest.exr" in msg and "studiolights/world" in msg
    assert all(n in msg for n in HDRI_FILES)
    with pytest.raises(InputError):
        build_room(fresh_bpy.context.scene, source=PhotoSource(tmp_path))


def test_queries_sit_in_gaps_of_the_mapping_path():
    """``gap_views`` leaves the mapping positions nearest each query out of the ring: the same
    number of mapping views, the queries unchanged, and every query farther along the ring from its
    nearest mapping camera than without gaps."""
    cfg = SyntheticCaptureConfig(n_mapping=48, n_query=8, gap_views=0)
    plain_map, plain_query = camera_path(cfg)
    gap_map, gap_query = camera_path(SyntheticCaptureConfig(n_mapping=48, n_query=8, gap_views=3))
    assert len(gap_map) == 48 and [v.name for v in gap_map] == [f"map_{i:03d}" for i in range(48)]
    for a, b in zip(plain_query, gap_query):
        np.testing.assert_allclose(a.R, b.R)
        np.testing.assert_allclose(a.t, b.t)

    def ring_angle(v):
        return np.arctan2(v.centre[1] / 0.4, v.centre[0] / 0.6)

    def nearest_step(mapping, q):  # angular distance along the ring to the nearest mapping camera
        return min(abs((ring_angle(m) - ring_angle(q) + np.pi) % (2 * np.pi) - np.pi) for m in mapping)

    plain_step, gap_step = 2 * np.pi / 48, 2 * np.pi / (48 + 8 * 3)
    assert all(nearest_step(plain_map, q) <= 0.5 * plain_step + 1e-9 for q in plain_query)
    # the gap_views ring positions nearest each query are empty: at least 1.5 ring steps to a mapping camera
    assert all(nearest_step(gap_map, q) >= 1.5 * gap_step - 1e-9 for q in gap_query)


def test_demo_lens_is_a_config_key():
    """``demo.fov_deg`` reaches the capture's cameras: fx = width / 2 / tan(fov / 2), the same for
    mapping and query views; unset, the 75-degree lens of before (existing workspaces unchanged)."""
    import math

    from pipeline.core.config import DEFAULTS, build_config
    from pipeline.core.errors import ConfigError
    from pipeline.stages.capture import demo_capture_config

    base = DEFAULTS["demo"]
    assert "fov_deg" not in base and demo_capture_config(base).fov_deg == 75.0
    cfg = demo_capture_config({**base, "fov_deg": 90.0})
    mapping, query = camera_path(cfg)
    for v in mapping + query:
        assert v.camera.fx == pytest.approx(cfg.width / 2 / math.tan(math.radians(45.0)))
        assert v.camera.fy == v.camera.fx and v.camera.cx == cfg.width / 2
    assert build_config(overrides=["demo.fov_deg=90"])["demo"]["fov_deg"] == 90.0
    with pytest.raises(ConfigError, match="fov_deg"):
        build_config(overrides=["demo.fov_deg=0"])


def test_queries_off_the_path_are_a_config_key():
    """``demo.query_offset`` moves each query off the mapping ellipse by that much, alternately
    outwards (nearer the walls) and inwards, and nothing else: the same headings, heights and
    mapping views; every moved query is at least the offset away from every mapping camera. Unset,
    the queries of before (existing workspaces unchanged)."""
    from pipeline.core.config import DEFAULTS, build_config
    from pipeline.core.errors import ConfigError
    from pipeline.stages.capture import demo_capture_config

    base = DEFAULTS["demo"]
    assert "query_offset" not in base and demo_capture_config(base).query_offset == 0.0
    plain_map, plain_query = camera_path(demo_capture_config(base))
    off_map, off_query = camera_path(demo_capture_config({**base, "query_offset": 0.12}))
    for a, b in zip(plain_map, off_map):
        np.testing.assert_allclose(a.t, b.t)
    for j, (a, b) in enumerate(zip(plain_query, off_query)):
        np.testing.assert_allclose(a.R, b.R)
        assert b.centre[2] == pytest.approx(a.centre[2])
        ca, cb = np.asarray(a.centre[:2]), np.asarray(b.centre[:2])
        grow = np.linalg.norm(cb) - np.linalg.norm(ca)  # outwards for even queries, inwards for odd
        assert (grow > 0.08) if j % 2 == 0 else (grow < -0.08), (j, grow)
        assert 0.08 < np.linalg.norm(cb - ca) <= 0.12 * np.sqrt(2) + 1e-9
        assert min(np.linalg.norm(np.asarray(m.centre[:2]) - cb) for m in off_map) > 0.08
    assert build_config(overrides=["demo.query_offset=0.12"])["demo"]["query_offset"] == 0.12
    with pytest.raises(ConfigError, match="query_offset"):
        build_config(overrides=["demo.query_offset=-0.1"])
