"""The paper's ablation on one workspace: SCR modes x seeds on the same capture and novel views.

base (mapping only), poa (all novel pixels), por (random novel pixels, as many as PoI keeps for the
same seed), poi (the filter). Each run trains and evaluates in ``ablation/<mode>_s<seed>/`` and the
table (mean and spread over seeds) goes to ``ablation/ablation.md`` and ``ablation.json``, with every
stored run that is current for the same settings (an ablation of more seeds adds to the table).
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from ..core.atomic import write_json_atomic
from ..core.config import deep_merge, with_threads
from ..core.errors import StageError
from ..stages import evaluate as evaluate_stage
from ..scr.base_fork import BaseFork, forks_to_base
from ..stages import run_pipeline
from ..stages import train as train_stage
from ..stages.base import StageContext
from ..workspace.workspace import Workspace, fingerprint
from .engine import LocalEngine, ProgressFile, Task, task_resources


class _PrintReporter:
    def __init__(self, workdir, label):
        self.workdir = Path(workdir)
        self.label = label
        self._last = 0
        self.status = ProgressFile(self.workdir)  # stage, iteration, ETA for a monitor (--engine ray)

    def progress(self, step, total, **metrics):
        self.status.update(step, total)
        if total and (step == total or step - self._last >= max(1, total // 10)):
            self._last = step
            extra = " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in metrics.items())
            print(f"  [{self.label}] {step}/{total} {extra}", flush=True)

    def log(self, message):
        print(f"  [{self.label}] {message}", flush=True)

    def should_stop(self):
        return False


def _sub_workspace(ws: Workspace, name: str) -> Workspace:
    sub = Workspace(ws.root / "ablation" / name)
    for folder in ("capture", "gaussians", "novel"):
        link = sub.root / folder
        if not link.exists():
            os.symlink(ws.root / folder, link)
    return sub


MODES = ("base", "poa", "por", "poi", "poi_3dgs")


UPSTREAM = "upstream"


def run_ablation(workspace, cfg: dict, modes=MODES, seeds=(0, 1, 2), engine=None, threads: int | None = None) -> dict:
    """Run the modes for each seed (the upstream stages run first when needed, once). ``poi_3dgs``
    (PoI on the raw Gaussian renders) runs only when the novel views were refined. ``engine``:
    where the runs execute (default: here, one after another; :mod:`.engine`). ``threads``: torch
    threads of each run instead of ``scr.threads``, a share of the machine (two ablations side by
    side with one thread each): it is in no run key, so stored runs stay current whatever the share."""
    ws = Workspace(workspace)
    unknown = sorted(set(modes) - set(MODES))
    if unknown:
        raise StageError(f"ablation: unknown mode(s) {', '.join(unknown)}; modes: {', '.join(MODES)}")
    tasks = ablation_tasks(ws, cfg, modes, seeds, threads)
    done = (engine or LocalEngine()).run(tasks, root=ws.root / "ablation")
    results = {t.name: done[t.name] for t in tasks if t.name != UPSTREAM and done[t.name] is not None}
    earlier = stored_current_runs(ws, cfg, skip=results)
    if earlier:
        print(f"[ablation] the table also holds {len(earlier)} stored run(s) of these settings and views: "
              f"{', '.join(earlier)}", flush=True)
    results = {**results, **earlier}
    table = summarise(results)
    paired = paired_differences(results)
    write_json_atomic(ws.root / "ablation" / "ablation.json", {"runs": results, "table": table, "paired": paired})
    md = ablation_markdown(table, (cfg.get("render") or {}).get("refiner")) + paired_markdown(paired)
    (ws.root / "ablation" / "ablation.md").write_text(md)
    print(md)
    return table


def ablation_tasks(ws: Workspace, cfg: dict, modes, seeds, threads: int | None = None) -> list[Task]:
    """The upstream stages (capture, 3DGS, novel views, renders: once, shared), then per seed the
    runs in the order base, poi, por (it needs poi's kept count of the same seed: asked for alone, por
    brings poi with it), poa, poi_3dgs.
    With base and a poi run that holds the novel pixels until its gate, poi runs first and hands
    base its state at the gate (:class:`pipeline.scr.base_fork.BaseFork`): base waits for poi of its
    seed and trains only the part after the gate, with the figures of a base run from the start.
    ``threads``: see :func:`run_ablation` (a task then asks its engine for that many CPUs)."""
    fork = "poi" in modes and forks_to_base(_run_config(cfg, "poi", 0, None)["scr"], modes)
    if "por" in modes and "poi" not in modes:  # por keeps as many novel pixels as poi of its seed
        print("[ablation] por keeps as many random novel pixels as poi of the same seed keeps: poi runs too "
              "(a stored poi_s<seed> result for these settings is reused)", flush=True)
        modes = tuple(modes) + ("poi",)
    order = [m for m in (("poi", "base") if fork else ("base", "poi")) + ("por", "poa", "poi_3dgs") if m in modes]
    cpus, gpus = task_resources(with_threads(cfg, threads))
    tasks = [Task(UPSTREAM, run_upstream, (str(ws.root), cfg, threads), cpus=cpus, gpus=gpus, progress=str(ws.root))]
    for seed in seeds:
        for mode in order:
            after_poi = (mode == "por" and "poi" in order) or (mode == "base" and fork)  # kept count / fork
            needs = (UPSTREAM,) + ((f"poi_s{seed}",) if after_poi else ())
            cpus, gpus = task_resources(with_threads(_run_config(cfg, mode, seed, None), threads))
            args = (str(ws.root), cfg, mode, int(seed), threads, fork and mode == "poi")
            tasks.append(Task(f"{mode}_s{seed}", run_one, args, needs=needs,
                              cpus=cpus, gpus=gpus, progress=str(ws.root / "ablation" / f"{mode}_s{seed}")))
    return tasks


def run_upstream(workspace, cfg: dict, threads: int | None = None, needs=None) -> None:
    """Task: the stages every run reads (skipped where current)."""
    run_pipeline(workspace, cfg, ["capture", "gaussians", "sample", "render"], job_threads=threads)


def _run_config(cfg: dict, mode: str, seed: int, kept) -> dict:
    scr = {"mode": "poi" if mode == "poi_3dgs" else mode, "seed": int(seed), "export_layers": False}
    if mode == "poi_3dgs":
        scr["use_refined"] = False
    if mode == "por":
        scr["por_count"] = kept
    return deep_merge(cfg, {"scr": scr})


def run_one(workspace, cfg: dict, mode: str, seed: int, threads: int | None = None, fork_base: bool = False,
            needs=None) -> dict | None:
    """Task: one mode x seed run in ``ablation/<mode>_s<seed>/`` (train, evaluate), or its stored
    result when that is for the same settings and views; None for poi_3dgs on unrefined views.
    ``threads``: torch threads of this run (not in its key; see :func:`run_ablation`).
    ``fork_base``: a poi run hands ``base_s<seed>`` its state at the gate (:func:`ablation_tasks`)."""
    ws = Workspace(workspace)
    if mode == "poi_3dgs" and not refined_views(ws):  # refined renders exist: also PoI on the raw renders
        return None
    poi = (needs or {}).get(f"poi_s{seed}")
    kept = poi["train"].get("poi_kept") if poi else None  # por keeps as many random pixels as poi
    name = f"{mode}_s{seed}"
    sub = _sub_workspace(ws, name)
    run_cfg = _run_config(cfg, mode, seed, kept)
    done = sub.root / "result.json"
    key = run_key(ws, run_cfg)
    stored = json.loads(done.read_text()) if done.is_file() else None
    if stored is not None and stored.get("key") in (key, legacy_run_key(ws, run_cfg)):
        if stored["key"] != key:  # keyed by the older, stricter rule: still for these inputs
            stored["key"] = key
            write_json_atomic(done, stored)
        return stored
    if stored is not None:
        print(f"[ablation] {name}: stored result is for other settings or views, running again", flush=True)
    print(f"[ablation] {name}", flush=True)
    reporter = _PrintReporter(sub.root, name)
    # base_s<seed> resumes from the checkpoint this run leaves in its scr/ at the gate
    base = _sub_workspace(ws, f"base_s{seed}") if fork_base else None
    fork = BaseFork.into(base.root, base.scr_dir).spec() if fork_base else None
    ctx = StageContext(sub, with_threads(run_cfg, threads), log=reporter.log, reporter=reporter, scr_fork=fork)
    reporter.status.start("train")
    train = train_stage.job(ctx)
    reporter.status.start("evaluate")
    summary = evaluate_stage.job(ctx)
    result = {"mode": mode, "seed": seed, "key": key, "train": train, "eval": summary}
    write_json_atomic(done, result)
    reporter.status.finish()
    return result


def stored_current_runs(ws: Workspace, cfg: dict, skip=()) -> dict:
    """The results under ``ablation/*/result.json`` that are current for ``cfg`` (same settings and
    views, :func:`run_key`) and not in ``skip``: an ablation of seeds 1-4 after one of seed 0 tables
    all five instead of forgetting seed 0. A por run's key carries poi's kept count of its seed."""
    found = {}
    for path in sorted((ws.root / "ablation").glob("*_s*/result.json")):
        try:
            stored = json.loads(path.read_text())
            mode, seed = stored["mode"], int(stored["seed"])
        except (OSError, ValueError, KeyError, TypeError):
            continue  # not a whole result: a run that did not finish
        name = f"{mode}_s{seed}"
        if name in skip or name != path.parent.name or mode not in MODES:
            continue
        kept = None
        if mode == "por":
            poi_path = ws.root / "ablation" / f"poi_s{seed}" / "result.json"
            poi = skip.get(f"poi_s{seed}") if hasattr(skip, "get") else None
            if poi is None and poi_path.is_file():
                poi = json.loads(poi_path.read_text())
            kept = (poi or {}).get("train", {}).get("poi_kept")
        if stored.get("key") == run_key(ws, _run_config(cfg, mode, seed, kept)):
            found[name] = stored
    return found


def run_key(ws: Workspace, run_cfg: dict) -> str:
    """What one run's result depends on: its SCR and evaluation settings and the results of the
    stages its training reads (train_stage.dependencies: the capture, and the rendered views except
    for base, which trains on the mapping views alone; so switching the refiner reruns every mode
    but base), and of those its evaluation reads (the Gaussian model, when the poses are refined).
    A stored result with another key is stale and runs again."""
    stages = train_stage.dependencies(run_cfg)
    stages += tuple(s for s in evaluate_stage.dependencies(run_cfg) if s not in stages + ("train",))
    return _key_over(ws, run_cfg, stages)


def legacy_run_key(ws: Workspace, run_cfg: dict) -> str:
    """The key results were stored under before base stopped depending on the renders (capture and
    render for every mode). It names strictly more inputs than :func:`run_key`, so a stored result
    that matches it is also current; it is accepted once and stored again under the new key."""
    return _key_over(ws, run_cfg, ("capture", "render"))


def _key_over(ws: Workspace, run_cfg: dict, stages) -> str:
    upstream = {s: ws.stage_entry(s).get("output_key") for s in stages}
    return fingerprint("ablation-run", run_cfg.get("scr"), run_cfg.get("evaluate"), upstream)


def comparable(data: dict) -> dict:
    """An ablation.json without what differs between two runs of the same settings: the timings and
    the run keys (a key names its own workspace's stage outputs). Two engines must agree on the rest
    to the stored digit."""
    data = json.loads(json.dumps(data))
    for run in data["runs"].values():
        run.pop("key", None)
        run["train"].pop("seconds", None)
        run["eval"].pop("mean_seconds", None)
        for key in ("mean_seconds", "median_seconds", "max_seconds"):  # the refinement's timings
            (run["eval"].get("refine") or {}).pop(key, None)
    for entry in data["table"].values():
        entry.pop("train_s_mean", None)
    return data


def refined_views(ws: Workspace) -> bool:
    """Whether the novel-view EXRs carry a Refined layer (a refiner ran in the render stage)."""
    from ..io.exr import read_header

    files = sorted(ws.exr_dir.glob("*.exr"))
    return bool(files) and any(c.startswith("Refined.") for c in read_header(files[0])["channels"])


def summarise(results: dict) -> dict:
    table = {}
    for r in results.values():
        table.setdefault(r["mode"], []).append(r)
    out = {}
    for mode, runs in table.items():
        t = np.array([r["eval"]["median_translation_cm"] for r in runs], float)
        a = np.array([r["eval"]["median_rotation_deg"] for r in runs], float)
        rec = np.array([r["eval"].get("recall_5cm_5deg", np.nan) for r in runs], float)
        out[mode] = {"seeds": len(runs), "t_cm_mean": float(t.mean()), "t_cm_std": float(t.std()),
                     "r_deg_mean": float(a.mean()), "r_deg_std": float(a.std()),
                     "recall_5cm5deg_mean": float(np.nanmean(rec)),
                     "train_s_mean": float(np.mean([r["train"].get("seconds") or 0 for r in runs])),
                     "poi_fraction": float(np.mean([r["train"].get("poi_fraction") or 0 for r in runs]))}
    return out


def paired_differences(results: dict, reference: str = "poi") -> dict:
    """``reference`` against each other mode on the seeds both ran: the per-seed differences of the
    median translation error (reference minus other, cm; negative = reference better), their mean
    and sample sd, how many seeds the reference wins, and a two-sided paired t-test. Seeds differ in
    head initialisation, sampling and (por) which pixels are drawn, while capture and novel views are
    shared, so a paired test separates a mode's effect from the seed-to-seed spread."""
    by_mode: dict[str, dict[int, float]] = {}
    for r in results.values():
        by_mode.setdefault(r["mode"], {})[int(r["seed"])] = float(r["eval"]["median_translation_cm"])
    ref = by_mode.get(reference, {})
    out = {}
    for mode, runs in sorted(by_mode.items()):
        seeds = sorted(set(ref) & set(runs))
        if mode == reference or not seeds:
            continue
        d = np.array([ref[s] - runs[s] for s in seeds])
        entry = {"reference": reference, "seeds": seeds, "differences_cm": d.tolist(),
                 "mean_cm": float(d.mean()), "wins": int((d < 0).sum()), "ties": int((d == 0).sum())}
        if len(d) >= 2:
            sd = float(d.std(ddof=1))
            entry["sd_cm"] = sd
            if sd > 0:
                t = float(d.mean() / (sd / math.sqrt(len(d))))
                entry["t"] = t
                entry["p_two_sided"] = student_t_two_sided_p(t, len(d) - 1)
        out[mode] = entry
    return out


def student_t_two_sided_p(t: float, df: int, steps: int = 4000) -> float:
    """P(|T| >= |t|) for Student's t with ``df`` degrees of freedom: Simpson's rule on the density
    from 0 to |t| (no scipy in the pinned environment; accurate to ~1e-9 for the t of a few seeds)."""
    t = abs(float(t))
    if t == 0:
        return 1.0
    c = math.exp(math.lgamma((df + 1) / 2) - math.lgamma(df / 2)) / math.sqrt(df * math.pi)
    xs = np.linspace(0.0, t, 2 * steps + 1)
    f = c * (1 + xs ** 2 / df) ** (-(df + 1) / 2)
    h = t / (2 * steps)
    half = h / 3 * (f[0] + f[-1] + 4 * f[1:-1:2].sum() + 2 * f[2:-1:2].sum())
    return float(min(1.0, max(0.0, 1 - 2 * half)))


def paired_markdown(paired: dict) -> str:
    if not paired:
        return ""
    lines = ["", "| paired (median t, cm) | seeds | mean difference | sd | wins | t | p (two-sided) |",
             "|---|---|---|---|---|---|---|"]
    for mode, e in paired.items():
        sd = f"{e['sd_cm']:.3f}" if "sd_cm" in e else "-"
        t = f"{e['t']:.2f}" if "t" in e else "-"
        p = f"{e['p_two_sided']:.3f}" if "p_two_sided" in e else "-"
        lines.append(f"| {e['reference']} - {mode} | {len(e['seeds'])} | {e['mean_cm']:+.3f} | {sd} | "
                     f"{e['wins']} of {len(e['seeds'])} | {t} | {p} |")
    return "\n".join(lines) + "\n"


# The table's name of poi on refined views, by refiner (the paper's "dif+poi" for Difix3D+).
REFINED_LABELS = {"difix": "dif+poi", "warp": "warp+poi"}


def _percent(fraction: float) -> str:
    """A share as the table prints it: whole percent, or two decimals below 1 % (the sparse
    setting's 0.05 % of novel cells kept must not read as 0 %)."""
    value = 100 * fraction
    return f"{value:.2f} %" if 0 < value < 1 else f"{value:.0f} %"


def ablation_markdown(table: dict, refiner: str | None = None) -> str:
    """The modes' table. ``refiner``: the render stage's (render.refiner); where the views were
    refined (a ``poi_3dgs`` row exists), poi's row is named after it (``warp+poi``, ``dif+poi``;
    ``refined+poi`` for another backend) beside ``3dgs+poi`` (PoI on the raw renders)."""
    lines = ["| mode | seeds | median t (cm), mean ± sd | median R (deg), mean ± sd | recall 5cm/5deg | novel kept "
             "| SCR training (s) |", "|---|---|---|---|---|---|---|"]
    refined = REFINED_LABELS.get(str(refiner or ""), "refined+poi")
    for mode in ("base", "poa", "por", "poi_3dgs", "poi"):
        if mode in table:
            r = table[mode]
            label = {"poi_3dgs": "3dgs+poi", "poi": "poi" if "poi_3dgs" not in table else refined}.get(mode, mode)
            lines.append(f"| {label} | {r['seeds']} | {r['t_cm_mean']:.2f} ± {r['t_cm_std']:.2f} | "
                         f"{r['r_deg_mean']:.2f} ± {r['r_deg_std']:.2f} | {100 * r['recall_5cm5deg_mean']:.1f} % | "
                         f"{_percent(r['poi_fraction'])} | {r.get('train_s_mean', 0):.0f} |")
    return "\n".join(lines) + "\n"
