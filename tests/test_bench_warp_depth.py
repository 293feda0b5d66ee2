"""benchmarks/bench_warp_depth.py: the forward splat its depth figures rest on, on an analytic wall."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from pipeline.core.camera import PinholeCamera, look_at_pose

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bench_warp_depth", ROOT / "benchmarks" / "bench_warp_depth.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

CAM = PinholeCamera(160, 120, 140.0, 150.0, 80.0, 60.0)
WALL_X = 2.0


def wall_depth(camera, R, t, wall_x=WALL_X):
    """Camera-z depth of the plane x = wall_x at every pixel centre (NaN where the ray misses it)."""
    ys, xs = np.mgrid[0 : camera.height, 0 : camera.width]
    d_cam = np.stack([(xs + 0.5 - camera.cx) / camera.fx, (ys + 0.5 - camera.cy) / camera.fy, np.ones_like(xs, float)])
    d_world = np.tensordot(R.T, d_cam, axes=1)
    centre = -R.T @ t
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (wall_x - centre[0]) / d_world[0]
    return np.where(s > 0, s, np.nan)


def test_splat_of_a_reference_depth_gives_the_novel_cameras_depth_of_the_wall():
    R_ref, t_ref = look_at_pose(np.zeros(3), np.array([WALL_X, 0.0, 0.0]))
    R_new, t_new = look_at_pose(np.array([0.1, 0.25, 0.05]), np.array([WALL_X, 0.45, -0.1]))
    ref = wall_depth(CAM, R_ref, t_ref)
    truth = wall_depth(CAM, R_new, t_new)
    splat = bench.splat_depth([(ref, CAM, R_ref, t_ref)], CAM, R_new, t_new)
    assert splat.shape == (CAM.height, CAM.width)
    seen = np.isfinite(splat)
    assert 0.4 < seen.mean() < 0.98  # the novel camera looks partly past the reference's frustum
    assert np.isnan(splat[:, 0]).all()  # its left edge (world +y) sees wall the reference never saw
    rel = np.abs(splat[seen] - truth[seen]) / truth[seen]
    assert np.median(rel) < 0.01 and rel.max() < 0.05  # half-resolution z-buffer, nearest upsampling
    err = bench.depth_error(splat, truth)
    assert err["within_5pc"] == 1.0 and abs(err["compared"] - seen.mean()) < 1e-9


def test_the_nearest_surface_wins_and_a_missing_reference_depth_counts_as_none():
    R_ref, t_ref = look_at_pose(np.zeros(3), np.array([WALL_X, 0.0, 0.0]))
    far, near = wall_depth(CAM, R_ref, t_ref, 3.0), wall_depth(CAM, R_ref, t_ref, 1.5)
    both = bench.splat_depth([(far, CAM, R_ref, t_ref), (near, CAM, R_ref, t_ref)], CAM, R_ref, t_ref)
    assert np.nanmax(np.abs(both - near)) < 0.02  # the nearer of the two surfaces at each pixel
    holes = near.copy()
    holes[:, :40] = np.nan  # the reference has no depth there: those pixels get none
    part = bench.splat_depth([(holes, CAM, R_ref, t_ref)], CAM, R_ref, t_ref)
    assert np.isnan(part[:, :38]).all() and np.isfinite(part[:, 42:]).all()
    assert bench.depth_error(np.full_like(near, np.nan), near)["compared"] == 0.0
