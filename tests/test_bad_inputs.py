"""Bad input files give an InputError that names the file and the problem.

Every bad file is built for real in tmp_path with the project's own writers (EXR, COLMAP, PLY,
torch head, capture JSON) and then damaged the way a user's file would be; the readers are the
ones the stages, the add-on and the CLI call.
"""
from __future__ import annotations

import json
import os
import struct

import cv2
import numpy as np
import pytest
import torch

from pipeline.core.camera import PinholeCamera, look_at_pose
from pipeline.core.capture import Capture, View, read_capture_json, write_capture_json
from pipeline.core.errors import InputError
from pipeline.gaussians.model import GaussianArrays, read_ply_arrays, write_ply_arrays
from pipeline.io import colmap as colmap_io
from pipeline.io import exr as exr_io


def raises_naming(path, *words):
    """``pytest.raises(InputError)`` whose message must name ``path`` and contain ``words``."""

    class _Check:
        def __enter__(self):
            self.ctx = pytest.raises(InputError)
            self.info = self.ctx.__enter__()
            return self.info

        def __exit__(self, *exc):
            suppressed = self.ctx.__exit__(*exc)
            if not suppressed:  # another exception type: let it propagate
                return False
            message = str(self.info.value)
            assert str(path) in message, message
            assert message.startswith(f"{path}: "), message
            for w in words:
                assert w in message, message
            return suppressed

    return _Check()


def small_camera_view(W=64, H=48):
    cam = PinholeCamera(W, H, 60.0, 60.0, W / 2, H / 2)
    R, t = look_at_pose(np.array([3.0, 0.5, 1.0]), np.zeros(3))
    return cam, R, t


# ---------------------------------------------------------------- 1. EXR


def test_exr_without_beauty_layer(tmp_path):
    cam, R, t = small_camera_view()
    good = exr_io.write_view_exr(tmp_path / "good.exr", rgb=np.full((48, 64, 3), 0.5, np.float32),
                                 depth=np.ones((48, 64), np.float32), camera=cam, R=R, t=t)
    header = exr_io.read_header(good)
    header.pop("channels")
    path = exr_io.write_channels(tmp_path / "v000.exr", header, {"Depth.Z": np.ones((48, 64), np.float32)})
    view = exr_io.read_view_exr(path)  # readable: only the missing layer is a problem
    with raises_naming(path, "no Beauty layer", "Depth"):
        view.layer("Beauty")
    np.testing.assert_array_equal(view.layer("Depth"), 1.0)
    assert exr_io.read_view_exr(good).layer("Beauty").shape == (48, 64, 4)
    # A Beauty layer with too few channels is named too.
    one = exr_io.write_channels(tmp_path / "v001.exr", header, {"Beauty.R": np.ones((48, 64), np.float16)})
    with raises_naming(one, "Beauty layer has 1 channel"):
        exr_io.read_view_exr(one).layer("Beauty")


@pytest.mark.parametrize("fraction", [0.5, 0.9, 0.01])
def test_truncated_exr(tmp_path, fraction):
    cam, R, t = small_camera_view()
    rng = np.random.default_rng(0)
    path = exr_io.write_view_exr(tmp_path / "v000.exr", rgb=rng.random((48, 64, 3)).astype(np.float32),
                                 camera=cam, R=R, t=t)
    data = path.read_bytes()
    path.write_bytes(data[:int(len(data) * fraction)])
    with raises_naming(path, "truncated"):
        exr_io.read_view_exr(path)


# ---------------------------------------------------------------- 2. image of another size


def write_image(path, W, H, seed=0):
    rng = np.random.default_rng(seed)
    cv2.imwrite(str(path), (rng.random((H, W, 3)) * 255).astype(np.uint8))
    return path


def test_mapping_image_of_another_size_than_its_camera(tmp_path):
    from pipeline.scr.buffer import BufferConfig, build_buffer
    from pipeline.scr.encoder import load_encoder

    cam, R, t = small_camera_view(64, 48)
    bad = write_image(tmp_path / "img_001.png", 64, 40)
    view = View(name="img_001.png", camera=cam, R=R, t=t, image_path="img_001.png", camera_id=3)
    encoder = load_encoder("xfeat")
    cfg = BufferConfig(image_height=48, samples_per_image=16, passes=1, aug_scale=1.0, aug_rotation_deg=0.0)
    with raises_naming(bad, "64x40", "camera 3 is 64x48", "aspect ratio"):
        build_buffer(encoder, [view], config=cfg, image_root=tmp_path)
    # Images downscaled uniformly (the same aspect ratio) are resized to the working size, as in 3DGS.
    write_image(tmp_path / "img_001.png", 32, 24)
    buffer = build_buffer(encoder, [view], config=cfg, image_root=tmp_path)
    assert len(buffer) == 16


def test_gaussian_training_image_of_another_size(tmp_path):
    from pipeline.io.images import load_image

    cam, _, _ = small_camera_view(64, 48)
    bad = write_image(tmp_path / "img_002.png", 48, 64)  # portrait file for a landscape camera
    with raises_naming(bad, "48x64", "64x48"):
        load_image(bad, (32, 24), camera=cam)
    ok = write_image(tmp_path / "img_003.png", 128, 96)
    assert load_image(ok, (32, 24), camera=cam).shape == (24, 32, 3)


# ---------------------------------------------------------------- 3, 6. COLMAP


@pytest.fixture()
def binary_model(maupertuis, tmp_path):
    capture, _ = colmap_io.read_model(maupertuis / "reconstruction")
    return colmap_io.write_model(capture, tmp_path / "sparse", binary=True)


@pytest.mark.parametrize("part, what", [("points3D", "points"), ("images", "images"), ("cameras", "cameras")])
def test_huge_count_in_binary_model(binary_model, part, what):
    path = binary_model / f"{part}.bin"
    data = bytearray(path.read_bytes())
    data[0:8] = struct.pack("<Q", 10**12)
    path.write_bytes(bytes(data))
    with raises_naming(path, f"{10**12} {what}", "truncated or corrupt"):
        colmap_io.read_model(binary_model)


def test_negative_camera_width_in_cameras_txt(maupertuis, tmp_path):
    capture, _ = colmap_io.read_model(maupertuis / "reconstruction")
    folder = colmap_io.write_model(capture, tmp_path / "sparse", binary=False)
    path = folder / "cameras.txt"
    lines = path.read_text().splitlines()
    k = next(i for i, ln in enumerate(lines) if ln and not ln.startswith("#"))
    tokens = lines[k].split()
    cid = tokens[0]
    tokens[2] = "-5"
    lines[k] = " ".join(tokens)
    path.write_text("\n".join(lines) + "\n")
    with raises_naming(path, f"camera {cid}", "width -5", "positive"):
        colmap_io.read_model(folder)


def test_negative_camera_width_in_cameras_bin(binary_model):
    path = binary_model / "cameras.bin"
    data = bytearray(path.read_bytes())
    (cid,) = struct.unpack_from("<I", data, 8)
    data[16:24] = struct.pack("<q", -5)  # count, then id, model, width, height
    path.write_bytes(bytes(data))
    with raises_naming(path, f"camera {cid}", "width -5"):
        colmap_io.read_model(binary_model)


def test_non_positive_focal_length(maupertuis, tmp_path):
    capture, _ = colmap_io.read_model(maupertuis / "reconstruction")
    folder = colmap_io.write_model(capture, tmp_path / "sparse", binary=False)
    path = folder / "cameras.txt"
    lines = path.read_text().splitlines()
    k = next(i for i, ln in enumerate(lines) if ln and not ln.startswith("#"))
    tokens = lines[k].split()
    tokens[4] = "0"
    lines[k] = " ".join(tokens)
    path.write_text("\n".join(lines) + "\n")
    with raises_naming(path, f"camera {tokens[0]}", "focal length must be positive"):
        colmap_io.read_model(folder)


# ---------------------------------------------------------------- 4. PLY


def gaussians(n=5):
    rng = np.random.default_rng(0)
    return GaussianArrays(means=rng.normal(size=(n, 3)).astype(np.float32),
                          quats=np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
                          log_scales=np.full((n, 3), -2.0, np.float32),
                          opacity_logits=np.zeros(n, np.float32),
                          sh=rng.normal(size=(n, 1, 3)).astype(np.float32))


def edit_header(path, old, new):
    data = path.read_bytes()
    end = data.index(b"end_header\n")
    assert data[:end].count(old.encode()) == 1
    path.write_bytes(data[:end].replace(old.encode(), new.encode()) + data[end:])


@pytest.mark.parametrize("count, words", [(-5, ("negative count -5",)),
                                          (6, ("truncated", "6 vertices")),
                                          (10**15, ("truncated", f"{10**15} vertices"))])
def test_ply_vertex_count(tmp_path, count, words):
    path = write_ply_arrays(tmp_path / "model.ply", gaussians(5))
    edit_header(path, "element vertex 5", f"element vertex {count}")
    with raises_naming(path, *words):
        read_ply_arrays(path)


# ---------------------------------------------------------------- 5. SCR head, job JSON


def test_truncated_scr_head(tmp_path):
    from pipeline.scr.head import SCRHead, head_from_state, head_state, load_head, load_head_file

    path = tmp_path / "head.pt"
    torch.save(head_state(SCRHead(64, 32, 1, mean=(1.0, 2.0, 3.0))), path)
    assert load_head_file(path)["mean"] == [1.0, 2.0, 3.0]
    head = head_from_state(load_head_file(path))  # what the evaluate stage does
    assert head.mean.tolist() == [[1.0, 2.0, 3.0]] and not load_head(path).training
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])
    with raises_naming(path, "truncated or not a PoI SCR head"):
        load_head_file(path)
    path.write_bytes(b"")
    with raises_naming(path, "truncated"):
        load_head_file(path)


def test_scr_head_without_expected_keys(tmp_path):
    from pipeline.scr.head import SCRHead, head_state, load_head_file

    path = tmp_path / "head.pt"
    state = head_state(SCRHead(64, 32, 1))
    torch.save({"weights": state["weights"]}, path)
    with raises_naming(path, "not a PoI SCR head", "missing config, mean"):
        load_head_file(path)
    state["config"]["width"] = 48  # weights of another layout
    torch.save(state, path)
    with raises_naming(path, "weights do not fit"):
        load_head_file(path)
    torch.save(torch.zeros(3), path)
    with raises_naming(path, "not a PoI SCR head"):
        load_head_file(path)
    with raises_naming(tmp_path / "absent.pt", "not found"):
        load_head_file(tmp_path / "absent.pt")


def test_truncated_job_json(tmp_path):
    from pipeline.workspace.job import read_json

    path = tmp_path / "job.json"
    path.write_text(json.dumps({"module": "x", "params": {"a": 1}}))
    assert read_json(path)["params"] == {"a": 1}
    path.write_text(path.read_text()[:17])
    with raises_naming(path, "not valid JSON"):
        read_json(path)
    assert read_json(tmp_path / "status.json") is None  # absent: no job yet, not an error


# ---------------------------------------------------------------- capture.json / views.json


@pytest.mark.parametrize("name", ["capture.json", "views.json"])
def test_truncated_capture_json(tmp_path, name):
    cam, R, t = small_camera_view()
    capture = Capture(views=[View(name="a.png", camera=cam, R=R, t=t, image_path="a.png")],
                      points=np.zeros((2, 3)), colors=np.zeros((2, 3), np.uint8))
    path = write_capture_json(tmp_path / name, capture)
    assert read_capture_json(path).views[0].name == "a.png"
    text = path.read_text()
    path.write_text(text[:len(text) // 2])
    with raises_naming(path, "not valid JSON"):
        read_capture_json(path)
    data = json.loads(text)
    data["points"] = [[1.0, 2.0]]
    path.write_text(json.dumps(data))
    with raises_naming(path, "bad points"):
        read_capture_json(path)


# ---------------------------------------------------------------- images, poses, PLY, disk


def _seven_scenes_copy(redkitchen, folder, n=4):
    """The first ``n`` redkitchen frames (colour, depth, pose) and the intrinsics, in ``folder``."""
    import shutil

    folder.mkdir()
    shutil.copy2(redkitchen / "camera-intrinsics.txt", folder)
    frames = sorted(redkitchen.glob("frame-*.color.jpg"))[:n]
    for color in frames:
        for part in ("color.jpg", "depth.png", "pose.txt"):
            shutil.copy2(redkitchen / color.name.replace("color.jpg", part), folder)
    return [folder / f.name for f in frames]


def _capture(tmp_path, *overrides):
    from pipeline.core.config import build_config
    from pipeline.stages import run_pipeline

    ws = tmp_path / "ws"
    run_pipeline(ws, build_config(overrides=list(overrides)), ["capture"], log=lambda m: None)
    return ws


@pytest.mark.parametrize("W, H, words", [(320, 240, ("320x240", "depth map", "640x480")),
                                         (1, 1, ("1x1", "too small"))])
def test_seven_scenes_frame_of_another_size_is_named_before_any_work(tmp_path, redkitchen, W, H, words):
    frames = _seven_scenes_copy(redkitchen, tmp_path / "scene")
    bad = frames[2]
    write_image(bad, W, H)
    with raises_naming(bad, *words):
        _capture(tmp_path, 'scene.source="7scenes"', f'scene.path="{tmp_path / "scene"}"', "scene.query_every=0")
    assert not (tmp_path / "ws" / "capture" / "capture.json").exists()


def _colmap_copy(maupertuis, tmp_path):
    import shutil

    shutil.copytree(maupertuis, tmp_path / "m")
    return tmp_path / "m"


def test_tiny_or_truncated_jpeg_in_a_colmap_image_folder_is_named(tmp_path, maupertuis):
    model = _colmap_copy(maupertuis, tmp_path)
    args = ['scene.source="colmap"', f'scene.path="{model / "reconstruction"}"', f'scene.images="{model / "images"}"',
            "scene.query_every=0"]
    bad = model / "images" / "02.jpg"
    original = bad.read_bytes()
    write_image(bad, 1, 1)
    with raises_naming(bad, "image is 1x1, too small"):
        _capture(tmp_path, *args)
    bad.write_bytes(original[: len(original) // 2])
    with raises_naming(bad, "truncated JPEG"):
        _capture(tmp_path, *args)
    bad.write_bytes(original)
    nowhere = tmp_path / "nowhere"
    with raises_naming(nowhere, "image folder not found (scene.images)"):
        _capture(tmp_path, *args[:2], f'scene.images="{nowhere}"')
    ws = _capture(tmp_path, *args)  # whole again: captured
    assert len(read_capture_json(ws / "capture" / "capture.json").views) == 4


def test_image_fits_camera_compares_aspect_ratios():
    from pipeline.io.datasets import image_fits_camera

    cam = PinholeCamera(1919, 1079, 1500.0, 1500.0, 960.0, 540.0)
    assert image_fits_camera(1919, 1079, cam) and image_fits_camera(960, 540, cam) and image_fits_camera(480, 270, cam)
    assert not image_fits_camera(1, 1, cam) and not image_fits_camera(8, 4, cam)  # tiny: refused whatever the aspect
    assert not image_fits_camera(1919, 1200, cam) and not image_fits_camera(1079, 1919, cam)
    assert not image_fits_camera(1000, 540, cam)  # 4 % wider


def test_sheared_seven_scenes_pose_is_refused(tmp_path, redkitchen):
    from pipeline.io.datasets import load_7scenes

    frames = _seven_scenes_copy(redkitchen, tmp_path / "scene", n=2)
    pose = frames[1].with_name(frames[1].name.replace("color.jpg", "pose.txt"))
    M = np.loadtxt(pose)
    assert len(load_7scenes(tmp_path / "scene").views) == 2  # the dataset's own poses: snapped, accepted
    M[0, 1] += 0.2
    np.savetxt(pose, M)
    with raises_naming(pose, "not a rotation", "sheared or scaled"):
        load_7scenes(tmp_path / "scene")


def test_ply_without_vertices(tmp_path):
    path = write_ply_arrays(tmp_path / "model.ply", gaussians(5))
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    path.write_bytes(data[:end].replace(b"element vertex 5", b"element vertex 0"))
    with raises_naming(path, "no Gaussians (element vertex 0)"):
        read_ply_arrays(path)


@pytest.fixture()
def tiny_disk(tmp_path):
    """A 1 MiB tmpfs (needs root and a kernel that lets it mount one)."""
    import subprocess

    folder = tmp_path / "tiny"
    folder.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(folder)],
                                           capture_output=True).returncode != 0:
        pytest.skip("no 1 MiB tmpfs to fill (needs root)")
    yield folder
    subprocess.run(["umount", str(folder)], capture_output=True)


def test_a_full_disk_during_a_checkpoint_write_says_disk_full(tiny_disk):
    from pipeline.core.atomic import torch_save_atomic, write_bytes_atomic

    path = tiny_disk / "checkpoint-abc.pt"
    torch_save_atomic({"iteration": 1}, path)
    with raises_naming(path, "cannot be written: disk full (", "MiB free); the previous file is kept"):
        torch_save_atomic({"iteration": 2, "w": torch.zeros(1 << 20)}, path)
    assert torch.load(path, weights_only=True) == {"iteration": 1}
    with raises_naming(tiny_disk / "a.bin", "disk full"):
        write_bytes_atomic(tiny_disk / "a.bin", b"x" * (2 << 20))
    assert sorted(p.name for p in tiny_disk.iterdir()) == ["checkpoint-abc.pt"]  # no temporary file left
