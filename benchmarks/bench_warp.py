"""Benchmark of the warp refiner's core (pipeline.views.warp.warp_view) on synthetic inputs.

Run: ``.venv/bin/python benchmarks/bench_warp.py [--width 640] [--height 480] [--k 4] [--repeats 5]``

The scene is a slanted, textured wall 2-4 m in front of the novel camera; the K references sit
around it (10-20 cm away, a few degrees turned), so nearly every pixel is warped from every
reference (the worst case for the per-reference work). Reference depths are exact, so the
visibility test passes almost everywhere. Prints the time per view (median of the repeats) and
the fraction of warped pixels. Target: well under 0.5 s per view at 640x480, K = 4 on
2 cores.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def plane_depth(cam, R, t, n, d0):
    """Camera-z depth of the plane n . X = d0 (world) seen from (R, t)."""
    import numpy as np

    ys, xs = np.mgrid[0:cam.height, 0:cam.width]
    rays_c = np.stack([(xs + 0.5 - cam.cx) / cam.fx, (ys + 0.5 - cam.cy) / cam.fy, np.ones(xs.shape)], -1)
    rays_w = rays_c @ R  # R^T r
    c = -R.T @ t
    s = (d0 - n @ c) / (rays_w @ n)  # X = c + s * rays_w, camera z = s
    return s.astype(np.float32)


def make_inputs(width: int, height: int, k: int, seed: int = 0):
    import numpy as np

    from pipeline.core.camera import PinholeCamera, look_at_pose
    from pipeline.views.refiner_base import ReferenceView

    rng = np.random.default_rng(seed)
    f = width / 2 / np.tan(np.radians(30))
    cam = PinholeCamera(width, height, f, f, width / 2, height / 2)
    n = np.array([0.2, 0.0, 1.0])
    n /= np.linalg.norm(n)
    d0 = 3.0
    R, t = look_at_pose([0, 0, 0], [0, 0, 1], up=(0, -1, 0))
    depth = plane_depth(cam, R, t, n, d0)
    image = rng.uniform(0, 1, (height, width, 3)).astype(np.float32)
    refs = []
    for i in range(k):
        eye = rng.uniform(-0.2, 0.2, 3)
        Rk, tk = look_at_pose(eye, [rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), 3.0], up=(0, -1, 0))
        photo = rng.uniform(0, 1, (height, width, 3)).astype(np.float32)
        refs.append(ReferenceView(f"map_{i:03d}", i, photo, cam, Rk, tk, plane_depth(cam, Rk, tk, n, d0)))
    return image, depth, cam, R, t, refs


def main() -> int:
    import numpy as np

    from pipeline.views.warp import WarpSettings, warp_view

    ap = argparse.ArgumentParser()
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--k", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--blend", default="angle")
    args = ap.parse_args()

    image, depth, cam, R, t, refs = make_inputs(args.width, args.height, args.k)
    settings = WarpSettings(k=args.k, blend=args.blend)
    warp_view(image, depth, cam, R, t, refs, settings)  # warm-up (imports, allocations)
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        refined, weight, source = warp_view(image, depth, cam, R, t, refs, settings)
        times.append(time.perf_counter() - t0)
    warped = float((weight > 0).mean())
    print(f"warp_view {args.width}x{args.height}, K = {args.k}, blend = {args.blend}: "
          f"{np.median(times) * 1000:.1f} ms per view (median of {args.repeats}; min {min(times) * 1000:.1f}, "
          f"max {max(times) * 1000:.1f}); warped pixels {warped * 100:.1f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
