"""Test-time pose refinement (evaluate.refine = "render") on a workspace whose evaluate stage has run:
per query the SCR pose's error and the refined one's, inliers, the reason, and the time per query
(the reference view included), then medians before / after.

Each query is localised again with the workspace's trained head (the evaluate stage's SCR pose:
same solver, same seed) and refined with the workspace's evaluate settings plus ``--set``
overrides, so one SCR run can be refined with several settings (passes, reference, thresholds):

    .venv/bin/python benchmarks/bench_pose_refine.py -w WS [--set evaluate.refine_passes=2]
        [--set evaluate.refine_reference=gaussian] [--limit 20] [--threads 2] [--out r.json]

``--from-csv``: only print what the evaluate stage wrote (eval/poses.csv of a run with refinement on).
``--ablation-mode poi --seeds 0,1,2,3,4``: refine the heads of an ablation (``ablation/<mode>_s<seed>``)
and write ``--out`` in the ablation file layout (``table``, ``paired``, ``runs``): mode ``poi`` is the
SCR pose, ``poi_refine`` the refined one, paired by seed (negative = refinement better).
Figures only, never assertions.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _summary(before, after, seconds, accepted) -> dict:
    from pipeline.scr.evaluate import summarize

    b = summarize([x[0] for x in before], [x[1] for x in before])
    a = summarize([x[0] for x in after], [x[1] for x in after])
    worse = [a_[0] - b_[0] for a_, b_ in zip(after, before) if np.isfinite(a_[0]) and np.isfinite(b_[0])]
    return {"queries": len(before), "accepted": int(sum(accepted)),
            "median_cm_before": b["median_translation_cm"], "median_cm_after": a["median_translation_cm"],
            "median_deg_before": b["median_rotation_deg"], "median_deg_after": a["median_rotation_deg"],
            "recall_5cm_5deg_before": b["recall_5cm_5deg"], "recall_5cm_5deg_after": a["recall_5cm_5deg"],
            "worse_by_more_than_1cm": int(sum(d > 1.0 for d in worse)),
            "worst_change_cm": float(max(worse)) if worse else None,
            "mean_seconds": float(np.mean(seconds)) if seconds else None,
            "max_seconds": float(np.max(seconds)) if seconds else None}


def _print(rows, summary) -> None:
    print(f"{'query':<28} {'SCR cm':>8} {'deg':>6} {'refined cm':>10} {'deg':>6} {'inliers':>7} {'s':>6}  reason")
    for r in rows:
        print(f"{r['name']:<28} {r['cm_before']:>8.2f} {r['deg_before']:>6.2f} {r['cm_after']:>10.2f} "
              f"{r['deg_after']:>6.2f} {r['inliers']:>7} {r['seconds']:>6.2f}  {r['reason']}")
    print(json.dumps(summary, indent=1))


def from_csv(ws_root: Path) -> tuple[list, dict]:
    path = ws_root / "eval" / "poses.csv"
    with open(path, newline="") as f:
        data = list(csv.DictReader(f))
    if not data or "translation_cm_before" not in data[0]:
        raise SystemExit(f"{path} has no refinement columns: run the evaluate stage with evaluate.refine = render, "
                         "or leave out --from-csv")
    rows = [{"name": d["name"], "cm_before": float(d["translation_cm_before"]),
             "deg_before": float(d["rotation_deg_before"]), "cm_after": float(d["translation_cm"]),
             "deg_after": float(d["rotation_deg"]), "inliers": int(d["refine_inliers"]),
             "seconds": float(d["refine_seconds"]), "reason": d["refine_reason"],
             "accepted": d["refine_accepted"] == "1"} for d in data]
    return rows, _summary([(r["cm_before"], r["deg_before"]) for r in rows],
                          [(r["cm_after"], r["deg_after"]) for r in rows],
                          [r["seconds"] for r in rows], [r["accepted"] for r in rows])


def rerun(ws_root: Path, overrides: list[str], limit: int | None, threads: int,
          head_path: Path | None = None) -> tuple[list, dict, dict]:
    import torch

    from pipeline.core.config import build_config
    from pipeline.io.datasets import load_rgb
    from pipeline.workspace.workspace import Workspace
    from pipeline.scr.encoder import load_encoder
    from pipeline.scr.evaluate import pose_error
    from pipeline.scr.head import load_head
    from pipeline.scr.localize import localize
    from pipeline.scr.train import SCRConfig
    from pipeline.stages.base import load_capture
    from pipeline.stages.evaluate import pose_refiner
    from pipeline.stages.train import scr_config

    ws = Workspace(ws_root, create=False)
    saved = json.loads((ws.root / "config.json").read_text())
    cfg = build_config(base=saved, overrides=["evaluate.refine=render", *overrides])
    torch.set_num_threads(max(1, threads))
    capture = load_capture(ws)
    sc = SCRConfig.from_dict(scr_config(cfg, capture))
    head = load_head(head_path or ws.scr_dir / "head.pt")
    encoder = load_encoder(sc.encoder, sc.encoder_weights)
    t0 = time.perf_counter()
    refine = pose_refiner(ws, cfg, capture, sc)
    setup_s = time.perf_counter() - t0
    queries = capture.views_of_kind("query")[:limit]
    rows = []
    for q in queries:
        est = localize(head, encoder, [q], image_root=capture.image_dir, image_height=sc.buffer.image_height,
                       solver=cfg["evaluate"]["ransac"], autocast=sc.autocast)[0]
        rgb = load_rgb(capture.image_path(q), q.camera, q.camera_id)
        (R, t), meta = refine(q, rgb, est)
        before = pose_error(est.R, est.t, q.R, q.t) if est.ok else (float("inf"), float("inf"))
        after = pose_error(R, t, q.R, q.t) if est.ok else before
        rows.append({"name": q.name, "cm_before": before[0], "deg_before": before[1], "cm_after": after[0],
                     "deg_after": after[1], "inliers": meta.inliers, "seconds": meta.seconds, "reason": meta.reason,
                     "accepted": meta.accepted, "scr_seconds": est.seconds, "passes": meta.passes,
                     "tries": [{k: v for k, v in tr.items() if k not in ("R", "t")} for tr in meta.tries]})
        shifts = ", ".join(f"shift {tr.get('shift_m', float('nan')):.3f} m / {tr.get('shift_deg', float('nan')):.2f} deg at "
                           f"depth {tr.get('median_depth', float('nan')):.2f}" for tr in meta.tries)
        print(f"  {q.name}: {before[0]:.2f} -> {after[0]:.2f} cm, {meta.seconds:.2f} s ({meta.reason}; {shifts})", flush=True)
    settings = {k: v for k, v in cfg["evaluate"].items()}
    summary = _summary([(r["cm_before"], r["deg_before"]) for r in rows],
                       [(r["cm_after"], r["deg_after"]) for r in rows],
                       [r["seconds"] for r in rows], [r["accepted"] for r in rows])
    summary["setup_seconds"] = setup_s  # model, matcher and photo loaders, once per run
    return rows, summary, settings


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-w", "--workspace", required=True, type=Path)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a config override, e.g. evaluate.refine_passes=2 (repeatable)")
    ap.add_argument("--limit", type=int, default=None, help="only the first N queries")
    ap.add_argument("--head", type=Path, default=None,
                    help="another trained head of this workspace's capture (an ablation run's "
                         "ablation/<mode>_s<seed>/scr/head.pt; default: scr/head.pt)")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    ap.add_argument("--from-csv", action="store_true", help="print eval/poses.csv of a refined evaluation only")
    ap.add_argument("--out", type=Path, help="write rows, summary and settings as JSON")
    ap.add_argument("--ablation-mode", default=None, help="refine ablation/<mode>_s<seed>/scr/head.pt for --seeds")
    ap.add_argument("--seeds", default="0,1,2,3,4")
    a = ap.parse_args(argv)
    if a.ablation_mode:
        return ablation(a)
    if a.from_csv:
        rows, summary = from_csv(a.workspace)
        settings = None
    else:
        rows, summary, settings = rerun(a.workspace, a.set, a.limit, a.threads, a.head)
    _print(rows, summary)
    if a.out:
        a.out.write_text(json.dumps({"workspace": str(a.workspace), "head": str(a.head or ""), "settings": settings,
                                     "summary": summary,
                                     "rows": rows}, indent=1, default=float))
        print(f"wrote {a.out}")
    return 0


def _eval_of(summary: dict, which: str) -> dict:
    return {"median_translation_cm": summary[f"median_cm_{which}"], "median_rotation_deg": summary[f"median_deg_{which}"],
            "recall_5cm_5deg": summary[f"recall_5cm_5deg_{which}"]}


def ablation(a) -> int:
    """Each seed's head refined; the runs, table and paired differences in the ablation layout."""
    from pipeline.core.atomic import write_json_atomic
    from pipeline.runner.ablation import paired_differences, summarise
    from pipeline.runner.benchmark import machine_description
    from pipeline.scr.precision import precision_name

    mode, runs, settings = a.ablation_mode, {}, None
    for seed in [int(x) for x in a.seeds.split(",") if x.strip()]:
        sub = a.workspace / "ablation" / f"{mode}_s{seed}"
        head = sub / "scr" / "head.pt"
        saved = json.loads((a.workspace / "config.json").read_text()).get("scr", {})
        if not head.is_file() and saved.get("mode") == mode and int(saved.get("seed", 0)) == seed:
            sub, head = a.workspace, a.workspace / "scr" / "head.pt"  # the workspace's own run is this one
        if not head.is_file():
            raise SystemExit(f"{head}: no trained head (run the ablation with --modes {mode} --seeds {seed} first)")
        print(f"{mode} seed {seed}: {head}", flush=True)
        rows, summary, settings = rerun(a.workspace, a.set, a.limit, a.threads, head)
        _print(rows, summary)
        train = {}
        stored = sub / "eval" / "summary.json"
        if stored.is_file():  # the ablation's own evaluation: the SCR pose rerun here should match it
            train["stored_median_cm"] = json.loads(stored.read_text()).get("median_translation_cm")
        runs[f"{mode}_s{seed}"] = {"mode": mode, "seed": seed, "eval": _eval_of(summary, "before"), "train": train}
        runs[f"{mode}_refine_s{seed}"] = {"mode": f"{mode}_refine", "seed": seed, "eval": _eval_of(summary, "after"),
                                          "train": {}, "refine": summary, "rows": rows}
    out = {"what": f"test-time pose refinement of the {mode} heads of {a.workspace}, paired by seed",
           "cpu": machine_description().get("cpu", "unknown"), "precision": precision_name("cpu", None), "threads": a.threads,
           "settings": settings, "table": summarise(runs),
           "paired": paired_differences(runs, reference=f"{mode}_refine"), "runs": runs}
    print(json.dumps({"table": out["table"], "paired": out["paired"]}, indent=1, default=float))
    if a.out:
        write_json_atomic(a.out, json.loads(json.dumps(out, default=float)))
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
