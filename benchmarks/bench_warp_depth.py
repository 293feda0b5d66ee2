"""Is the novel view's depth what limits the warp?  At the query poses of a 7-Scenes workspace:

* the error of the Gaussian render's median depth (what the warp refiner warps through) against
  the query frame's own 7-Scenes depth map (``frame-XXXXXX.depth.png``; not registered to the
  colour camera, so an approximate reference: a few millimetres to centimetres off at edges);
* held-out PSNR of the warp through that depth, and through a depth forward-splatted from the
  references' depth maps (their Gaussian median depth, or their 7-Scenes depth maps): a z-buffer
  of the references' back-projected pixels in the query camera at half resolution, one-pixel holes
  filled by the nearest surface, the render's depth where still empty. A splatted depth keeps only
  surfaces some reference sees, so floaters that only the novel view's render shows cannot bend it.

With ``--novel`` it also measures the depth at the workspace's novel views (the Fisher views the
SCR trains on), which have no depth map of their own: their reference depth is a splat of the
sensor depth maps of the ``k`` dataset frames nearest by pose (any frame of the folder, mapping or
not; the model saw none of them but the mapping ones). How good that proxy is shows at the
queries, where the same splat from the nearest frames other than the query itself is compared
with the query's own depth map (``proxy_at_queries``).

Run (a workspace whose gaussians stage is done, e.g. from benchmarks/redkitchen_sparse.toml):
    .venv/bin/python benchmarks/bench_warp_depth.py -w WS --sensor ../shared/data/redkitchen [--k 4] [--out r.json]

Figures only, never assertions.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def splat_depth(references, camera, R, t, down: int = 2) -> np.ndarray:
    """Camera-z depth of the novel view ``camera``/``R``/``t`` (COLMAP) from the references' depth
    maps (``(depth, camera, R, t)``; NaN or <= 0.05 m: no depth): nearest surface per pixel at
    1/``down`` resolution, one-pixel holes filled by the nearest neighbouring surface, upsampled
    nearest to the camera's size; NaN where no reference point lands."""
    import cv2

    W, H = max(1, camera.width // down), max(1, camera.height // down)
    sx, sy = W / camera.width, H / camera.height
    zbuf = np.full(H * W, np.inf, np.float32)
    for depth, cam_k, R_k, t_k in references:
        d = np.asarray(depth, np.float64)
        hk, wk = d.shape
        if (cam_k.width, cam_k.height) != (wk, hk):
            cam_k = cam_k.scaled(wk, hk)
        ys, xs = np.mgrid[0:hk, 0:wk]
        z = d.reshape(-1)
        ok = np.isfinite(z) & (z > 0.05)
        xs, ys, z = xs.reshape(-1)[ok], ys.reshape(-1)[ok], z[ok]
        Xc = np.stack([(xs + 0.5 - cam_k.cx) / cam_k.fx * z, (ys + 0.5 - cam_k.cy) / cam_k.fy * z, z])
        Xn = R @ (np.asarray(R_k).T @ (Xc - np.asarray(t_k).reshape(3, 1))) + np.asarray(t).reshape(3, 1)
        front = Xn[2] > 0.05
        zn = Xn[2][front]
        u = (camera.fx * Xn[0][front] / zn + camera.cx) * sx
        v = (camera.fy * Xn[1][front] / zn + camera.cy) * sy
        inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        np.minimum.at(zbuf, v[inside].astype(np.int64) * W + u[inside].astype(np.int64), zn[inside].astype(np.float32))
    zbuf = zbuf.reshape(H, W)
    hole = ~np.isfinite(zbuf)
    nearest = cv2.erode(np.where(hole, 1e6, zbuf).astype(np.float32), np.ones((3, 3), np.uint8))
    zbuf = np.where(hole & (nearest < 1e5), nearest, zbuf)
    zbuf[~np.isfinite(zbuf) | (zbuf >= 1e5)] = np.nan
    return cv2.resize(zbuf, (camera.width, camera.height), interpolation=cv2.INTER_NEAREST)


def depth_error(depth, reference) -> dict:
    """Median relative error and share within 5 % / 10 % where both have a depth."""
    m = np.isfinite(depth) & (depth > 0.05) & np.isfinite(reference) & (reference > 0)
    if not m.any():
        return {"median_rel": None, "within_5pc": None, "within_10pc": None, "compared": 0.0}
    rel = np.abs(depth[m] - reference[m]) / reference[m]
    return {"median_rel": float(np.median(rel)), "within_5pc": float((rel <= 0.05).mean()),
            "within_10pc": float((rel <= 0.10).mean()), "compared": float(m.mean())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workspace", "-w", required=True)
    ap.add_argument("--sensor", required=True, help="the 7-Scenes folder with frame-XXXXXX.depth.png")
    ap.add_argument("--k", type=int, default=4)
    ap.add_argument("--max-views", type=int, default=0, help="only the first N queries (0: all)")
    ap.add_argument("--novel", action="store_true", help="also the novel views, against the nearest frames' depth")
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)

    import torch

    from pipeline.core.camera import camera_centre
    from pipeline.gaussians.model import read_ply
    from pipeline.gaussians.render import render
    from pipeline.gaussians.losses import psnr
    from pipeline.io.images import load_image
    from pipeline.io.datasets import load_7scenes, read_7scenes_depth
    from pipeline.workspace.workspace import Workspace
    from pipeline.stages.base import load_capture, load_novel_views
    from pipeline.views.reference import ReferenceDepths, references_for
    from pipeline.views.refine import get_refiner, k_nearest_reference_views
    from pipeline.views.refiner_base import ReferenceView
    from pipeline.views.warp import WarpSettings, warp_view

    torch.set_num_threads(2)
    ws = Workspace(args.workspace)
    capture = load_capture(ws)
    model = read_ply(ws.gaussians_ply)
    mapping, queries = capture.views_of_kind("mapping"), capture.views_of_kind("query")
    if args.max_views:
        queries = queries[: args.max_views]
    refiner = get_refiner("warp", k=args.k)
    settings = WarpSettings(k=args.k)
    depths = ReferenceDepths(ws, capture, model, ws.stage_entry("gaussians").get("output_key"), "auto", 1)

    def sensor(view):
        d = read_7scenes_depth(args.sensor, view.name)
        if d is None:
            raise SystemExit(f"{args.sensor}: no depth map for {view.name}")
        return np.where(d > 0, d, np.nan).astype(np.float32)

    def geometry(refs):
        return [(r.depth, r.camera, np.asarray(r.R), np.asarray(r.t)) for r in refs]

    def median_depth(view):
        with torch.no_grad():
            r = render(model, view.camera, view.R, view.t, return_median_depth=True)
        return r, np.where(r["alpha"].numpy() > 0, r["median_depth"].numpy(), np.nan).astype(np.float32)

    frames = load_7scenes(args.sensor).views if args.novel else []

    def proxy_depth(view, skip: str = ""):
        """Splat of the sensor depth of the k dataset frames nearest to ``view`` (not ``skip``)."""
        pool = [f for f in frames if f.name != skip]
        near = [pool[i] for i in k_nearest_reference_views(view, pool, args.k)]
        return splat_depth([(sensor(f), f.camera, np.asarray(f.R), np.asarray(f.t)) for f in near],
                           view.camera, view.R, view.t), float(np.linalg.norm(view.centre - near[0].centre))

    rows, proxy_rows = [], []
    for q in queries:
        photo = load_image(capture.image_path(q), camera=q.camera, camera_id=q.camera_id)
        r, median = median_depth(q)
        image = r["rgb"].clamp(0, 1).numpy()
        refs = references_for(refiner, q, mapping, capture, depths)
        refs_sensor = [ReferenceView(x.name, x.index, x.image, x.camera, x.R, x.t, sensor(mapping[x.index]))
                       for x in refs]
        truth = sensor(q)
        splat_gs = splat_depth(geometry(refs), q.camera, q.R, q.t)
        splat_sensor = splat_depth(geometry(refs_sensor), q.camera, q.R, q.t)
        row = {"view": q.name, "psnr_raw": psnr(image, photo),
               "nearest_reference_m": float(min(np.linalg.norm(q.centre - camera_centre(x.R, x.t))
                                                for x in refs)),
               "depth_error": {"render_median": depth_error(median, truth),
                               "splat_references_gaussian": depth_error(splat_gs, truth),
                               "splat_references_sensor": depth_error(splat_sensor, truth)}}
        variants = {"render_median": (median, refs),
                    "splat_references_gaussian": (np.where(np.isfinite(splat_gs), splat_gs, median), refs),
                    "splat_references_sensor": (np.where(np.isfinite(splat_sensor), splat_sensor, median), refs_sensor)}
        for name, (depth, rr) in variants.items():
            out, weight, _ = warp_view(image, np.nan_to_num(depth, nan=0.0), q.camera, q.R, q.t, rr, settings)
            m = weight > 0
            row[name] = {"warped": float(m.mean()), "psnr": psnr(out, photo),
                         "psnr_warped_px": psnr(out, photo, m) if m.any() else None}
        rows.append(row)
        if args.novel:
            proxy, dist = proxy_depth(q, skip=q.name)
            proxy_rows.append({"view": q.name, "nearest_frame_m": dist, "proxy_vs_own": depth_error(proxy, truth),
                               "render_vs_proxy": depth_error(median, proxy)})
        print(f"{q.name}: raw {row['psnr_raw']:.2f} dB  " + "  ".join(
            f"{n} {row[n]['psnr']:.2f} dB ({row[n]['warped'] * 100:.0f} %, depth within 5 %: "
            f"{(row['depth_error'][n]['within_5pc'] or 0) * 100:.0f} %)" for n in variants), flush=True)

    def mean(values):
        values = [v for v in values if v is not None]
        return float(np.mean(values)) if values else None

    summary = {"workspace": str(ws.root), "views": len(rows), "k": args.k,
               "psnr_raw_mean": mean(r["psnr_raw"] for r in rows),
               "nearest_reference_m_mean": mean(r["nearest_reference_m"] for r in rows)}
    for n in ("render_median", "splat_references_gaussian", "splat_references_sensor"):
        summary[n] = {"warped_mean": mean(r[n]["warped"] for r in rows),
                      "psnr_mean": mean(r[n]["psnr"] for r in rows),
                      "psnr_warped_px_mean": mean(r[n]["psnr_warped_px"] for r in rows),
                      "depth_median_rel_median": float(np.median([r["depth_error"][n]["median_rel"] for r in rows
                                                                  if r["depth_error"][n]["median_rel"] is not None])),
                      "depth_within_5pc_mean": mean(r["depth_error"][n]["within_5pc"] for r in rows),
                      "depth_within_10pc_mean": mean(r["depth_error"][n]["within_10pc"] for r in rows)}
    result = {"summary": summary, "views": rows}
    if args.novel:
        novel_rows = []
        for v in load_novel_views(ws):
            _, median = median_depth(v)
            proxy, dist = proxy_depth(v)
            near_map = min(float(np.linalg.norm(v.centre - m.centre)) for m in mapping)
            novel_rows.append({"view": v.name, "nearest_frame_m": dist, "nearest_mapping_m": near_map,
                               "render_vs_proxy": depth_error(median, proxy)})
            e = novel_rows[-1]["render_vs_proxy"]
            print(f"{v.name}: nearest mapping {near_map:.2f} m, nearest frame {dist:.2f} m, depth within 5 % "
                  f"of the proxy: {(e['within_5pc'] or 0) * 100:.0f} % (compared {e['compared'] * 100:.0f} %)", flush=True)

        def block(rs, key):
            es = [r[key] for r in rs if r[key]["median_rel"] is not None]
            return {"median_rel_median": float(np.median([e["median_rel"] for e in es])) if es else None,
                    "within_5pc_mean": mean(e["within_5pc"] for e in es),
                    "within_10pc_mean": mean(e["within_10pc"] for e in es),
                    "compared_mean": mean(e["compared"] for e in es)}

        summary["proxy_at_queries"] = {"nearest_frame_m_mean": mean(r["nearest_frame_m"] for r in proxy_rows),
                                       "proxy_vs_own_depth": block(proxy_rows, "proxy_vs_own"),
                                       "render_vs_proxy": block(proxy_rows, "render_vs_proxy")}
        summary["novel"] = {"views": len(novel_rows),
                            "nearest_mapping_m_mean": mean(r["nearest_mapping_m"] for r in novel_rows),
                            "nearest_frame_m_mean": mean(r["nearest_frame_m"] for r in novel_rows),
                            "render_vs_proxy": block(novel_rows, "render_vs_proxy")}
        result.update(proxy_at_queries=proxy_rows, novel=novel_rows)
    print(json.dumps(summary, indent=2))
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
