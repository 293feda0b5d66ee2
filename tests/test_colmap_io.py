"""COLMAP model reading, validation and writing (pipeline/io/colmap.py) on real pycolmap files."""
from __future__ import annotations

import os
import shutil

import numpy as np
import pycolmap
import pytest

from pipeline.io import colmap as colmap_io
from pipeline.core.camera import PinholeCamera, look_at_pose, project_points
from pipeline.core.errors import InputError


def make_model(folder, cameras, images_per_camera=3, n_points=60, binary=True, seed=0, layout=4):
    """Write a synthetic COLMAP model with pycolmap: ``cameras`` is a list of
    ``(model_name, width, height, params)``; images circle the origin looking at it; every point
    is observed by the images it projects into. ``layout=3`` drops rigs/frames (COLMAP 3.x)."""
    rng = np.random.default_rng(seed)
    rec = pycolmap.Reconstruction()
    points = rng.uniform(-1.0, 1.0, size=(n_points, 3))
    iid = 0
    tracks = [[] for _ in range(n_points)]
    total = len(cameras) * images_per_camera
    for cid, (model, w, h, params) in enumerate(cameras, start=1):
        cam = pycolmap.Camera(model=model, width=w, height=h, params=list(params))
        cam.camera_id = cid
        rec.add_camera_with_trivial_rig(cam)
        fidx, pidx = list(cam.focal_length_idxs()), list(cam.principal_point_idxs())
        fx = params[fidx[0]]
        pin = PinholeCamera(w, h, fx, params[fidx[1]] if len(fidx) > 1 else fx, params[pidx[0]], params[pidx[1]])
        for _ in range(images_per_camera):
            iid += 1
            a = 2 * np.pi * iid / total
            eye = np.array([5 * np.cos(a), 5 * np.sin(a), 1.0 + 0.3 * np.sin(3 * a)])
            R, t = look_at_pose(eye, rng.normal(scale=0.1, size=3))
            uv, z = project_points(pin, R, t, points)
            seen = np.flatnonzero((z > 0) & (uv[:, 0] > 0) & (uv[:, 0] < w) & (uv[:, 1] > 0) & (uv[:, 1] < h))
            image = pycolmap.Image(name=f"img_{iid:03d}.png", keypoints=uv[seen], camera_id=cid, image_id=iid)
            rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
            for j, k in enumerate(seen):
                tracks[k].append(pycolmap.TrackElement(iid, j))
    colors = rng.integers(0, 256, size=(n_points, 3)).astype(np.uint8)
    for k in range(n_points):
        rec.add_point3D(points[k], pycolmap.Track(tracks[k]), colors[k])
    os.makedirs(folder, exist_ok=True)
    (rec.write_binary if binary else rec.write_text)(str(folder))
    if layout == 3:
        for part in ("rigs", "frames"):
            os.remove(os.path.join(folder, f"{part}.{'bin' if binary else 'txt'}"))
    return rec


STANDARD = [("PINHOLE", 64, 48, (60.0, 66.0, 30.5, 25.25)), ("SIMPLE_PINHOLE", 40, 56, (50.0, 19.0, 29.0))]


def test_reads_maupertuis_text_model(maupertuis):
    capture, warnings = colmap_io.read_model(maupertuis / "reconstruction")
    assert warnings == []
    assert [v.name for v in capture.views] == ["00.jpg", "01.jpg", "02.jpg", "03.jpg"]
    cam = capture.views[0].camera
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy) == (1919, 1079, 1847.53, 1847.53, 959.5, 539.5)
    assert len(capture.points) == 1039
    rec = pycolmap.Reconstruction(str(maupertuis / "reconstruction"))
    for k, pid in enumerate(capture.point_ids[:50]):
        p = rec.points3D[int(pid)]
        np.testing.assert_array_equal(capture.points[k], p.xyz)
        assert capture.observation_counts[k] == p.track.length()
        assert sorted(capture.tracks[k]) == sorted(el.image_id for el in p.track.elements)
    # Poses: pycolmap's world-to-camera, quaternion normalised.
    img = rec.images[capture.views[2].image_id]
    np.testing.assert_allclose(capture.views[2].R, img.cam_from_world().rotation.matrix(), atol=1e-5)
    np.testing.assert_array_equal(capture.views[2].t, img.cam_from_world().translation)
    assert capture.image_path(capture.views[0]) == maupertuis / "images" / "00.jpg"


@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("layout", [3, 4])
def test_layouts_read_alike(tmp_path, binary, layout):
    rec = make_model(tmp_path / "m", STANDARD, binary=binary, layout=layout)
    capture, _ = colmap_io.read_model(tmp_path / "m")
    assert len(capture.views) == rec.num_images() == 6
    assert len(capture.points) == rec.num_points3D()
    for v in capture.views:
        pose = rec.images[v.image_id].cam_from_world()
        np.testing.assert_allclose(v.R, pose.rotation.matrix(), atol=1e-12)
        np.testing.assert_allclose(v.t, pose.translation, atol=1e-12)
    assert capture.views[0].camera == PinholeCamera(64, 48, 60.0, 66.0, 30.5, 25.25)
    assert capture.views[5].camera == PinholeCamera(40, 56, 50.0, 50.0, 19.0, 29.0)


def test_find_model_from_project_folder_and_dropped_file(tmp_path):
    make_model(tmp_path / "project" / "sparse" / "0", STANDARD[:1])
    (tmp_path / "project" / "images").mkdir()
    assert colmap_io.find_model(tmp_path / "project").folder == tmp_path / "project" / "sparse" / "0"
    model = colmap_io.find_model(tmp_path / "project" / "sparse" / "0" / "cameras.bin")
    assert model.binary and set(model.files) == {"cameras", "images", "points3D", "rigs", "frames"}
    capture, _ = colmap_io.read_model(tmp_path / "project")
    assert capture.image_dir == str(tmp_path / "project" / "images")


@pytest.mark.parametrize("binary", [True, False])
def test_write_read_round_trip(tmp_path, binary):
    make_model(tmp_path / "m", STANDARD + [("OPENCV", 64, 48, (61.0, 59.0, 32.0, 24.0, -0.1, 0.02, 0.001, -0.002))])
    capture, _ = colmap_io.read_model(tmp_path / "m")
    colmap_io.write_model(capture, tmp_path / "out", binary=binary)
    assert sorted(os.listdir(tmp_path / "out")) == sorted(f"{p}.{'bin' if binary else 'txt'}" for p in
                                                           ("cameras", "images", "points3D", "rigs", "frames"))
    again, _ = colmap_io.read_model(tmp_path / "out")
    for a, b in zip(capture.views, again.views):
        assert (a.name, a.image_id, a.camera_id, a.camera_model) == (b.name, b.image_id, b.camera_id, b.camera_model)
        assert a.camera == b.camera and a.camera_params == b.camera_params
        np.testing.assert_allclose(b.R, a.R, atol=1e-12)
        np.testing.assert_allclose(b.t, a.t, atol=1e-12)
    np.testing.assert_array_equal(again.points, capture.points)
    np.testing.assert_array_equal(again.colors, capture.colors)
    np.testing.assert_array_equal(again.observation_counts, capture.observation_counts)


def test_distorted_model_warns_what_was_approximated(tmp_path):
    make_model(tmp_path / "m", [("SIMPLE_RADIAL", 64, 48, (58.0, 32.0, 24.0, -0.07)),
                                ("OPENCV_FISHEYE", 64, 48, (40.0, 41.0, 32.0, 24.0, 0.1, 0.0, 0.0, 0.0))])
    capture, warnings = colmap_io.read_model(tmp_path / "m")
    assert len(warnings) == 2
    assert "SIMPLE_RADIAL" in warnings[0] and "k=-0.07" in warnings[0] and "Undistort" in warnings[0]
    assert "OPENCV_FISHEYE" in warnings[1] and "fisheye" in warnings[1]
    assert capture.views[0].camera == PinholeCamera(64, 48, 58.0, 58.0, 32.0, 24.0)
    assert capture.views[0].camera_params == (58.0, 32.0, 24.0, -0.07)


def test_undistort_writes_pinhole_model_and_images(tmp_path):
    import cv2

    make_model(tmp_path / "m", [("OPENCV", 64, 48, (60.0, 60.0, 32.0, 24.0, -0.2, 0.05, 0.0, 0.0))], images_per_camera=2)
    images = tmp_path / "images"
    images.mkdir()
    for i in (1, 2):
        cv2.imwrite(str(images / f"img_{i:03d}.png"), np.full((48, 64, 3), 40 * i, np.uint8))
    model = colmap_io.undistort_model(tmp_path / "m", images, tmp_path / "und")
    capture, warnings = colmap_io.read_model(model)
    assert warnings == []
    assert {v.camera_model for v in capture.views} == {"PINHOLE"}
    for v in capture.views:
        img = cv2.imread(str(tmp_path / "und" / "images" / v.name))
        assert img.shape[:2] == (v.camera.height, v.camera.width)
        assert abs(int(np.median(img)) - 40 * v.image_id) <= 1


# ---------------------------------------------------------------- bad input names file and problem


def expect_error(path, file_name, *words):
    with pytest.raises(InputError) as info:
        colmap_io.read_model(path)
    message = str(info.value)
    assert info.value.path.endswith(file_name), message
    for w in words:
        assert w in message, message
    return message


@pytest.mark.parametrize("binary", [True, False])
def test_missing_file(tmp_path, binary):
    make_model(tmp_path / "m", STANDARD[:1], binary=binary)
    ext = "bin" if binary else "txt"
    os.remove(tmp_path / "m" / f"points3D.{ext}")
    expect_error(tmp_path / "m", f"points3D.{ext}", "missing")
    os.remove(tmp_path / "m" / f"frames.{ext}")
    shutil.copy(tmp_path / "m" / f"images.{ext}", tmp_path / "m" / f"points3D.{ext}")
    expect_error(tmp_path / "m", f"frames.{ext}", "missing")
    expect_error(tmp_path / "nowhere", "nowhere", "no such")


@pytest.mark.parametrize("part", ["cameras", "images", "points3D", "rigs", "frames"])
@pytest.mark.parametrize("fraction", [0.5, 0.97])
def test_truncated_binary(tmp_path, part, fraction):
    make_model(tmp_path / "m", STANDARD)
    f = tmp_path / "m" / f"{part}.bin"
    size = f.stat().st_size
    with open(f, "r+b") as fh:
        fh.truncate(int(size * fraction))
    expect_error(tmp_path / "m", f"{part}.bin", "truncated")


def test_unknown_camera_model(tmp_path):
    make_model(tmp_path / "t", STANDARD, binary=False)
    text = (tmp_path / "t" / "cameras.txt").read_text().replace("SIMPLE_PINHOLE", "SUPER_LENS")
    (tmp_path / "t" / "cameras.txt").write_text(text)
    expect_error(tmp_path / "t", "cameras.txt", "unknown camera model", "SUPER_LENS")
    make_model(tmp_path / "b", STANDARD)
    data = bytearray((tmp_path / "b" / "cameras.bin").read_bytes())
    data[12:16] = (77).to_bytes(4, "little")  # first camera's model id
    (tmp_path / "b" / "cameras.bin").write_bytes(bytes(data))
    expect_error(tmp_path / "b", "cameras.bin", "unknown camera model id 77")


def test_non_finite_pose(tmp_path):
    rec = make_model(tmp_path / "t", STANDARD, binary=False)
    lines = (tmp_path / "t" / "images.txt").read_text().splitlines()
    k = next(i for i, ln in enumerate(lines) if ln.endswith("img_004.png"))
    tokens = lines[k].split()
    tokens[6] = "nan"
    lines[k] = " ".join(tokens)
    (tmp_path / "t" / "images.txt").write_text("\n".join(lines) + "\n")
    expect_error(tmp_path / "t", "images.txt", "img_004.png", "non-finite pose")
    # Binary: pycolmap reads the NaN; validation catches it.
    img = rec.images[2]
    pose = img.cam_from_world()
    rec.frames[img.frame_id].rig_from_world = pycolmap.Rigid3d(pose.rotation, np.array([np.inf, 0.0, 0.0]))
    (tmp_path / "b").mkdir()
    rec.write_binary(str(tmp_path / "b"))
    expect_error(tmp_path / "b", "images.bin", "img_002.png", "non-finite pose")


@pytest.mark.parametrize("binary", [True, False])
def test_point_refers_to_missing_image(tmp_path, binary):
    rec = make_model(tmp_path / "m", STANDARD, binary=binary)
    pid = next(iter(rec.points3D.keys()))
    if binary:
        # Rewrite one track element's image id in the file (layout: id, xyz, rgb, error, len, (image, idx)*).
        data = bytearray((tmp_path / "m" / "points3D.bin").read_bytes())
        data[8 + 51:8 + 55] = (99).to_bytes(4, "little")
        (tmp_path / "m" / "points3D.bin").write_bytes(bytes(data))
        expect_error(tmp_path / "m", "points3D.bin", "image 99")
    else:
        lines = (tmp_path / "m" / "points3D.txt").read_text().splitlines()
        k = next(i for i, ln in enumerate(lines) if ln.split()[0] == str(pid))
        tokens = lines[k].split()
        tokens[8] = "99"
        lines[k] = " ".join(tokens)
        (tmp_path / "m" / "points3D.txt").write_text("\n".join(lines) + "\n")
        expect_error(tmp_path / "m", "points3D.txt", f"point {pid}", "image 99")
