"""How novel pixels' reprojection errors compare with mapping pixels' during SCR training.

Trains the workspace's SCR head in ``poa`` mode (every novel pixel trains, none is filtered) and
prints, every ``--every`` iterations, percentiles of the batch errors of mapping and of novel
entries, and the share of each under tau_r. This is the measurement behind the PoI gate's
settings (tau_r, when the gate opens): a gate that opens while mapping pixels themselves often
exceed tau_r rejects good novel pixels with the bad. Figures only, never assertions::

    .venv/bin/python benchmarks/bench_poi_errors.py -w rk_sparse --iterations 2000
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.stages import base as stage_base, train as train_stage  # noqa: E402
from pipeline.scr.train import train_scr  # noqa: E402
from pipeline.workspace.workspace import Workspace  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workspace", "-w", required=True, help="a workspace whose render stage has run")
    ap.add_argument("--iterations", type=int, default=2000)
    ap.add_argument("--every", type=int, default=200)
    ap.add_argument("--tau-r", type=float, default=10.0)
    ap.add_argument("--json", default=None, help="also write the rows to this file")
    a = ap.parse_args(argv)
    ws = Workspace(a.workspace)
    cfg = json.loads((ws.root / "config.json").read_text())
    capture = stage_base.load_capture(ws)
    sc = train_stage.scr_config(cfg, capture)
    sc.update(mode="poa", iterations=a.iterations)
    novel = train_stage.novel_view_images(ws, True)
    rows = []

    def observe(it, errors, valid, is_novel):
        if (it + 1) % a.every and it + 1 != a.iterations:
            return
        e = np.where(valid.numpy(), errors.numpy(), np.inf)
        row = {"iteration": it + 1}
        for name, sel in (("mapping", ~is_novel.numpy()), ("novel", is_novel.numpy())):
            x = e[sel]
            if len(x):
                row[name] = {f"p{p}": float(np.percentile(x, p)) for p in (25, 50, 75, 90)}
                row[name]["below_tau_r"] = float(np.mean(x < a.tau_r))
        rows.append(row)
        fmt = lambda d: " ".join(f"{d[k]:7.1f}" for k in ("p25", "p50", "p75", "p90")) + f"  {100 * d['below_tau_r']:5.1f} %"  # noqa: E731
        print(f"{row['iteration']:6d} | mapping {fmt(row['mapping'])} | novel {fmt(row['novel'])}", flush=True)

    print(f"# {ws.root}: poa, {a.iterations} iterations, errors in working-resolution px; "
          f"columns p25 p50 p75 p90 and the share under tau_r = {a.tau_r:g} px")
    train_scr(sc, capture.views_of_kind("mapping"), novel, workdir=None, image_root=capture.image_dir, observer=observe)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
