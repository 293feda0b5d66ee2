"""Benchmark of SCR's two hot paths in float32 and in bfloat16 autocast on this CPU: XFeat on one
640x480 image and one training step of the head (5120 pixels, width 256), and which precision
``scr.autocast`` unset picks here (pipeline/scr/precision.py), and how near the head's step comes
to this CPU's own matrix-multiply peak (a float32 5120 x 512 x 512 product): a step at the peak
cannot get faster without fewer FLOPs (smaller batch or head, fewer iterations) or a CPU with
native bfloat16.

Run: ``.venv/bin/python benchmarks/bench_precision.py [--threads 1] [--repeats 3]``. Prints seconds
per call; say which CPU (it prints /proc/cpuinfo's model name and torch's CPU capability).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    import numpy as np
    import torch

    from pipeline.scr.encoder import encode, load_encoder
    from pipeline.scr.head import SCRHead
    from pipeline.scr.precision import amp_dtype, cpu_has_native_bf16

    torch.set_num_threads(args.threads)
    model = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("model name")), "?") if Path("/proc/cpuinfo").is_file() else "?"
    print(f"CPU: {model}; torch {torch.__version__}, capability {torch.backends.cpu.get_cpu_capability()}, "
          f"native bfloat16: {cpu_has_native_bf16()}; {args.threads} thread(s)")
    print(f"scr.autocast unset uses: {amp_dtype('cpu', None) or 'float32'}")
    enc = load_encoder("xfeat")
    gray = np.random.default_rng(0).random((480, 640), dtype=np.float32)
    head = SCRHead(64, 256, 1, torch.zeros(3))
    opt = torch.optim.AdamW(head.parameters(), 1e-4)
    x = torch.randn(5120, 64)
    a, b = torch.randn(5120, 512), torch.randn(512, 512)
    for _ in range(3):
        a @ b
    t = time.perf_counter()
    for _ in range(20 * args.repeats):
        a @ b
    peak = 2 * 5120 * 512 * 512 / ((time.perf_counter() - t) / (20 * args.repeats)) / 1e9
    step_flop = 6 * sum(p.numel() for p in head.parameters()) * len(x)  # forward + backward, 2 FLOP a MAC
    print(f"float32 matmul 5120x512x512: {peak:.0f} GFLOPS; a head step is {step_flop / 1e9:.1f} GFLOP")
    for label, ac in (("float32", False), ("bfloat16", True)):
        encode(enc, gray, autocast=ac)
        t = time.perf_counter()
        for _ in range(args.repeats):
            encode(enc, gray, autocast=ac)
        t_enc = (time.perf_counter() - t) / args.repeats
        for i in range(args.repeats + 1):  # the first step (allocations) is not timed
            if i == 1:
                t = time.perf_counter()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=ac):
                y = head(x)
            loss = y.float().abs().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        t_step = (time.perf_counter() - t) / args.repeats
        print(f"  {label:9s} XFeat 640x480: {t_enc:.3f} s   head step (5120 px): {t_step:.3f} s "
              f"({step_flop / t_step / 1e9:.0f} GFLOPS, {step_flop / t_step / 1e9 / peak:.0%} of the float32 matmul peak)")


if __name__ == "__main__":
    main()
