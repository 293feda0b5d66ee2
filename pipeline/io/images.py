"""Photos as float RGB arrays at a working size (bpy-free; OpenCV).

Every consumer (3DGS training, the render stage's reference views, evaluation) reads photos
through :func:`load_image`: float32 (H, W, 3) in [0, 1], area-resized, checked against the
camera first (:func:`pipeline.io.datasets.check_image_size`) since resizing an image of another
shape would stretch it and break the intrinsics.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.camera import PinholeCamera
from ..core.errors import InputError
from .datasets import check_image_size


def load_image(path, size: tuple[int, int] | None = None, camera: PinholeCamera | None = None,
               camera_id=None) -> np.ndarray:
    """An RGB image as float32 (H, W, 3) in [0, 1], resized (area filter) to ``size = (W, H)``.
    With ``camera``, the file must be the camera's size or a uniform scaling of it."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "image file not found")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(path, "cannot decode image (not a supported image file)")
    if camera is not None:
        check_image_size(path, bgr.shape[1], bgr.shape[0], camera, camera_id)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if size is not None and (rgb.shape[1], rgb.shape[0]) != tuple(size):
        rgb = cv2.resize(rgb, tuple(int(s) for s in size), interpolation=cv2.INTER_AREA)
    return rgb.astype(np.float32) / 255.0


def as_float_image(img, size: tuple[int, int], name: str, camera: PinholeCamera | None = None) -> np.ndarray:
    """An in-memory (H, W, >=3) image (uint8, or float in [0, 1]) as :func:`load_image` returns a
    file: float32 RGB resized to ``size = (W, H)``; ``name`` names it in errors."""
    import cv2

    a = np.asarray(img)
    if a.ndim != 3 or a.shape[2] < 3:
        raise InputError(name, f"image must be (H, W, 3), got shape {a.shape}")
    if camera is not None:
        check_image_size(name, a.shape[1], a.shape[0], camera)
    a = a[..., :3]
    a = a.astype(np.float32) / 255.0 if a.dtype == np.uint8 else a.astype(np.float32)
    if (a.shape[1], a.shape[0]) != tuple(size):
        a = cv2.resize(a, tuple(size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(a)
