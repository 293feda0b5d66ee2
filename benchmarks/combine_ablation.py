"""Combine the runs of two ablation JSON files (the ablation command's own ``ablation.json``) into
one, with the table and the paired differences recomputed as the ablation computes them.

For runs that are the same computation in two workspaces: a ``base`` run's key names only the
capture and its settings, so the base runs of a workspace with the same capture and SCR settings
are the runs another workspace's ablation would compute (check a seed or two to the digit first).
Every run keeps a ``from`` field naming its file.

    .venv/bin/python benchmarks/combine_ablation.py OUT.json A.json:base B.json:poi [...]
        [--reference MODE] [--before]

``B.json:poi=poi_majority`` takes B's poi runs under another mode name (two variants of a mode from
two workspaces). ``--reference``: the mode the paired differences are taken against (default poi).
``--before``: table and paired differences of the SCR poses (the evaluate stage's figures before
test-time refinement; each run's refined figures stay under ``eval_refined``), which is what a
comparison of SCR modes reads when refinement is on.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pipeline.core.atomic import write_json_atomic  # noqa: E402
from pipeline.runner.ablation import paired_differences, summarise  # noqa: E402


def _scr_pose_figures(run: dict) -> dict:
    """The run with the SCR poses' figures as its ``eval`` (the refined ones under ``eval_refined``)."""
    e = run["eval"]
    if "median_translation_cm_before" not in e or "eval_refined" in run:  # no refinement, or a combined file's run
        return run
    before = {k[: -len("_before")]: v for k, v in e.items() if k.endswith("_before")}
    return {**run, "eval": {**e, **before}, "eval_refined": e}


def combine(parts, reference: str = "poi", before: bool = False) -> dict:
    runs = {}
    for path, modes in parts:
        data = json.loads(Path(path).read_text())
        for name, run in data["runs"].items():
            if run["mode"] in modes:
                mode = modes[run["mode"]]
                name = name.replace(run["mode"], mode, 1)
                if name in runs:
                    raise SystemExit(f"{path}: run {name} is in two of the files")
                # a combined file's run keeps where it came from before
                run = {**run, "mode": mode, "from": f"{path} ({run['from']})" if "from" in run else str(path)}
                runs[name] = _scr_pose_figures(run) if before else run
    return {"runs": dict(sorted(runs.items())), "table": summarise(runs),
            "paired": paired_differences(runs, reference), "figures": "SCR poses" if before else "final poses"}


def main(argv) -> int:
    if len(argv) < 2:
        print(__doc__)
        return 2
    before = "--before" in argv
    argv = [a for a in argv if a != "--before"]
    reference = "poi"
    if "--reference" in argv:
        i = argv.index("--reference")
        reference = argv[i + 1]
        del argv[i:i + 2]
    parts = []
    for arg in argv[1:]:
        path, _, modes = arg.rpartition(":")
        if not path or not Path(path).is_file():
            raise SystemExit(f"{arg}: expected FILE.json:mode[=label][,mode...] with an existing file")
        parts.append((path, dict((m.split("=", 1) + [m])[:2] for m in modes.split(","))))
    out = combine(parts, reference, before)
    write_json_atomic(Path(argv[0]), out)
    print(json.dumps({"table": out["table"], "paired": out["paired"]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
