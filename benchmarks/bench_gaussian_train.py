"""Quality and time of the 3DGS trainer: PSNR on held-out views of two scenes.

* ``synthetic``: the demo room rendered by Blender (Cycles) from known cameras
  (:mod:`pipeline.blender.demo_room`); trained on the mapping views, evaluated on the query views
  (other positions and headings), initialised from its depth-derived sparse points.
* ``redkitchen``: 7-Scenes redkitchen (shared data), a subset of frames at reduced resolution;
  every ``--holdout``-th frame of the subset is held out. No sparse points exist: the start is
  depth maps back-projected (depth is not registered to colour, so colours and positions are
  approximate).

Prints settings, time and PSNR (raw render, and exposure-matched with the held-out image's
histogram; on the synthetic scene also over the held-out pixels that some training view sees,
``psnr_test_covisible``: the rest of a held-out view was never observed). Figures, never assertions::

    .venv/bin/python benchmarks/bench_gaussian_train.py --scene both --iterations 2000
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.gaussians import train as gt  # noqa: E402
from pipeline.core.capture import Capture  # noqa: E402


def shared_data() -> Path:
    return Path(os.environ.get("POI_SHARED_DATA", ROOT.parent / "shared" / "data")).resolve()


def synthetic_capture(folder: Path, width: int, height: int, n_mapping: int, n_query: int, n_mapping_up: int = 0):
    from pipeline.blender.demo_room import read_capture_json, render_synthetic_capture
    from pipeline.core.demo_capture import SyntheticCaptureConfig

    marker = folder / "capture.json"
    if marker.exists():
        return read_capture_json(marker)
    cfg = SyntheticCaptureConfig(n_mapping=n_mapping, n_query=n_query, width=width, height=height,
                                 n_mapping_up=n_mapping_up, gap_views=0)
    return render_synthetic_capture(folder, cfg)


def redkitchen_capture(frames, n_points: int, seed: int = 0) -> Capture:
    """7-Scenes views plus points back-projected from their (unregistered, approximate) depth
    (the same start as the pipeline's capture stage)."""
    from pipeline.io.datasets import load_7scenes, points_from_7scenes_depth

    cap = load_7scenes(shared_data() / "redkitchen", frames=frames)
    points_from_7scenes_depth(cap, cap.views, n_points, seed)
    return cap


def covisible_masks(capture: Capture, test_views, train_views) -> dict:
    """Per held-out view: the pixels whose surface some training view sees (exact depth, demo room)."""
    from pipeline.core.depth import covisible_mask, load_depth

    train_depths = [load_depth(capture, v) for v in train_views]
    return {v.name: covisible_mask(v, load_depth(capture, v), train_views, train_depths) for v in test_views}


def run(name: str, capture: Capture, train_views, test_views, cfg: gt.TrainConfig, depths=None, masks=None) -> dict:
    from pipeline.io.datasets import load_rgb

    t0 = time.perf_counter()
    model, exposure, stats = gt.train_gaussians(capture, cfg, views=train_views, depths=depths)
    seconds = time.perf_counter() - t0
    test_images = [load_rgb(capture.image_path(v)) for v in test_views]
    ev = gt.evaluate_views(model, exposure, test_views, test_images, cfg, masks=masks)
    train_subset = train_views[:: max(1, len(train_views) // 6)]
    ev_train = gt.evaluate_views(model, exposure, train_subset,
                                 [load_rgb(capture.image_path(v)) for v in train_subset], cfg)
    row = {"scene": name, "train_views": len(train_views), "test_views": len(test_views),
           "resolution": stats["resolution"], "iterations": cfg.iterations, "init": stats["init"],
           "gaussians": stats["gaussians"], "sh_degree": cfg.sh_degree, "lambda_depth": cfg.lambda_depth, "seconds": round(seconds, 1),
           "psnr_test": round(ev["psnr"], 2), "psnr_test_exposure": round(ev["psnr_exposure"], 2),
           "psnr_train": round(ev_train["psnr"], 2)}
    if masks is not None:
        row.update(psnr_test_covisible=round(ev["psnr_masked"], 2), covisible_fraction=round(ev["masked_fraction"], 3))
    print(json.dumps(row), flush=True)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", choices=("synthetic", "redkitchen", "both"), default="both")
    ap.add_argument("--iterations", type=int, default=2000)
    ap.add_argument("--max-side", type=int, default=160, help="longest training image side (px)")
    ap.add_argument("--depth-weight", type=float, default=0.0,
                    help="synthetic: depth loss weight with the exact rendered depth (0: off)")
    ap.add_argument("--sh-degree", type=int, default=3, help="highest SH degree (0: view-independent colour)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--max-gaussians", type=int, default=40_000, help="densification cap (CPU budget)")
    ap.add_argument("--frames", type=int, default=40, help="redkitchen: frames in the subset")
    ap.add_argument("--frame-step", type=int, default=6, help="redkitchen: frame-number step (files step by 2)")
    ap.add_argument("--mapping", type=int, default=48, help="synthetic: mapping (training) views, as the demo")
    ap.add_argument("--mapping-up", type=int, default=0,
                    help="synthetic: extra mapping views looking up (they observe the tops of the walls)")
    ap.add_argument("--holdout", type=int, default=8, help="redkitchen: every n-th subset frame is held out")
    ap.add_argument("--workdir", default=None, help="where the synthetic capture is rendered (cached)")
    a = ap.parse_args(argv)
    cfg = gt.TrainConfig.for_iterations(a.iterations, max_side=a.max_side, num_threads=a.threads,
                                        max_gaussians=a.max_gaussians, lambda_depth=a.depth_weight,
                                        sh_degree=a.sh_degree)
    print(f"# settings: iterations={a.iterations} sh_degree={cfg.sh_degree} max_side={a.max_side} threads={a.threads} "
          f"lambda_dssim={cfg.lambda_dssim} densify_every={cfg.densify_every} until={cfg.densify_until} "
          f"opacity_reset_every={cfg.opacity_reset_every} max_gaussians={cfg.max_gaussians} exposure={cfg.exposure}", flush=True)
    if a.scene in ("synthetic", "both"):
        work = Path(a.workdir or tempfile.mkdtemp(prefix="poi_bench_3dgs_"))
        cap = synthetic_capture(work / f"room_{a.max_side}", a.max_side, a.max_side * 3 // 4, a.mapping, 8, a.mapping_up)
        from pipeline.core.depth import registered_depths

        mapping = cap.views_of_kind("mapping")
        depths = registered_depths(cap, mapping) if a.depth_weight > 0 else None
        queries = cap.views_of_kind("query")
        run("synthetic", cap, mapping, queries, cfg, depths, masks=covisible_masks(cap, queries, mapping))
    if a.scene in ("redkitchen", "both"):
        frames = [a.frame_step * i for i in range(a.frames)]
        cap = redkitchen_capture(frames, n_points=20_000)
        test = [v for i, v in enumerate(cap.views) if i % a.holdout == a.holdout // 2]
        train = [v for i, v in enumerate(cap.views) if i % a.holdout != a.holdout // 2]
        run("redkitchen", cap, train, test, cfg)
    return 0


if __name__ == "__main__":
    sys.exit(main())
