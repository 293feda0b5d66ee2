"""Benchmark of the CPU Gaussian renderer: 100,000 Gaussians at 640x480 (target: forward < 2 s on 2 cores).

Run: ``.venv/bin/python benchmarks/bench_render.py [--gaussians 100000] [--repeats 3] [--threads 2]``
Prints JIT compile time (first call; later processes load the numba cache) separately from
steady-state figures, and a breakdown by stage of the fused CPU path.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def make_scene(n: int, seed: int = 0, size: float = 1.0):
    """Gaussians filling the view frustum 2-6 m away, sized by nearest neighbours (times ``size``), random shapes."""
    import numpy as np
    import torch

    from pipeline.gaussians.model import GaussianModel

    rng = np.random.default_rng(seed)
    xyz = np.stack([rng.uniform(-2.5, 2.5, n), rng.uniform(-1.8, 1.8, n), rng.uniform(2.0, 6.0, n)], axis=1)
    model = GaussianModel.from_points(xyz, rng.uniform(0, 1, (n, 3)), sh_degree=3)
    f = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    model.quats = f(rng.normal(size=(n, 4)))
    model.log_scales = model.log_scales + f(rng.normal(0.0, 0.3, (n, 3))) + float(np.log(size))
    model.opacity_logits = f(rng.normal(0.0, 2.0, n))
    model.sh[:, 1:] = f(rng.normal(0.0, 0.2, (n, 15, 3)))
    return model


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--gaussians", type=int, default=100_000)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--size", type=float, default=1.0,
                    help="splat size factor: 1 = nearest-neighbour sizes (opaque view); 0.3 = small splats, "
                         "see-through view with little early termination")
    ap.add_argument("--cold", action="store_true", help="compile into an empty numba cache (measures JIT time)")
    a = ap.parse_args()
    os.environ.setdefault("NUMBA_NUM_THREADS", str(a.threads))
    if a.cold:
        import tempfile

        os.environ["NUMBA_CACHE_DIR"] = tempfile.mkdtemp(prefix="numba_cold_")
    import numba
    import numpy as np
    import torch

    torch.set_num_threads(a.threads)
    numba.set_num_threads(min(a.threads, numba.config.NUMBA_NUM_THREADS))
    from pipeline.gaussians import render_cpu
    from pipeline.core.camera import PinholeCamera
    from pipeline.gaussians.render import render

    cam = PinholeCamera(a.width, a.height, 525.0 * a.width / 640, 525.0 * a.width / 640, a.width / 2, a.height / 2)
    R, t = np.eye(3), np.zeros(3)
    model = make_scene(a.gaussians, size=a.size)
    print(f"scene: {a.gaussians} Gaussians (SH degree 3, size factor {a.size}), {a.width}x{a.height}, torch threads {torch.get_num_threads()}, "
          f"numba threads {numba.get_num_threads()}, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")

    t0 = time.perf_counter()
    m = model.clone().requires_grad_(True)
    out = render(m, cam, R, t, backend="cpu")
    (out["rgb"].sum() + out["depth"].sum()).backward()
    what = "JIT compile (empty cache)" if a.cold else "numba cache load (or compile if stale)"
    print(f"first call, {what} + one forward/backward: {time.perf_counter() - t0:.2f} s")

    fwd, fb = [], []
    for _ in range(a.repeats):
        with torch.no_grad():
            t0 = time.perf_counter()
            out = render(model, cam, R, t, backend="cpu")
            fwd.append(time.perf_counter() - t0)
        m = model.clone().requires_grad_(True)
        t0 = time.perf_counter()
        out = render(m, cam, R, t, backend="cpu")
        (out["rgb"].sum() + out["depth"].sum() + out["alpha"].sum()).backward()
        fb.append(time.perf_counter() - t0)
    print(f"forward:            median {np.median(fwd):.3f} s  (min {min(fwd):.3f})   target < 2 s")
    print(f"forward + backward: median {np.median(fb):.3f} s  (min {min(fb):.3f})")
    print(f"coverage: mean alpha {out['alpha'].mean().item():.3f}")

    # Stage breakdown of the fused path (same kernels render() calls).
    fx, fy, cx, cy = cam.fx, cam.fy, cam.cx, cam.cy
    arrs = [x.detach().numpy() for x in (model.means, model.quats, model.log_scales, model.opacity_logits, model.sh)]
    campos = np.zeros(3, np.float32)
    pa = (*arrs, 16, R.astype(np.float32), t.astype(np.float32), campos, fx, fy, cx, cy, a.width, a.height)
    stages = {}

    def timed(name, fn, *args):
        t0 = time.perf_counter()
        res = fn(*args)
        stages[name] = time.perf_counter() - t0
        return res

    m2d, conic, depth, opac, ext, color, valid = timed("project + SH", render_cpu._project_forward, *pa, 0.01, 1e10)
    mx, my, ex, ey = m2d[:, 0].copy(), m2d[:, 1].copy(), ext[:, 0].copy(), ext[:, 1].copy()
    offsets, ids = timed("sort + bin", render_cpu._bin_valid, mx, my, ex, ey, depth, valid, a.width, a.height, 16)
    ra = (mx, my, conic[:, 0].copy(), conic[:, 1].copy(), conic[:, 2].copy(), opac, color, depth, ex, ey, offsets, ids,
          a.width, a.height, 16, np.zeros(3, np.float32))
    rgb, tf, ds, med, nv = timed("rasterize forward", render_cpu._forward, *ra, False)
    n_all = len(ids)
    offsets, ids, nv = timed("drop unreached entries", render_cpu._compact_lists, offsets, ids, nv, a.width, a.height, 16)
    ra = ra[:10] + (offsets, ids) + ra[12:]
    g = np.ones((a.height, a.width, 3), np.float32)
    gh = np.ones((a.height, a.width), np.float32)
    grads = timed("rasterize backward", render_cpu._backward, *ra, tf, nv, g, gh, gh)
    per_g = timed("sum entry gradients", render_cpu._sum_entries, ids, grads, len(mx))
    timed("project + SH backward", render_cpu._project_backward, *pa, valid, conic, opac, color,
          np.ascontiguousarray(per_g[:, :2]), np.ascontiguousarray(per_g[:, 2:5]), np.ascontiguousarray(per_g[:, 9]),
          np.ascontiguousarray(per_g[:, 5]), np.ascontiguousarray(per_g[:, 6:9]))
    print(f"breakdown ({int(valid.sum())} visible Gaussians, {n_all} tile entries "
          f"({n_all / max(1, int(valid.sum())):.1f} tiles per Gaussian), {len(ids)} reached before termination):")
    for k, v in stages.items():
        print(f"  {k:24s} {v * 1e3:8.1f} ms")
    print("method: fused numba projection/EWA/SH per Gaussian (prange); one global depth sort; CSR tile lists "
          "(16x16 tiles, exact alpha>=1/255 support boxes); forward parallel over tiles, each Gaussian touching only "
          "its support box, stop at T<1e-4; entries no pixel reached are dropped; backward replays each tile back to front from saved T and visit counts, "
          "one gradient row per tile entry (no atomics), summed per Gaussian.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
