#!/usr/bin/env bash
# Benchmark of what a new user runs first: `bash scripts/demo.sh` on a fresh clone, set-up included
# (the goal: under 12 minutes on 2 cores). Not a test: it prints figures.
# Usage: bash benchmarks/bench_demo.sh [commit, default HEAD] [folder for the clone, default a temp dir]
# Prints the wall time of the whole command, of the set-up alone, each stage's time (from the
# workspace's manifest) and the report's table. Run it on an idle machine and say which.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
commit=${1:-HEAD}
dest=${2:-$(mktemp -d)/poi}
git clone -q "$repo" "$dest"
git -C "$dest" checkout -q "$(git -C "$repo" rev-parse "$commit")"
cd "$dest"
echo "fresh clone of $(git rev-parse --short HEAD) in $dest; $(nproc) cores; load $(cut -d' ' -f1-3 /proc/loadavg)"
# the set-up alone first (demo.sh runs it again: a check of a second or two), then the demo
start=$(date +%s.%N)
bash scripts/setup_env.sh > setup.log 2>&1 || { tail -30 setup.log; exit 1; }
setup_end=$(date +%s.%N)
bash scripts/demo.sh poi_demo > demo.log 2>&1 || { tail -30 demo.log; exit 1; }
end=$(date +%s.%N)
python3 - "$start" "$setup_end" "$end" <<'EOF'
import json, sys
from pathlib import Path
start, setup_end, end = (float(a) for a in sys.argv[1:4])
print(f"bash scripts/demo.sh, set-up included: {end - start:.0f} s ({(end - start) / 60:.1f} min); "
      f"set-up {setup_end - start:.0f} s")
spans = []  # (started, finished) of every stage: the compared modes' SCR runs beside poi's overlap it
main = json.loads(Path("poi_demo/manifest.json").read_text())["stages"]
for manifest in [Path("poi_demo/manifest.json")] + sorted(Path("poi_demo/compare").glob("*/manifest.json")):
    label = "" if manifest.parent.name == "poi_demo" else f"{manifest.parent.name}: "
    stages = json.loads(manifest.read_text())["stages"]
    for name, entry in stages.items():
        shared = label and main.get(name, {}).get("started") == entry.get("started")  # the upstream a compare run reuses
        if isinstance(entry, dict) and entry.get("seconds") is not None and not shared:
            if entry.get("started") is not None and entry.get("finished") is not None:
                spans.append((float(entry["started"]), float(entry["finished"])))
            print(f"  {label + name:16s} {float(entry['seconds']):7.1f} s")
busy, reach = 0.0, float("-inf")  # wall time covered by at least one stage (the union of the spans)
for a, b in sorted(spans):
    busy += max(0.0, b - max(a, reach))
    reach = max(reach, b)
if busy:
    print(f"  stages (wall time, side-by-side runs counted once): {busy:.0f} s; "
          f"set-up and start-up: {end - start - busy:.0f} s")
report = Path("poi_demo/report/report.md").read_text().splitlines()
print("\n".join(line for line in report if line.startswith("|"))[:2000])
EOF
grep "done in" demo.log || true
