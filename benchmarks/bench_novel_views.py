"""Figures for novel-view sampling: neighbourhood sampler throughput and FisherRF cost per view.

Run: .venv/bin/python benchmarks/bench_novel_views.py  (prints figures; no assertions)
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))


def main():
    import torch

    from conftest import shared_data_dir
    from pipeline.views.fisher import select_next_best_views, view_fisher
    from pipeline.gaussians.render import render
    from pipeline.gaussians.model import GaussianModel
    from pipeline.views.sampling import SamplingSettings, sample_novel_views
    from test_novel_views import kitchen_capture

    torch.set_num_threads(2)
    cap = kitchen_capture(shared_data_dir() / "redkitchen", frames=range(0, 600, 2))
    for min_d, min_c in ((0.0, 0.0), (0.3, 0.3)):
        s = SamplingSettings(count=1000, seed=0, min_distance=min_d, min_coverage=min_c)
        t0 = time.perf_counter()
        views = sample_novel_views(cap, s)
        dt = time.perf_counter() - t0
        print(f"neighbourhood: {len(views)} views around {len(cap.views)} poses, {len(cap.points)} sparse points, "
              f"constraints d>={min_d} c>={min_c}: {dt:.2f} s ({1e3 * dt / len(views):.2f} ms/view)")

    rng = np.random.default_rng(0)
    for n in (2000, 20000):
        pts = cap.points[rng.choice(len(cap.points), n)]
        model = GaussianModel.from_points(pts, rng.uniform(0, 1, (n, 3)), sh_degree=1, opacity=0.5)
        for side in (64, 128):
            view = cap.views[0]
            view_fisher(model, view, render_fn=render, long_side=side, probes=1)  # warm-up (numba)
            t0 = time.perf_counter()
            view_fisher(model, view, render_fn=render, long_side=side, probes=2)
            dt = time.perf_counter() - t0
            print(f"fisher: {n} Gaussians, {side} px long side, 2 probes: {1e3 * dt:.0f} ms per view")
        cands = views[:40]
        select_next_best_views(model, cap.views[::30], cands[:4], 1, render_fn=render, long_side=64, probes=2)  # warm-up
        t0 = time.perf_counter()
        select_next_best_views(model, cap.views[::30], cands, 10, render_fn=render, long_side=64, probes=2)
        dt = time.perf_counter() - t0
        print(f"fisher selection: {n} Gaussians, {len(cap.views[::30])} mapping + {len(cands)} candidates -> 10 picks: "
              f"{dt:.1f} s")


if __name__ == "__main__":
    main()
