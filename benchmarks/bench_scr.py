"""Mapping-only ("base") SCR on 7-Scenes redkitchen: mapping time and localisation accuracy.

    .venv/bin/python benchmarks/bench_scr.py [--every 2] [--queries 50] [--iterations 2000] ...

Mapping frames: every ``--every``-th of the 300 shared frames; queries: frames not mapped (up to
``--queries`` of them, evenly spread). Prints figures; asserts nothing. Results (CSV, JSON, PNG)
go to ``--out``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from pipeline.io.datasets import load_7scenes, split_every  # noqa: E402
from pipeline.scr.encoder import load_encoder  # noqa: E402
from pipeline.scr.evaluate import evaluate  # noqa: E402
from pipeline.scr.localize import localize  # noqa: E402
from pipeline.scr.train import SCRConfig, train_scr  # noqa: E402


def time_heads(threads: int, batch: int = 5120, steps: int = 10) -> None:
    """Training-step time of head sizes (forward + backward + AdamW) in bf16 autocast and fp32."""
    from pipeline.scr.head import SCRHead
    from pipeline.scr.loss import ace_loss

    torch.set_num_threads(threads)
    x = torch.randn(batch, 64)
    pix = torch.rand(batch, 2) * 400
    K = torch.tensor([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]]).expand(batch, 3, 3)
    R, t = torch.eye(3).expand(batch, 3, 3), torch.zeros(batch, 3)
    for width in (128, 256, 512):
        for blocks in (1, 2):
            row = []
            for amp in (True, False):
                head = SCRHead(64, width, blocks, (0.0, 0.0, 1.0))
                opt = torch.optim.AdamW(head.parameters(), 1e-3)
                for i in range(steps + 2):
                    if i == 2:
                        t0 = time.perf_counter()
                    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
                        c = head(x)
                    loss, _, _ = ace_loss(c.float(), pix, K, R, t, 10.0)
                    opt.zero_grad()
                    loss.backward()
                    opt.step()
                row.append((time.perf_counter() - t0) / steps * 1000)
            print(f"head width {width:4d} blocks {blocks}: {row[0]:6.1f} ms bf16, {row[1]:6.1f} ms fp32 "
                  f"per step of {batch}", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "redkitchen"))
    ap.add_argument("--every", type=int, default=2)
    ap.add_argument("--queries", type=int, default=50)
    ap.add_argument("--iterations", type=int, default=2000)
    ap.add_argument("--batch", type=int, default=5120)
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--blocks", type=int, default=1)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--passes", type=int, default=1)
    ap.add_argument("--aug-scale", type=float, default=1.5)
    ap.add_argument("--aug-rotation", type=float, default=15.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--solver", default="both")
    ap.add_argument("--out", default="/tmp/bench_scr")
    ap.add_argument("--time-heads", action="store_true", help="only time head sizes and exit")
    a = ap.parse_args(argv)
    if a.time_heads:
        time_heads(a.threads)
        print(f"machine load: {open('/proc/loadavg').read().split()[:3]}")
        return
    torch.set_num_threads(a.threads)
    cap = load_7scenes(a.data)
    mapping, rest = split_every(cap.views, a.every)
    step = max(1, len(rest) // a.queries)
    queries = rest[::step][: a.queries]
    cfg = SCRConfig.from_dict(dict(mode="base", iterations=a.iterations, batch_size=a.batch, head_width=a.width,
                                   head_blocks=a.blocks, threads=a.threads, report_every=max(1, a.iterations // 10),
                                   buffer=dict(image_height=a.height, passes=a.passes, aug_scale=a.aug_scale,
                                               aug_rotation_deg=a.aug_rotation)))

    class Rep:
        workdir = None

        def progress(self, step, total, **m):
            print(f"  it {step}/{total} loss {m['loss']:.3f} median px {m['median_error_px']:.1f} "
                  f"inliers {m['inlier_fraction']:.2f} t={time.time() - t0:.0f}s", flush=True)

        def log(self, msg):
            print(" ", msg, flush=True)

        def should_stop(self):
            return False

    print(f"mapping {len(mapping)} frames, {len(queries)} queries, config {json.dumps(cfg.to_dict())}")
    t0 = time.time()
    result = train_scr(cfg, mapping, reporter=Rep(), image_root=cap.image_dir)
    t_map = time.time() - t0
    print(f"mapping time {t_map:.1f} s (buffer {result.buffer_size} features)")
    enc = load_encoder()
    gt = {v.name: v for v in queries}
    solvers = ("cv2", "poselib") if a.solver == "both" else (a.solver,)
    for s in solvers:
        t1 = time.time()
        est = localize(result.head, enc, queries, image_root=cap.image_dir, image_height=a.height, solver=s)
        summary = evaluate(est, gt, Path(a.out) / s, title=f"redkitchen base ({s})")
        print(f"[{s}] localisation {(time.time() - t1) / len(queries) * 1000:.0f} ms/query:",
              json.dumps({k: round(v, 4) for k, v in summary.items()}), flush=True)
    print(f"machine load: {open('/proc/loadavg').read().split()[:3]} on {torch.get_num_threads()} threads")


if __name__ == "__main__":
    main()
