"""Readers for posed image folders used by scene coordinate regression (bpy-free).

``load_7scenes`` turns a Microsoft 7-Scenes sequence folder (``frame-XXXXXX.color.png|jpg``,
``frame-XXXXXX.pose.txt`` camera-to-world, ``camera-intrinsics.txt``) into a
:class:`~pipeline.core.capture.Capture`. Images are not read here: each view keeps its file name and
:func:`load_rgb` reads it when a stage needs the pixels.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..core.camera import PinholeCamera, pose_from_camera_to_world
from ..core.capture import Capture, View
from ..core.errors import InputError

_FRAME = re.compile(r"^frame-(\d+)\.color\.(png|jpg|jpeg)$", re.IGNORECASE)
SEVEN_SCENES_INTRINSICS = "camera-intrinsics.txt"


def _read_matrix(path: Path, shape: tuple[int, int]) -> np.ndarray:
    try:
        M = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise InputError(path, f"cannot read a {shape[0]}x{shape[1]} matrix ({exc})") from None
    if M.shape != shape or not np.all(np.isfinite(M)):
        raise InputError(path, f"expected a finite {shape[0]}x{shape[1]} matrix, found shape {M.shape}")
    return M


def _nearest_rotation(M: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(M)
    R = u @ vt
    if np.linalg.det(R) < 0:
        raise ValueError("mirrored rotation")
    return R


def load_7scenes(folder, frames=None, kind: str = "mapping", image_size: tuple[int, int] = (640, 480),
                 intrinsics_file=None) -> Capture:
    """Views of a 7-Scenes style folder.

    ``frames``: frame numbers to keep (default: every frame found, sorted). ``image_size``:
    ``(width, height)`` of the colour images the intrinsics refer to (7-Scenes: 640x480).
    ``intrinsics_file``: a 3x3 K matrix (default ``camera-intrinsics.txt`` in the folder).
    Poses in the files are camera-to-world with OpenCV axes; views get COLMAP world-to-camera.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "7-Scenes folder not found")
    kpath = Path(intrinsics_file) if intrinsics_file else folder / SEVEN_SCENES_INTRINSICS
    if not kpath.is_file():
        raise InputError(kpath, "missing camera intrinsics (a 3x3 matrix with fx, fy, cx, cy)")
    K = _read_matrix(kpath, (3, 3))
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(kpath, f"focal lengths must be positive, found fx={K[0, 0]}, fy={K[1, 1]}")
    width, height = image_size
    camera = PinholeCamera(int(width), int(height), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))

    found = {}
    for p in folder.iterdir():
        m = _FRAME.match(p.name)
        if m:
            found[int(m.group(1))] = p
    numbers = sorted(found) if frames is None else [int(f) for f in frames]
    if not numbers:
        raise InputError(folder, "no frame-XXXXXX.color.png/jpg images found")
    views = []
    for n in numbers:
        if n not in found:
            raise InputError(folder / f"frame-{n:06d}.color.png", "image not found")
        pose_path = folder / f"frame-{n:06d}.pose.txt"
        if not pose_path.is_file():
            raise InputError(pose_path, "pose file missing for this image")
        cam_to_world = _read_matrix(pose_path, (4, 4))
        try:
            cam_to_world[:3, :3] = _nearest_rotation(cam_to_world[:3, :3])
        except ValueError:
            raise InputError(pose_path, "pose rotation is mirrored") from None
        R, t = pose_from_camera_to_world(cam_to_world)
        views.append(View(name=found[n].name, camera=camera, R=R, t=t, image_path=found[n].name,
                          image_id=n, kind=kind))
    return Capture(views=views, source=str(folder), image_dir=str(folder))


def image_fits_camera(width: int, height: int, camera: PinholeCamera) -> bool:
    """True when a ``width x height`` image can be used with ``camera``: the camera's size, or a
    uniform scaling of it (images downscaled for training: the aspect ratio agrees to a pixel)."""
    W, H = int(camera.width), int(camera.height)
    if (int(width), int(height)) == (W, H):
        return True
    return width > 0 and height > 0 and abs(int(width) * H - int(height) * W) <= max(W, H)


def check_image_size(source, width: int, height: int, camera: PinholeCamera, camera_id=None) -> None:
    """:class:`InputError` naming ``source`` (the image file or view) unless the image fits its
    camera (:func:`image_fits_camera`). Every consumer resizes images to a working size derived
    from the camera, so a uniformly scaled image keeps its intrinsics; any other size would
    silently stretch it and break them."""
    if camera is None:
        raise InputError(source, "missing intrinsics for this image")
    if image_fits_camera(width, height, camera):
        return
    which = f"camera {camera_id}" if camera_id is not None else "its camera"
    raise InputError(source, f"image is {int(width)}x{int(height)} but {which} is {camera.width}x{camera.height}: "
                             "another size and aspect ratio, so the intrinsics do not fit it (use the images "
                             "the COLMAP model was made from, or a uniformly scaled copy)")


def load_rgb(path, camera: PinholeCamera | None = None, camera_id=None) -> np.ndarray:
    """An image file as an ``(H, W, 3)`` uint8 RGB array; with ``camera``, checked to fit it
    (:func:`check_image_size`)."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(path, "cannot read image (missing or not an image)")
    if camera is not None:
        check_image_size(path, img.shape[1], img.shape[0], camera, camera_id)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def split_every(views: list[View], every: int, offset: int = 0) -> tuple[list[View], list[View]]:
    """``(kept, rest)``: every ``every``-th view starting at ``offset``, and all others."""
    kept = [v for i, v in enumerate(views) if (i - offset) % every == 0]
    rest = [v for i, v in enumerate(views) if (i - offset) % every != 0]
    return kept, rest


def read_7scenes_depth(folder, view_name: str) -> np.ndarray | None:
    """The 7-Scenes depth map of a colour frame (``frame-XXXXXX.depth.png`` beside
    ``frame-XXXXXX.color.jpg``) in metres, 0 where invalid (0 and 65535 mm); None when the file is
    missing or unreadable. The depth camera is not registered to the colour camera: a depth at
    pixel (x, y) is near, not at, the colour pixel's point (as in the dataset)."""
    import cv2

    dpath = Path(folder) / view_name.replace(".color.jpg", ".depth.png").replace(".color.png", ".depth.png")
    d = cv2.imread(str(dpath), cv2.IMREAD_UNCHANGED)
    if d is None:
        return None
    d = d.astype(np.float32) / 1000.0
    d[(d <= 0) | (d >= 65.0)] = 0.0
    return d


def points_from_7scenes_depth(capture: Capture, views, n_points: int = 20000, seed: int = 0) -> int:
    """Give ``capture`` sparse points (for the 3DGS start) back-projected from the 7-Scenes depth
    maps of ``views`` (``frame-XXXXXX.depth.png``, millimetres, 0 and 65535 invalid). The depth
    camera is not registered to the colour camera, so positions and colours are approximate: a
    start for the optimisation, not geometry to trust. Returns the number of points (0 when no
    depth maps exist; the capture is then left without points)."""
    from ..core.depth import sparse_points_from_depth

    folder = Path(capture.image_dir or capture.source)
    images, depths, used = [], [], []
    for v in views:
        d = read_7scenes_depth(folder, v.name)
        if d is None:
            continue
        images.append(load_rgb(capture.image_path(v)))
        depths.append(d)
        used.append(v)
    if not used:
        return 0
    pts, cols, counts = sparse_points_from_depth(used, images, depths, n_points, seed)
    capture.points, capture.colors, capture.observation_counts = pts, cols, counts
    capture.point_ids = np.arange(1, len(pts) + 1)
    capture.point_errors = np.zeros(len(pts))
    return int(len(pts))
