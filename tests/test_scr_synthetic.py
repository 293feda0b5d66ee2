"""A small ray-cast textured room for the SCR tests (numpy + OpenCV, exact poses and depth).

The SCR tests import ``room_view`` / ``render`` from here; the tests in this file pin the renderer
itself (its geometry agrees with the project's camera maths), so the other tests build on facts.
"""
from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from pipeline.core.camera import PinholeCamera, look_at_pose, pixel_rays, project_points
from pipeline.core.capture import View
from pipeline.scr.buffer import ViewImage

ROOM_MIN = np.array([-2.0, -1.5, 0.0])
ROOM_MAX = np.array([2.0, 1.5, 2.5])
CAMERA = PinholeCamera(256, 192, 200.0, 200.0, 128.0, 96.0)
_TEX = 512  # texels per face side


@functools.lru_cache(maxsize=1)
def _face_textures() -> list[np.ndarray]:
    """Real photographs (7-Scenes redkitchen frames from the shared data) as wall textures: rich,
    non-repeating structure, unlike procedural noise, which looks alike at every scale."""
    from conftest import shared_data_dir

    folder = shared_data_dir() / "redkitchen"
    faces = []
    for n in (0, 120, 240, 360, 480, 590):
        path = folder / f"frame-{n:06d}.color.jpg"
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            import pytest

            pytest.fail(f"{path}: shared test data missing (set POI_SHARED_DATA)")
        faces.append(cv2.resize(img, (_TEX, _TEX), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0)
    return faces


def intersect_room(origin: np.ndarray, dirs: np.ndarray):
    """World hit points ``(N, 3)`` and face ids of rays from inside the room."""
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = np.where(dirs > 0, ROOM_MAX, ROOM_MIN)
        t = (bound - origin) / dirs
    t = np.where(np.isfinite(t) & (t > 0), t, np.inf)
    axis = np.argmin(t, axis=1)
    tmin = t[np.arange(len(t)), axis]
    face = axis * 2 + (dirs[np.arange(len(t)), axis] > 0)
    return origin + dirs * tmin[:, None], face


def bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``img`` at integer-centred coordinates (clamped at the border)."""
    H, W = img.shape
    x = np.clip(x, 0, W - 1.001)
    y = np.clip(y, 0, H - 1.001)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    return ((img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx) * (1 - fy)
            + (img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx) * fy)


def _shade(points: np.ndarray, face: np.ndarray) -> np.ndarray:
    span = ROOM_MAX - ROOM_MIN
    rel = (points - ROOM_MIN) / span
    out = np.zeros(len(points), np.float32)
    for f in range(6):
        sel = face == f
        if not sel.any():
            continue
        a, b = [k for k in range(3) if k != f // 2]
        uv = np.stack([rel[sel, a], rel[sel, b]], 1).astype(np.float32) * (_TEX - 1)
        out[sel] = bilinear(_face_textures()[f], uv[:, 0], uv[:, 1])
    return out


def render(view: View, camera: PinholeCamera = CAMERA):
    """``(rgb uint8 (H, W, 3), depth (H, W), world points (H, W, 3))`` of a view of the room."""
    H, W = camera.height, camera.width
    xs, ys = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays_cam = pixel_rays(camera, np.stack([xs.ravel(), ys.ravel()], 1))
    dirs = rays_cam @ view.R  # R^T applied to each row
    pts, face = intersect_room(view.centre[None], dirs)
    gray = _shade(pts, face)
    rgb = np.repeat((gray * 255).round().astype(np.uint8)[:, None], 3, 1).reshape(H, W, 3)
    depth = (pts @ view.R.T + view.t)[:, 2].reshape(H, W)
    return rgb, depth, pts.reshape(H, W, 3)


def room_view(i: int, n: int, kind: str = "mapping", radius: float = 0.6, height: float = 1.3,
              phase: float = 0.0, name: str | None = None) -> View:
    """Camera ``i`` of ``n`` on a circle of ``radius`` at ``height``, looking outward at the walls."""
    a = 2 * math.pi * i / n + phase
    eye = np.array([radius * math.cos(a), 0.7 * radius * math.sin(a), height + 0.15 * math.sin(3 * a)])
    target = eye + np.array([math.cos(a + 0.5), math.sin(a + 0.5), -0.15])
    R, t = look_at_pose(eye, target, up=(0.0, 0.0, 1.0))
    return View(name or f"{kind}{i:03d}", CAMERA, R, t, kind=kind)


def room_images(views, camera: PinholeCamera = CAMERA) -> list[ViewImage]:
    return [ViewImage(v, render(v, camera)[0]) for v in views]


def test_rendered_points_project_back_to_their_pixels():
    view = room_view(3, 12)
    rgb, depth, pts = render(view)
    uv, z = project_points(CAMERA, view.R, view.t, pts.reshape(-1, 3))
    xs, ys = np.meshgrid(np.arange(CAMERA.width) + 0.5, np.arange(CAMERA.height) + 0.5)
    assert np.abs(uv - np.stack([xs.ravel(), ys.ravel()], 1)).max() < 1e-6
    assert np.allclose(z, depth.ravel())
    inside = (pts >= ROOM_MIN - 1e-6) & (pts <= ROOM_MAX + 1e-6)
    assert inside.all() and (depth > 0.3).all()
    assert rgb.std() > 20  # textured, not flat


def test_texture_is_view_independent():
    # The same wall point seen from two cameras has the same grey value (a static scene).
    a, b = room_view(0, 12), room_view(0, 12, radius=0.4, phase=0.05)
    rgb_a, _, pts_a = render(a)
    uv, z = project_points(CAMERA, b.R, b.t, pts_a.reshape(-1, 3))
    rgb_b, _, _ = render(b)
    ok = (z > 0) & (uv[:, 0] > 1) & (uv[:, 0] < CAMERA.width - 1) & (uv[:, 1] > 1) & (uv[:, 1] < CAMERA.height - 1)
    got = bilinear(rgb_b[..., 0].astype(np.float32), uv[ok, 0] - 0.5, uv[ok, 1] - 0.5)
    assert ok.mean() > 0.3
    assert np.median(np.abs(got - rgb_a[..., 0].ravel()[ok])) < 3.0
