"""Combine the runs of two ablation JSON files (the ablation command's own ``ablation.json``) into
one, with the table and the paired differences recomputed as the ablation computes them.

For runs that are the same computation in two workspaces: a ``base`` run's key names only the
capture and its settings, so the base runs of a workspace with the same capture and SCR settings
are the runs another workspace's ablation would compute (check a seed or two to the digit first).
Every run keeps a ``from`` field naming its file.

    .venv/bin/python benchmarks/combine_ablation.py OUT.json A.json:base B.json:poi [...]
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pipeline.core.atomic import write_json_atomic  # noqa: E402
from pipeline.runner.ablation import paired_differences, summarise  # noqa: E402


def combine(parts) -> dict:
    runs = {}
    for path, modes in parts:
        data = json.loads(Path(path).read_text())
        for name, run in data["runs"].items():
            if run["mode"] in modes:
                if name in runs:
                    raise SystemExit(f"{path}: run {name} is in two of the files")
                runs[name] = {**run, "from": str(path)}
    return {"runs": dict(sorted(runs.items())), "table": summarise(runs), "paired": paired_differences(runs)}


def main(argv) -> int:
    if len(argv) < 2:
        print(__doc__)
        return 2
    parts = []
    for arg in argv[1:]:
        path, _, modes = arg.rpartition(":")
        if not path or not Path(path).is_file():
            raise SystemExit(f"{arg}: expected FILE.json:mode[,mode...] with an existing file")
        parts.append((path, set(modes.split(","))))
    out = combine(parts)
    write_json_atomic(Path(argv[0]), out)
    print(json.dumps({"table": out["table"], "paired": out["paired"]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
