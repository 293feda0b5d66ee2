"""Wall time of ``run.py ablation`` with the local engine against ``--engine ray`` on a two-node
Ray cluster on this machine (loopback addresses, ``--cpus-per-node`` CPUs each, started and
stopped here: ``tests/ray_cluster.py``), and whether both give the same table.

The upstream stages (capture, 3DGS, novel cameras, renders) run once, in the local workspace
(timed apart); the Ray workspace is a copy of them (3DGS training is not bitwise reproducible under
load: docs/results.md), so both engines run the same mode x seed runs on the same views. Prints the figures
and writes them, with both ablation.json tables, to ``--out``. Figures, never assertions::

    .venv/bin/python benchmarks/bench_ray.py -c benchmarks/redkitchen.toml \\
        --set scene.path=../shared/data/redkitchen --set scr.iterations=600 --set gaussians.iterations=300 \\
        --set scr.threads=1 --modes base,poi --seeds 0,1,2 --out benchmarks/results/ray_ablation.json
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RUN = ROOT / "pipeline" / "run.py"
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))
from pipeline.runner.ablation import comparable  # noqa: E402


def timed(cmd: list[str], env: dict, log: Path) -> float:
    t0 = time.perf_counter()
    with open(log, "w") as f:
        proc = subprocess.run(cmd, cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}); see {log}")
    return seconds


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", "-c", default=str(ROOT / "benchmarks" / "redkitchen.toml"))
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--modes", default="base,poi")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--cpus-per-node", type=int, default=1)
    ap.add_argument("--workdir", default=str(ROOT / "bench_workspaces" / "ray"))
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "ray_ablation.json"))
    args = ap.parse_args()
    from ray_cluster import HEAD_IP, NODE2_IP, LocalCluster

    work = Path(args.workdir).resolve()
    local_ws, ray_ws = work / "local", work / "ray"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    sets = [a for s in args.overrides for a in ("--set", s)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    py = sys.executable
    # the upstream stages once, in the local workspace (`ablation --modes base --seeds` would also
    # train; `all` up to render through the single-stage commands is the same pipeline)
    upstream = 0.0
    for stage in ("capture", "gaussians", "sample", "render"):
        extra = ["--config", args.config] if stage == "capture" else []
        upstream += timed([py, str(RUN), stage, "-w", str(local_ws), *extra, *sets], env, work / f"{stage}.log")
    manifest = json.loads((local_ws / "manifest.json").read_text())["stages"]
    stage_s = {s: manifest[s]["seconds"] for s in ("capture", "gaussians", "sample", "render")}
    shutil.copytree(local_ws, ray_ws, symlinks=True, ignore=shutil.ignore_patterns("jobs"))  # mtimes kept
    ablation = ["ablation", "--modes", args.modes, "--seeds", args.seeds, *sets]
    local_s = timed([py, str(RUN), *ablation, "-w", str(local_ws)], env, work / "ablation_local.log")
    cluster = LocalCluster()
    try:
        cluster.start("head", HEAD_IP, head=True, cpus=args.cpus_per_node)
        cluster.start("node2", NODE2_IP, cpus=args.cpus_per_node)
        ray_s = timed([py, str(RUN), *ablation, "-w", str(ray_ws), "--engine", "ray", "--address", cluster.address],
                      cluster.env, work / "ablation_ray.log")
    finally:
        cluster.stop_all(also_mentioning=str(work))
    a = json.loads((local_ws / "ablation" / "ablation.json").read_text())
    b = json.loads((ray_ws / "ablation" / "ablation.json").read_text())
    summary = json.loads((ray_ws / "ablation" / "ray" / "summary.json").read_text())
    result = {
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "load_average_at_end": os.getloadavg()},
        "settings": {"config": args.config, "set": args.overrides, "modes": args.modes, "seeds": args.seeds,
                     "cluster": f"2 nodes x {args.cpus_per_node} CPU on loopback addresses"},
        "upstream_s": round(upstream, 1), "upstream_stage_s": stage_s,
        "local_ablation_s": round(local_s, 1), "ray_ablation_s": round(ray_s, 1),
        "identical_table": comparable(a) == comparable(b),
        "local": a, "ray": b, "ray_summary": summary,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"upstream stages once: {upstream:.0f} s ({', '.join(f'{k} {v:.0f} s' for k, v in stage_s.items())})")
    print(f"ablation runs ({args.modes} x seeds {args.seeds}): local engine {local_s:.0f} s, "
          f"ray engine (2 nodes x {args.cpus_per_node} CPU) {ray_s:.0f} s, speed-up {local_s / ray_s:.2f}x")
    print(f"identical table (all figures but timings): {result['identical_table']}")
    print((ray_ws / "ablation" / "ablation.md").read_text())
    for node, names in summary["nodes"].items():
        print(f"  {node}: {', '.join(names)}")
    print(f"raw: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
