"""Depth maps registered to a capture's images, bpy-free: back-projection, exact sparse points,
covisibility, and where a rendered capture (the demo room) keeps each view's depth."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .camera import project_points
from .capture import Capture, View


def _valid_depth(z: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return np.isfinite(z) & (z > 0) & (z < 50)


def backproject_pixels(view: View, xs: np.ndarray, ys: np.ndarray, z: np.ndarray) -> np.ndarray:
    """World points seen at integer pixels (xs, ys) with camera-z depth z (pixel centres at +0.5)."""
    cam = view.camera
    Xc = np.stack([(xs + 0.5 - cam.cx) / cam.fx * z, (ys + 0.5 - cam.cy) / cam.fy * z, z], axis=1)
    return (Xc - view.t) @ view.R  # R^T (Xc - t)


def sparse_points_from_depth(views, images, depths, n_points: int, seed: int = 0):
    """Back-project random pixels of the mapping views into world points (an exact 'SfM' cloud)."""
    rng = np.random.default_rng(seed)
    per_view = max(1, n_points // max(1, len(views)))
    pts, cols = [], []
    for v, img, d in zip(views, images, depths):
        H, W = d.shape
        ys = rng.integers(0, H, per_view)
        xs = rng.integers(0, W, per_view)
        z = d[ys, xs]
        ok = _valid_depth(z)
        ys, xs, z = ys[ok], xs[ok], z[ok]
        pts.append(backproject_pixels(v, xs, ys, z))
        cols.append(img[ys, xs])
    pts = np.concatenate(pts) if pts else np.zeros((0, 3))
    cols = np.concatenate(cols).astype(np.uint8) if cols else np.zeros((0, 3), np.uint8)
    counts = observation_counts(views, depths, pts)
    return pts, cols, counts


def observation_counts(views, depths, points, rel_tol: float = 0.02) -> np.ndarray:
    """How many views see each point unoccluded (projected inside, depth agrees within rel_tol)."""
    counts = np.zeros(len(points), dtype=np.int32)
    for v, d in zip(views, depths):
        uv, z = project_points(v.camera, v.R, v.t, points)
        H, W = d.shape
        with np.errstate(invalid="ignore"):
            inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        idx = np.nonzero(inside)[0]
        px = np.clip(uv[idx, 0].astype(int), 0, W - 1)
        py = np.clip(uv[idx, 1].astype(int), 0, H - 1)
        seen = np.abs(d[py, px] - z[idx]) < rel_tol * z[idx]
        counts[idx[seen]] += 1
    return counts


def covisible_mask(view: View, depth: np.ndarray, other_views, other_depths, min_views: int = 1,
                   rel_tol: float = 0.02) -> np.ndarray:
    """Pixels of ``view`` whose surface point (from its exact depth) at least ``min_views`` of
    ``other_views`` see unoccluded: the part of a held-out view that training views observed.
    Pixels without valid depth (background) count as not covisible."""
    H, W = depth.shape
    ys, xs = np.mgrid[0:H, 0:W]
    ys, xs, z = ys.ravel(), xs.ravel(), depth.ravel()
    ok = _valid_depth(z)
    counts = np.zeros(H * W, dtype=np.int32)
    counts[ok] = observation_counts(other_views, other_depths, backproject_pixels(view, xs[ok], ys[ok], z[ok]),
                                    rel_tol=rel_tol)
    return (counts >= min_views).reshape(H, W)


def depth_path(image_dir, view_name: str) -> Path:
    """Where a rendered capture keeps a view's exact depth map: ``<image dir>/depth/<view>.npy``
    (metric camera z, float32, registered to the view's image)."""
    return Path(image_dir or ".") / "depth" / f"{view_name}.npy"


def load_depth(capture: Capture, view: View) -> np.ndarray:
    return np.load(depth_path(capture.image_dir, view.name))


def registered_depths(capture: Capture, views) -> dict:
    """Depth maps registered to the images, by view name: the demo room's exact depth
    (:func:`depth_path`, metric camera z). Other captures have none."""
    from .errors import InputError

    out = {}
    for v in views:
        path = depth_path(capture.image_dir, v.name)
        if path.is_file():
            try:
                out[v.name] = np.load(path)
            except (OSError, ValueError) as exc:
                raise InputError(path, f"not a readable depth map ({exc})") from None
    return out
