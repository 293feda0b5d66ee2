"""Localisation of query images against a trained SCR head: dense 2D-3D matches + PnP-RANSAC.

Solvers: ``cv2`` (``solvePnPRansac`` with USAC parameters, then Levenberg-Marquardt refinement on
the inliers; cv2 pixel centres on integers, so ``PinholeCamera.K_opencv`` and pixels - 0.5) and
``poselib`` (LO-RANSAC with bundle refinement, COLMAP pixel convention). Poses are returned as
COLMAP world-to-camera ``(R, t)`` and OpenCV-axes camera-to-world 4x4 matrices.
Default ``poselib``: on redkitchen base predictions it gave 1.8 cm / 0.56 deg median against
cv2's 2.4 cm / 0.61 deg at about the same cost (~100 ms per 640x480 query, see docs/scr.md).

Query images may have any size as long as their intrinsics match the image: each is resized to
the working height with its intrinsics scaled (so queries of another size than the mapping
images localise; an image whose size contradicts its intrinsics is an InputError).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..core.camera import PinholeCamera, camera_to_world_matrix
from .encoder import cell_centres, encode, resize_for_encoder
from .precision import autocast_context
from ..core.errors import InputError

SOLVERS = ("cv2", "poselib")


@dataclass
class PoseEstimate:
    name: str
    R: np.ndarray
    t: np.ndarray
    inliers: int
    correspondences: int
    seconds: float
    ok: bool

    @property
    def cam_to_world(self) -> np.ndarray:
        return camera_to_world_matrix(self.R, self.t)


@torch.no_grad()
def predict_correspondences(head, encoder, rgb, camera: PinholeCamera, image_height: int, device: str = "cpu",
                            autocast: bool | None = None, source: str = "query"):
    """``(pixels (n, 2), scene coords (n, 3), working camera)`` for every feature cell of an image.
    ``autocast``: mixed precision; None chooses by the hardware (:mod:`.precision`)."""
    gray, cam = resize_for_encoder(rgb, camera, image_height, source=source)
    f = encode(encoder, gray, device, autocast, source=source)
    with autocast_context(device, autocast):
        coords = head.predict_dense(f)
    coords = coords.float().cpu().numpy().reshape(-1, 3).astype(np.float64)
    pix = cell_centres(f.shape[1], f.shape[2]).reshape(-1, 2)
    ok = np.all(np.isfinite(coords), axis=1)
    return pix[ok], coords[ok], cam


def solve_pnp(pixels: np.ndarray, points: np.ndarray, camera: PinholeCamera, solver: str = "cv2",
              threshold: float = 10.0, max_iterations: int = 10000, seed: int = 0):
    """PnP-RANSAC with refinement. Returns ``(ok, R, t, inlier mask)`` (COLMAP world-to-camera)."""
    pixels = np.ascontiguousarray(pixels, dtype=np.float64)
    points = np.ascontiguousarray(points, dtype=np.float64)
    n = len(pixels)
    if n < 4:
        return False, np.eye(3), np.zeros(3), np.zeros(n, bool)
    if solver == "cv2":
        import cv2

        p = cv2.UsacParams()
        p.threshold = float(threshold)
        p.maxIterations = int(max_iterations)
        p.confidence = 0.9999
        p.randomGeneratorState = int(seed)
        img = pixels - 0.5
        try:
            ok, _, rvec, tvec, inl = cv2.solvePnPRansac(points, img, camera.K_opencv, None, params=p)
        except cv2.error:
            ok = False
        if not ok or inl is None or len(inl) < 4:
            return False, np.eye(3), np.zeros(3), np.zeros(n, bool)
        idx = inl.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(points[idx], img[idx], camera.K_opencv, None, rvec, tvec)
        R = cv2.Rodrigues(rvec)[0]
        t = tvec.ravel()
        proj = points @ R.T + t
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = proj[:, :2] / proj[:, 2:3] * [camera.fx, camera.fy] + [camera.cx, camera.cy]
        mask = (proj[:, 2] > 0) & (np.linalg.norm(uv - pixels, axis=1) < threshold)
        return True, R, t, mask
    if solver == "poselib":
        import poselib

        cam = {"model": "PINHOLE", "width": camera.width, "height": camera.height,
               "params": [camera.fx, camera.fy, camera.cx, camera.cy]}
        pose, info = poselib.estimate_absolute_pose(pixels, points, cam,
                                                    {"max_reproj_error": float(threshold),
                                                     "max_iterations": int(max_iterations), "min_iterations": 100,
                                                     "seed": int(seed)}, {})
        mask = np.asarray(info["inliers"], bool)
        return bool(mask.sum() >= 4), np.asarray(pose.R), np.asarray(pose.t), mask
    raise InputError("solver", f"unknown PnP solver {solver!r}; choose one of {SOLVERS}")


def localize(head, encoder, queries, image_root=None, image_height: int = 480, solver: str = "poselib",
             threshold: float = 10.0, device: str = "cpu", autocast: bool | None = None, progress: bool = False) -> list:
    """Estimate the pose of each query (a View with an image file, or a ViewImage)."""
    from tqdm import tqdm

    from ..io.datasets import load_rgb
    from .buffer import ViewImage

    out = []
    for q in tqdm(list(queries), desc="localising", disable=not progress, leave=False):
        if isinstance(q, ViewImage):
            view, rgb = q.view, q.rgb
        else:
            view = q
            if view.image_path is None:
                raise InputError(view.name, "query has no image")
            p = Path(view.image_path)
            rgb = load_rgb(Path(image_root) / p if image_root and not p.is_absolute() else p, view.camera, view.camera_id)
        if view.camera is None:
            raise InputError(view.name, "missing intrinsics for this query")
        t0 = time.time()
        pix, pts, cam = predict_correspondences(head, encoder, rgb, view.camera, image_height, device, autocast,
                                                source=view.name)
        ok, R, t, mask = solve_pnp(pix, pts, cam, solver, threshold)
        out.append(PoseEstimate(view.name, R, t, int(mask.sum()), len(pix), time.time() - t0, ok))
    return out
