"""Held-out quality of the warp refiner: PSNR of raw Gaussian renders and of warp-refined ones at
the query poses of a workspace, against the query photos (which neither the model nor the warp
ever saw), plus the time per view and of the reference depths.

Run (a workspace whose gaussians stage is done, e.g. from benchmarks/redkitchen_gaps.toml):
    .venv/bin/python benchmarks/bench_warp_quality.py -w WS [--k 4] [--tolerance 0.05] [--blend angle]
        [--depth median] [--out results.json]

PSNR is reported on all pixels and on the pixels the warp took from a mapping photo (WarpWeight
> 0: pixels whose 3D point some mapping view observes, by its depth), where the two differ.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workspace", "-w", required=True)
    ap.add_argument("--k", type=int, default=4)
    ap.add_argument("--tolerance", type=float, default=0.05)
    ap.add_argument("--blend", default="angle")
    ap.add_argument("--depth", default="median")
    ap.add_argument("--max-views", type=int, default=0, help="only the first N queries (0: all)")
    ap.add_argument("--ref-depth-scale", type=int, default=1, help="render.reference_depth_scale")
    ap.add_argument("--pool", default="shared", choices=("nearest", "shared"),
                    help="render.reference_pool; shared: the pool is each query's nearest mapping view, as the "
                         "render stage makes it from the views it renders")
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)

    import numpy as np
    import torch

    from pipeline.gaussians.model import read_ply
    from pipeline.gaussians.render import render
    from pipeline.gaussians.losses import psnr
    from pipeline.io.images import load_image
    from pipeline.workspace.workspace import Workspace
    from pipeline.stages.base import load_capture
    from pipeline.stages.render import refine_view
    from pipeline.views.reference import ReferenceDepths, reference_choice, references_for
    from pipeline.views.refine import get_refiner
    from pipeline.views.refiner_base import RefineRequest

    torch.set_num_threads(2)
    ws = Workspace(args.workspace)
    capture = load_capture(ws)
    model = read_ply(ws.gaussians_ply)
    mapping, queries = capture.views_of_kind("mapping"), capture.views_of_kind("query")
    if args.max_views:
        queries = queries[: args.max_views]
    refiner = get_refiner("warp", k=args.k, depth_tolerance=args.tolerance, blend=args.blend, depth=args.depth)
    depths = ReferenceDepths(ws, capture, model, ws.stage_entry("gaussians").get("output_key"), "auto",
                             args.ref_depth_scale)
    if args.pool == "shared":  # the render stage's pool, made from the views it renders (here the queries)
        members = sorted({reference_choice(refiner, [v], mapping)[v.name][0] for v in queries})
    rows, t_render, t_refs, t_warp = [], 0.0, 0.0, 0.0
    for q in queries:
        photo = load_image(capture.image_path(q), camera=q.camera, camera_id=q.camera_id)
        t0 = time.perf_counter()
        with torch.no_grad():
            r = render(model, q.camera, q.R, q.t, return_median_depth=True)
        t1 = time.perf_counter()
        chosen = None
        if args.pool == "shared":
            sub = [mapping[i] for i in members]
            chosen = [members[j] for j in reference_choice(refiner, [q], sub)[q.name]]
        refs = references_for(refiner, q, mapping, capture, depths, chosen)
        t2 = time.perf_counter()
        req = RefineRequest(image=r["rgb"].clamp(0, 1).numpy(), camera=q.camera, R=q.R, t=q.t,
                            alpha=r["alpha"].numpy(), depth=r["depth"].numpy(),
                            median_depth=r["median_depth"].numpy(), references=refs, name=q.name)
        out = refine_view(refiner, req)
        t3 = time.perf_counter()
        t_render, t_refs, t_warp = t_render + t1 - t0, t_refs + t2 - t1, t_warp + t3 - t2
        mask = np.asarray(out.layers["WarpWeight"]) > 0
        rows.append({"view": q.name, "warped": float(mask.mean()),
                     "psnr_raw": psnr(req.image, photo), "psnr_warp": psnr(out.image, photo),
                     "psnr_raw_warped_px": psnr(req.image, photo, mask) if mask.any() else None,
                     "psnr_warp_warped_px": psnr(out.image, photo, mask) if mask.any() else None})
        print(f"{q.name}: warped {rows[-1]['warped'] * 100:5.1f} %  raw {rows[-1]['psnr_raw']:.2f} dB  "
              f"warp {rows[-1]['psnr_warp']:.2f} dB", flush=True)

    def mean(key):
        vals = [r[key] for r in rows if r[key] is not None]
        return float(np.mean(vals)) if vals else None

    n = max(1, len(rows))
    summary = {"workspace": str(ws.root), "views": len(rows), "k": args.k, "tolerance": args.tolerance,
               "blend": args.blend, "depth": args.depth, "reference_depth_scale": args.ref_depth_scale, "reference_pool": args.pool,
               "warped_mean": mean("warped"),
               "psnr_raw_mean": mean("psnr_raw"), "psnr_warp_mean": mean("psnr_warp"),
               "psnr_raw_warped_px_mean": mean("psnr_raw_warped_px"),
               "psnr_warp_warped_px_mean": mean("psnr_warp_warped_px"),
               "render_s_per_view": t_render / n, "reference_setup_s_per_view": t_refs / n,
               "warp_s_per_view": t_warp / n, "reference_depths_rendered": depths.rendered}
    print(json.dumps(summary, indent=2))
    if args.out:
        Path(args.out).write_text(json.dumps({"summary": summary, "views": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
