"""Layered view EXRs (pipeline.io.exr): layout, round trip, header conventions, add_layers, guards, CLI.

Every file is written to disk and read back with the OpenEXR bindings; nothing is mocked.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import OpenEXR
import pytest
from PIL import Image

import pipeline
from pipeline.io import exr as exr_io
from pipeline.core.camera import PinholeCamera, look_at_pose, pose_from_camera_to_world, project_points
from pipeline.core.errors import InputError

ROOT = Path(__file__).resolve().parents[1]


def raw_channels(path) -> dict[str, np.ndarray]:
    """Channels read directly with the bindings (independent of exr_io's reader)."""
    with OpenEXR.File(str(path), separate_channels=True) as f:
        return {name: np.array(ch.pixels) for name, ch in f.channels().items()}


def raw_header(path) -> dict:
    with OpenEXR.File(str(path), header_only=True) as f:
        return dict(f.header())


def bits(a: np.ndarray) -> np.ndarray:
    """Bit pattern of a float array (NaN payloads included) for bit-exact comparisons."""
    return a.view({2: np.uint16, 4: np.uint32}[a.dtype.itemsize])


@pytest.fixture(scope="module")
def kitchen_view(redkitchen):
    """A real 640x480 frame: colour, depth in metres (0 = invalid -> NaN-free 0), pose, intrinsics."""
    rgb8 = np.asarray(Image.open(redkitchen / "frame-000000.color.jpg").convert("RGB"))
    rgb = (rgb8.astype(np.float32) / 255.0) ** 2.2
    depth_mm = np.asarray(Image.open(redkitchen / "frame-000000.depth.png")).astype(np.float32)
    depth = np.where((depth_mm > 0) & (depth_mm < 65535), depth_mm / 1000.0, 0.0).astype(np.float32)
    R, t = pose_from_camera_to_world(np.loadtxt(redkitchen / "frame-000000.pose.txt"))
    cam = PinholeCamera(640, 480, 585.0, 585.0, 320.0, 240.0)
    return dict(rgb=rgb, depth=depth, R=R, t=t, camera=cam)


def small_view(H=13, W=20, seed=0):
    rng = np.random.default_rng(seed)
    cam = PinholeCamera(W, H, 30.0, 33.0, W / 2 + 0.3, H / 2 - 0.2)
    R, t = look_at_pose([1.0, 2.0, 3.0], [0.0, 0.1, 0.0])
    return dict(
        rgb=rng.random((H, W, 3)).astype(np.float16),
        alpha=rng.random((H, W)).astype(np.float16),
        depth=(rng.random((H, W)) * 4 + 0.5).astype(np.float32),
        camera=cam, R=R, t=t,
    ), rng


# ---------------------------------------------------------------- layout and round trip

def test_round_trip_of_real_frame_is_bit_exact_with_documented_layout(tmp_path, kitchen_view):
    v = kitchen_view
    H, W = v["depth"].shape
    rng = np.random.default_rng(1)
    refined = np.clip(v["rgb"] + rng.normal(0, 0.01, v["rgb"].shape), 0, 1).astype(np.float16)
    poi = (rng.random((H, W)) > 0.3).astype(np.float16)
    err = (rng.random((H, W)) * 30).astype(np.float32)
    err[:, :17] = np.nan  # never evaluated
    coords = rng.normal(0, 2, (H, W, 3)).astype(np.float32)
    path = exr_io.write_view_exr(tmp_path / "view_0000.exr", rgb=v["rgb"], depth=v["depth"], refined=refined,
                                 poi=poi, reproj_error=err, scene_coords=coords, camera=v["camera"],
                                 R=v["R"], t=v["t"])
    ch = raw_channels(path)
    assert set(ch) == {"R", "G", "B", "A", "Depth.Z", "Refined.R", "Refined.G", "Refined.B", "POI.V",
                       "ReprojError.V", "SceneCoord.X", "SceneCoord.Y", "SceneCoord.Z"}
    for name in ("R", "G", "B", "A", "Refined.R", "POI.V"):
        assert ch[name].dtype == np.float16, name
    for name in ("Depth.Z", "ReprojError.V", "SceneCoord.X"):
        assert ch[name].dtype == np.float32, name
    # No dots inside layer names (Nuke turns them into underscores).
    assert all(name.count(".") <= 1 for name in ch)

    # Beauty is stored as HALF: exactly the float16 rounding of the input.
    np.testing.assert_array_equal(ch["G"], v["rgb"][..., 1].astype(np.float16))
    assert np.all(ch["A"] == 1.0)  # no alpha given
    view = exr_io.read_view_exr(path)
    assert view.size == (W, H)
    assert np.array_equal(bits(view.layers["Depth"]), bits(v["depth"]))
    assert np.array_equal(bits(view.layers["ReprojError"]), bits(err))
    assert np.isnan(view.layers["ReprojError"][:, :17]).all()
    assert np.array_equal(bits(view.layers["SceneCoord"]), bits(coords))
    assert np.array_equal(bits(view.layers["Refined"]), bits(refined))
    assert np.array_equal(view.layers["POI"], poi)
    assert view.layers["Beauty"].shape == (H, W, 4)
    assert view.camera == v["camera"]
    np.testing.assert_array_equal(view.R, v["R"])  # exact: repr() of float64
    np.testing.assert_array_equal(view.t, v["t"])
    assert view.poi_fraction == pytest.approx(float(poi.astype(np.float64).mean()))


def test_half_inputs_and_alpha_round_trip_bit_exact(tmp_path):
    v, _ = small_view()
    path = exr_io.write_view_exr(tmp_path / "v.exr", **v)
    view = exr_io.read_view_exr(path)
    beauty = view.layers["Beauty"]
    assert np.array_equal(bits(beauty[..., :3]), bits(v["rgb"]))
    assert np.array_equal(bits(beauty[..., 3]), bits(v["alpha"]))
    assert view.stages == {"Beauty": "render", "Depth": "render"}


def test_header_carries_camera_in_project_and_openexr_conventions(tmp_path):
    v, rng = small_view()
    path = exr_io.write_view_exr(tmp_path / "v.exr", **v)
    h = raw_header(path)
    cam, R, t = v["camera"], v["R"], v["t"]
    assert h["software"] == f"{pipeline.SOFTWARE_NAME} {pipeline.__version__}"
    assert h["poiIntrinsics"].split()[:3] == ["PINHOLE", str(cam.width), str(cam.height)]
    w2c = np.array([float(x) for x in h["poiWorldToCamera"].split()]).reshape(4, 4)
    c2w = np.array([float(x) for x in h["poiCameraToWorld"].split()]).reshape(4, 4)
    np.testing.assert_allclose(w2c @ c2w, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(c2w[:3, 3], -R.T @ t, atol=1e-12)  # camera centre
    assert h["pixelAspectRatio"] == pytest.approx(cam.fy / cam.fx)
    assert json.loads(h["poiLayerStages"]) == {"Beauty": "render", "Depth": "render"}

    X = rng.normal(0, 1, (50, 3))
    Xh = np.c_[X, np.ones(len(X))]
    # worldToCamera: M44f, Imath row vectors, RenderMan camera axes (x right, y up, z forward).
    M = h["worldToCamera"]
    assert M.dtype == np.float32 and M.shape == (4, 4)
    Xc = X @ R.T + t
    np.testing.assert_allclose((Xh @ M)[:, :3], Xc * [1, -1, 1], atol=1e-5)
    # What Nuke scripts do with it: transpose, flip z (Nuke cameras look down -Z), invert ->
    # camera world matrix whose translation is the camera centre, -Z the viewing direction.
    nuke_cam = np.linalg.inv(np.diag([1, 1, -1, 1]) @ M.T.astype(np.float64))
    np.testing.assert_allclose(nuke_cam[:3, 3], -R.T @ t, atol=1e-5)
    np.testing.assert_allclose(-nuke_cam[:3, 2], R[2], atol=1e-5)
    np.testing.assert_allclose(nuke_cam[:3, 1], -R[1], atol=1e-5)  # Nuke +Y = image up
    # worldToNDC: p @ M / w gives (u / W, v / H) with (0, 0) at the image's top-left corner.
    N = h["worldToNDC"]
    assert N.dtype == np.float32 and N.shape == (4, 4)
    q = Xh @ N.astype(np.float64)
    uv, z = project_points(cam, R, t, X)
    front = z > 0.1
    np.testing.assert_allclose((q[:, :2] / q[:, 3:4])[front], (uv / [cam.width, cam.height])[front], atol=1e-4)


def test_layer_selection_writes_only_chosen_layers(tmp_path):
    v, rng = small_view()
    H, W = v["depth"].shape
    poi = np.ones((H, W))
    path = exr_io.write_view_exr(tmp_path / "v.exr", **v, poi=poi, layers={"Beauty", "POI"})
    assert set(raw_channels(path)) == {"R", "G", "B", "A", "POI.V"}
    with pytest.raises(InputError) as exc:
        exr_io.write_view_exr(tmp_path / "w.exr", **v, layers={"Beauty", "Normals"})
    assert "w.exr" in str(exc.value) and "Normals" in str(exc.value)
    assert not (tmp_path / "w.exr").exists()


@pytest.mark.parametrize("bad, words", [
    (dict(poi=np.full((13, 20), 2.0)), "poi values must lie in"),
    (dict(poi=np.ones((5, 5))), "poi is neither 13x20 pixels nor a cell grid"),
    (dict(depth=np.ones((13, 21), np.float32)), "depth must have shape"),
    (dict(R=np.diag([1.0, 1.0, -1.0])), "pose"),
])
def test_bad_input_names_file_and_problem_and_writes_nothing(tmp_path, bad, words):
    v, _ = small_view()
    v.update(bad)
    with pytest.raises(InputError) as exc:
        exr_io.write_view_exr(tmp_path / "bad.exr", **v)
    assert str(tmp_path / "bad.exr") in str(exc.value) and words in str(exc.value)
    assert os.listdir(tmp_path) == []


def test_written_file_has_normal_permissions(tmp_path):
    v, _ = small_view()
    path = exr_io.write_view_exr(tmp_path / "v.exr", **v)
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask


# ---------------------------------------------------------------- cells and add_layers

def test_upsample_cells_spreads_each_cell_over_its_pixels_and_handles_remainders():
    cells = np.arange(6, dtype=np.float32).reshape(2, 3)
    up = exr_io.upsample_cells(cells, 13, 20)  # ceil grid: last row/column of cells is partial
    assert up.shape == (13, 20)
    for y in range(13):
        for x in range(20):
            assert up[y, x] == cells[y // 8, x // 8]
    floor = exr_io.upsample_cells(cells[:1, :2], 13, 20, fill=np.nan)  # floor grid: border uncovered
    assert np.isnan(floor[8:, :]).all() and np.isnan(floor[:, 16:]).all()
    assert np.array_equal(floor[:8, :16], up[:8, :16])
    vec = exr_io.upsample_cells(np.stack([cells, -cells], axis=2), 13, 20)
    assert vec.shape == (13, 20, 2) and np.array_equal(vec[..., 1], -up)
    with pytest.raises(ValueError, match="does not fit"):
        exr_io.upsample_cells(cells, 40, 20)


def test_add_layers_keeps_old_layers_bit_exact_and_writes_cells_at_full_resolution(tmp_path):
    v, rng = small_view(H=13, W=20)  # neither side divisible by 8
    path = exr_io.write_view_exr(tmp_path / "v.exr", **v)
    before_ch, before_h = raw_channels(path), raw_header(path)
    poi_cells = np.array([[1, 0, 1], [0, 1, 1]], dtype=bool)
    err_cells = np.array([[0.5, 12.0, np.nan], [3.0, 0.25, 7.0]], dtype=np.float32)
    exr_io.add_layers(path, stage="train", poi=poi_cells, reproj_error=err_cells)
    after_ch, after_h = raw_channels(path), raw_header(path)

    for name, arr in before_ch.items():
        assert after_ch[name].dtype == arr.dtype
        assert np.array_equal(bits(after_ch[name]), bits(arr)), name
    for key in ("poiIntrinsics", "poiWorldToCamera", "poiCameraToWorld", "compression", "pixelAspectRatio"):
        assert after_h[key] == before_h[key], key
    np.testing.assert_array_equal(after_h["worldToNDC"], before_h["worldToNDC"])
    assert json.loads(after_h["poiLayerStages"]) == {"Beauty": "render", "Depth": "render",
                                                     "POI": "train", "ReprojError": "train"}
    poi, err = after_ch["POI.V"], after_ch["ReprojError.V"]
    assert poi.shape == (13, 20) and err.dtype == np.float32
    for y in range(13):
        for x in range(20):
            assert poi[y, x] == float(poi_cells[y // 8, x // 8])
            e = err_cells[y // 8, x // 8]
            assert (np.isnan(err[y, x]) and np.isnan(e)) or err[y, x] == e


def test_add_layers_with_floor_grid_marks_uncovered_border_unevaluated(tmp_path):
    v, _ = small_view(H=13, W=20)
    path = exr_io.write_view_exr(tmp_path / "v.exr", **v)
    exr_io.add_layers(path, stage="train", poi=np.ones((1, 2)), reproj_error=np.ones((1, 2)),
                      scene_coords=np.ones((1, 2, 3)))
    view = exr_io.read_view_exr(path)
    assert view.layers["POI"][:8, :16].min() == 1 and view.layers["POI"][8:].max() == 0
    assert np.isnan(view.layers["ReprojError"][:, 16:]).all()
    assert np.isnan(view.layers["SceneCoord"][12, 0]).all() and (view.layers["SceneCoord"][0, 0] == 1).all()
    assert view.poi_fraction == pytest.approx(8 * 16 / (13 * 20))


def test_add_layers_again_replaces_only_the_given_layer(tmp_path):
    v, _ = small_view(H=16, W=16)
    path = exr_io.write_view_exr(tmp_path / "v.exr", **v)
    err = np.array([[1.0, 2.0], [3.0, 4.0]], np.float32)
    exr_io.add_layers(path, stage="train", poi=np.ones((2, 2)), reproj_error=err)
    exr_io.add_layers(path, stage="final", poi=np.array([[0, 1], [1, 1]]))
    view = exr_io.read_view_exr(path)
    assert view.poi_fraction == pytest.approx(0.75)
    assert view.layers["ReprojError"][8, 8] == 4.0 and view.layers["ReprojError"][0, 0] == 1.0
    assert view.stages == {"Beauty": "render", "Depth": "render", "POI": "final", "ReprojError": "train"}


def test_add_layers_failure_leaves_file_untouched_and_no_temp_files(tmp_path):
    v, _ = small_view()
    path = exr_io.write_view_exr(tmp_path / "v.exr", **v)
    original = path.read_bytes()
    with pytest.raises(InputError) as exc:
        exr_io.add_layers(path, stage="train", poi=np.ones((7, 7)))
    assert str(path) in str(exc.value) and "poi" in str(exc.value)
    with pytest.raises(InputError, match="no layer"):
        exr_io.add_layers(path, stage="train")
    # A failure inside the bindings (unsupported attribute) during the atomic write:
    header = raw_header(path)
    header["broken"] = object()
    with pytest.raises(RuntimeError):
        exr_io.write_channels(path, header, raw_channels(path))
    assert path.read_bytes() == original
    assert sorted(os.listdir(tmp_path)) == ["v.exr"]


def test_reader_rejects_files_that_are_not_exr(tmp_path):
    text = tmp_path / "notes.exr"
    text.write_text("not an image")
    with pytest.raises(InputError, match="not an OpenEXR file") as exc:
        exr_io.read_view_exr(text)
    assert str(text) in str(exc.value)
    with pytest.raises(InputError, match="file not found"):
        exr_io.add_layers(tmp_path / "missing.exr", stage="train", poi=np.ones((2, 2)))


# ---------------------------------------------------------------- the bindings' pitfalls

def test_bindings_pitfalls_exist_and_write_channels_guards_them(tmp_path):
    rng = np.random.default_rng(3)
    rgb = rng.random((6, 7, 3)).astype(np.float32)
    view = rgb[..., 1]  # non-contiguous
    assert not view.flags.c_contiguous
    # The raw bindings write the strided view as if it were contiguous (conventions.md) ...
    with OpenEXR.File({"type": OpenEXR.scanlineimage}, {"G": view}) as f:
        f.write(str(tmp_path / "raw.exr"))
    assert not np.array_equal(raw_channels(tmp_path / "raw.exr")["G"], view)
    # ... and replace the arrays in the dict they are given.
    mutated = {"G": view.copy()}
    OpenEXR.File({"type": OpenEXR.scanlineimage}, mutated)
    assert not isinstance(mutated["G"], np.ndarray)

    header = {"comments": "guarded"}
    channels = {"G": view, "R": rgb[..., 0]}
    exr_io.write_channels(tmp_path / "safe.exr", header, channels)
    back = raw_channels(tmp_path / "safe.exr")
    np.testing.assert_array_equal(back["G"], view)
    np.testing.assert_array_equal(back["R"], rgb[..., 0])
    assert header == {"comments": "guarded"}
    assert channels["G"] is view and isinstance(channels["R"], np.ndarray)
    # The same dicts can be written again (they were not consumed).
    exr_io.write_channels(tmp_path / "again.exr", header, channels)
    np.testing.assert_array_equal(raw_channels(tmp_path / "again.exr")["G"], view)


def test_write_view_exr_is_correct_for_strided_inputs(tmp_path):
    v, rng = small_view()
    rgba = rng.random((13, 20, 4)).astype(np.float16)
    v["rgb"], v["alpha"] = rgba[..., :3], rgba[..., 3]
    coords = rng.random((3, 13, 20)).astype(np.float32).transpose(1, 2, 0)  # strided (H, W, 3)
    exr_io.write_view_exr(tmp_path / "v.exr", **v, scene_coords=coords)
    layers = exr_io.read_view_exr(tmp_path / "v.exr").layers
    assert np.array_equal(layers["Beauty"], rgba)
    assert np.array_equal(layers["SceneCoord"], coords)


# ---------------------------------------------------------------- inspect

def test_inspect_command_line_prints_layers_ranges_and_poi_fraction(tmp_path):
    v, _ = small_view(H=16, W=16)
    path = exr_io.write_view_exr(tmp_path / "v.exr", **v)
    exr_io.add_layers(path, stage="train", poi=np.array([[1, 0], [0, 0]]),
                      reproj_error=np.array([[1.5, np.nan], [2.5, 40.0]], np.float32))
    bad = tmp_path / "bad.exr"
    bad.write_bytes(b"\x00" * 10)
    proc = subprocess.run([sys.executable, "-m", "pipeline.io.exr", "inspect", str(path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "16x16" in out
    assert "PoI fraction: 0.2500" in out
    assert "ReprojError [train]: V FLOAT 1.5..40 (64 NaN)" in out
    d = v["depth"]
    assert f"Depth [render]: Z FLOAT {d.min():.6g}..{d.max():.6g}" in out
    assert "Beauty [render]: R HALF" in out
    proc = subprocess.run([sys.executable, "-m", "pipeline.io.exr", "inspect", str(path), str(bad)],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1 and str(bad) in proc.stderr and "PoI fraction" in proc.stdout


def test_string_attributes_are_read_without_the_openexr_module(tmp_path):
    """pipeline.io.exr_header reads what OpenEXR wrote (Blender's process cannot load OpenEXR)."""
    from pipeline.core.camera import PinholeCamera
    from pipeline.io.exr import read_header, write_view_exr
    from pipeline.io.exr_header import read_string_attribute, read_string_attributes

    cam = PinholeCamera(8, 6, 10.0, 11.0, 4.0, 3.0)
    path = write_view_exr(tmp_path / "v.exr", rgb=np.full((6, 8, 3), 0.5, np.float32), camera=cam,
                          R=np.eye(3), t=np.zeros(3), attributes={"poiRenderKey": "abc123"})
    header = read_header(path)
    attrs = read_string_attributes(path)
    assert attrs["poiRenderKey"] == "abc123" == read_string_attribute(path, "poiRenderKey")
    strings = {k: v for k, v in header.items() if isinstance(v, str)}
    assert strings and all(attrs[k] == v for k, v in strings.items())
    assert read_string_attribute(path, "nosuch") is None
    bad = tmp_path / "bad.exr"
    bad.write_bytes(path.read_bytes()[:40])
    with pytest.raises(InputError, match="bad.exr: truncated or damaged EXR header"):
        read_string_attributes(bad)
    (tmp_path / "n.exr").write_bytes(b"not an exr")
    with pytest.raises(InputError, match="not an OpenEXR file"):
        read_string_attributes(tmp_path / "n.exr")
