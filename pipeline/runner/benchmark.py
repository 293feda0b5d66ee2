"""``run.py bench``: each stage's time and peak memory, plus the accuracy table, as one JSON file.

Runs the demo scene (and, with ``--sevenscenes``, a 7-Scenes folder such as redkitchen) in fresh
workspaces. Peak memory: the job process's own peak RSS for background stages, this process's
for in-process ones (capture, report).
"""
from __future__ import annotations

import json
import os
import platform
import shutil
import time
from pathlib import Path

from ..core.atomic import write_json_atomic
from ..core.config import build_config, deep_merge
from ..stages import run_pipeline
from ..workspace.workspace import Workspace


def machine_description() -> dict:
    info = {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count()}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
        mem = Path("/proc/meminfo").read_text().splitlines()[0].split()[1]
        info["memory_gib"] = round(int(mem) / 2**20, 1)
    except OSError:
        pass
    try:
        import torch

        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
        info["cuda"] = torch.cuda.is_available()
    except ImportError:
        pass
    return info


def bench_scene(name: str, ws_root: Path, cfg: dict) -> dict:
    if ws_root.exists():
        shutil.rmtree(ws_root)
    t0 = time.perf_counter()
    run_pipeline(ws_root, cfg)
    total = time.perf_counter() - t0
    ws = Workspace(ws_root)
    stages = {}
    for stage, e in ws.read_manifest()["stages"].items():
        summary = e.get("summary", {})
        stages[stage] = {"seconds": e.get("seconds"),
                         "peak_rss_mb": summary.get("job_peak_rss_mb", e.get("peak_rss_mb", {}).get("self"))}
    summary = json.loads((ws.eval_dir / "summary.json").read_text()) if (ws.eval_dir / "summary.json").is_file() else {}
    return {"scene": name, "total_seconds": round(total, 1), "stages": stages, "accuracy": summary}


def run_benchmark(args) -> int:
    from .presets import DEMO, SMALL_DEMO

    root = Path(args.workspace_root)
    base = SMALL_DEMO if args.small else {}
    results = {"machine": machine_description(), "small": bool(args.small), "scenes": []}
    demo_cfg = build_config(None, args.overrides, deep_merge(DEMO, base))  # exactly what `demo` runs
    results["scenes"].append(bench_scene("demo", root / "demo", demo_cfg))
    if args.sevenscenes:
        cfg = build_config(getattr(args, "config", None), args.overrides,
                           deep_merge(base, {"scene": {"source": "7scenes", "path": args.sevenscenes}}))
        results["scenes"].append(bench_scene(Path(args.sevenscenes).name, root / Path(args.sevenscenes).name, cfg))
    write_json_atomic(args.out, results)
    for s in results["scenes"]:
        print(f"{s['scene']}: {s['total_seconds']} s")
        for stage, e in s["stages"].items():
            print(f"  {stage:10s} {e['seconds'] or 0:8.1f} s  peak {e['peak_rss_mb']} MiB")
        acc = s["accuracy"]
        if acc:
            print(f"  median {acc.get('median_translation_cm')} cm / {acc.get('median_rotation_deg')} deg")
    print(f"wrote {args.out}")
    return 0
