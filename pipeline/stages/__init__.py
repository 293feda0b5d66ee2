"""The pipeline's stages, in order, one module each. ``pipeline/run.py`` and the add-on call these.

capture   -> capture/capture.json (+ COLMAP model)                in process (the demo renders with bpy)
gaussians -> gaussians/model.ply (+ exposure.pt)                  background job (torch)
sample    -> novel/views.json + novel/colmap/                     background job (coverage renders)
render    -> novel/exr/<view>.exr (beauty, alpha, depth[, refined])  background job (torch)
train     -> scr/head.pt, PoI layers added to each EXR            background job (torch)
evaluate  -> eval/poses.csv, summary.json, errors.png             background job (torch)
report    -> report/report.md, scene.blend                        background job + in process (bpy: .blend)

When a stage is current, and what a stage gets (:class:`StageContext`): :mod:`pipeline.stages.base`.
Torch work runs in a separate process through :mod:`pipeline.workspace.job` (job kind ``stage``),
never in Blender's process; headless callers block on it and print its progress.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from ..core.atomic import write_json_atomic
from ..core.config import validate_config
from ..core.errors import StageError
from ..workspace.workspace import Workspace, fingerprint, own_peak_rss_mb, peak_rss_mb
from . import capture, evaluate, gaussians, render, report, sample, train
from .base import run_request as base_run_request
from .base import (Stage, StageContext, StageOutcome, output_key, output_signatures, stage_fingerprint, stage_inputs,
                   stage_settings, upstream_keys, why_not_current)

STAGES: list[Stage] = [m.STAGE for m in (capture, gaussians, sample, render, train, evaluate, report)]
STAGE_NAMES = [s.name for s in STAGES]


def get_stage(name: str) -> Stage:
    for s in STAGES:
        if s.name == name:
            return s
    raise StageError(f"unknown stage {name!r}; stages: {', '.join(STAGE_NAMES)}")


def first_stale(ctx: StageContext, stage: Stage, registry: dict | None = None,
                memo: dict | None = None) -> tuple[str, str] | None:
    """``(name, reason)`` of the first stage not current on the way to ``stage``, the stages it reads
    from (all the way up) before itself; None when all are current. Evaluate is stale once train is,
    even before train runs again (``registry``: name -> Stage, default the pipeline's stages;
    ``memo``: each stage's own reason, shared by the calls of one question)."""
    memo = {} if memo is None else memo
    for d in stage.dependencies(ctx.config):
        up = first_stale(ctx, registry[d] if registry is not None else get_stage(d), registry, memo)
        if up is not None:
            return up
    if stage.name not in memo:
        memo[stage.name] = why_not_current(ctx, stage)
    return (stage.name, memo[stage.name]) if memo[stage.name] is not None else None


def stale_reason(ctx: StageContext, stage: Stage, registry: dict | None = None,
                 memo: dict | None = None) -> str | None:
    """Why ``stage`` is not current: its own reason, or the first stage it reads from that is not."""
    memo = {} if memo is None else memo
    up = first_stale(ctx, stage, registry, memo)
    if up is None or up[0] == stage.name:
        return None if up is None else up[1]
    own = memo[stage.name] if stage.name in memo else why_not_current(ctx, stage)
    return own if own is not None else f"the '{up[0]}' stage it depends on is not current ({up[1]})"


def require_current(ctx: StageContext, stage: Stage, registry: dict | None = None) -> None:
    """Refuse to run ``stage`` while a stage it depends on (all the way up) is not current, naming
    the first of them: the one to run."""
    memo: dict = {}
    for d in stage.dependencies(ctx.config):
        up = first_stale(ctx, registry[d] if registry is not None else get_stage(d), registry, memo)
        if up is not None:
            name, reason = up
            raise StageError(f"[{stage.name}] needs the '{name}' stage, which is not current: {reason}; "
                             f"run '{name}' first (or 'all')")


def run_stage(ctx: StageContext, stage: Stage, *, force: bool = False, registry: dict | None = None) -> StageOutcome:
    """Run ``stage`` unless it is current (``force``: run anyway); refused while a stage it
    depends on is not current."""
    ws, log = ctx.ws, ctx.log
    require_current(ctx, stage, registry)
    reason = why_not_current(ctx, stage)
    if not force and reason is None:
        log(f"[{stage.name}] up to date, skipped")
        return StageOutcome(stage.name, True, 0.0, ws.stage_entry(stage.name).get("summary", {}))
    fp = stage_fingerprint(ctx, stage)
    log(f"[{stage.name}] {stage.description or 'running'}" + (f" ({reason})" if reason and not force else ""))
    ws.update_stage(stage.name, replace=True, status="running", fingerprint=fp, started=time.time())
    t0 = time.perf_counter()
    try:
        summary = dict(stage.run(ctx) or {})
    except BaseException as exc:
        ws.update_stage(stage.name, status="failed", error=f"{type(exc).__name__}: {exc}",
                        seconds=round(time.perf_counter() - t0, 3))
        raise
    seconds = time.perf_counter() - t0
    outputs = [str(p) for p in summary.pop("outputs", [])]
    content = summary.pop("content", None)
    ws.update_stage(stage.name, status="done", fingerprint=fp, finished=time.time(), seconds=round(seconds, 3),
                    peak_rss_mb=peak_rss_mb(), outputs=outputs, summary=summary, python=sys.version.split()[0],
                    settings=fingerprint(stage_settings(stage, ctx.config)), upstream=upstream_keys(ctx, stage),
                    inputs=stage_inputs(ctx, stage), content=content,
                    output_signatures=None if content is not None else output_signatures(ws, outputs),
                    output_key=output_key(fp, ws, outputs, content))
    log(f"[{stage.name}] done in {seconds:.1f} s")
    return StageOutcome(stage.name, False, seconds, summary)


def run_stage_job(params: dict, reporter) -> dict:
    """Job entry (kind ``stage``): run one stage's torch part in this process."""
    stage = get_stage(params["stage"])
    if stage.job is None:
        raise StageError(f"no background part for stage {stage.name!r}")
    ctx = StageContext(Workspace(params["workspace"]), params["config"], log=reporter.log, reporter=reporter,
                       scr_fork=params.get("scr_fork"))
    result = dict(stage.job(ctx) or {})
    result["job_peak_rss_mb"] = own_peak_rss_mb()
    return result


def stage_status(workspace, cfg: dict) -> list[tuple[str, str | None]]:
    """``(stage, reason it is not current or None)`` for every stage, in order."""
    ctx = StageContext(Workspace(workspace), cfg)
    memo: dict = {}
    return [(s.name, stale_reason(ctx, s, memo=memo)) for s in STAGES]


def run_pipeline(workspace, cfg: dict, stages=None, *, force: bool = False, log=None,
                 job_threads: int | None = None, scr_fork: dict | None = None) -> list[StageOutcome]:
    """Run ``stages`` (default: all, in order) in ``workspace``; current stages are skipped.

    The config is validated before anything is written: the workspace keeps only valid configs.
    ``job_threads``: torch threads of the stage jobs instead of ``scr.threads`` (a share of the
    machine; in no key, see :class:`StageContext`). ``scr_fork``: the train stage's hand-over to a
    base run (:class:`pipeline.scr.base_fork.BaseFork` as a dict; in no key)."""
    cfg = validate_config(cfg)
    names = list(stages) if stages else STAGE_NAMES
    for n in names:
        get_stage(n)
    names = [n for n in STAGE_NAMES if n in names]
    ws = Workspace(workspace)
    ctx = StageContext(ws, cfg, job_threads=job_threads, scr_fork=scr_fork)
    if log is not None:
        ctx.log = log
    with ws.lock(_lock_label(names), run_request(names, cfg, force), log=ctx.log,
                 follow=_attach_follower()) as lock:
        if lock.attached:  # the run attached to has just made these stages: not again, even with --force
            force = False
        # Settings are saved by a command that runs: not by one refused for a stage it needs.
        require_current(ctx, get_stage(names[0]))
        write_json_atomic(ws.root / "config.json", cfg)
        return [run_stage(ctx, get_stage(n), force=force) for n in names]


def run_request(stages, cfg: dict, force: bool = False) -> str:
    """What a run of ``stages`` (None: all) asks for, as the workspace lock compares it
    (:func:`pipeline.stages.base.run_request`)."""
    return base_run_request(list(stages) if stages else STAGE_NAMES, cfg, force)


def _lock_label(names) -> str:
    """What a run does, in words, for the workspace lock (another command's refusal names it)."""
    what = "all stages" if list(names) == STAGE_NAMES else "stage " + ", ".join(f"'{n}'" for n in names)
    return f"{Path(sys.argv[0]).name or 'python'} running {what}"


def _attach_follower():
    """While attached to another run of the workspace: print its running job's progress."""
    from ..workspace.job import ProgressPrinter, read_progress

    state = {"job": None, "offset": 0, "printer": None}

    def follow(root, info):
        job = info.get("job")
        if job != state["job"]:
            if state["printer"] is not None:
                state["printer"].close()
            state.update(job=job, offset=0, printer=ProgressPrinter(label=str(info.get("stage") or "")))
        if job:
            try:
                events, state["offset"] = read_progress(job, state["offset"])
            except OSError:
                return
            for event in events:
                state["printer"](event)

    return follow


def run_pipeline_job(params: dict, reporter) -> dict:
    """Job entry (kind ``pipeline``): run several stages of a workspace (the add-on's Run button).

    Progress is the stage index plus the running stage's own fraction; a cancel request is passed
    on to the running stage's job, which checkpoints. The job holds the workspace's lock.
    """
    names = [n for n in STAGE_NAMES if n in (params.get("stages") or STAGE_NAMES)]
    ws = Workspace(params["workspace"])
    cfg = validate_config(params["config"])
    force = bool(params.get("force"))
    with ws.lock(f"the add-on's pipeline job {reporter.workdir}", run_request(names, cfg, force),
                 log=reporter.log):
        return _run_pipeline_stages(ws, cfg, names, force, reporter)


def _run_pipeline_stages(ws, cfg, names, force, reporter) -> dict:
    import json

    done = []
    for i, name in enumerate(names):
        ctx = StageContext(ws, cfg, log=reporter.log, parent=reporter, index=i, count=len(names))
        if reporter.should_stop():
            return {"status": "cancelled", "stages": done}
        reporter.progress(i * 1000, len(names) * 1000, stage=name)
        try:
            run_stage(ctx, get_stage(name), force=force)
        except StageError:
            if reporter.should_stop():
                return {"status": "cancelled", "stages": done}
            raise
        done.append(name)
    reporter.progress(len(names) * 1000, len(names) * 1000)
    summary = {}
    if (ws.eval_dir / "summary.json").is_file():
        summary = json.loads((ws.eval_dir / "summary.json").read_text())
    return {"stages": done, "workspace": str(ws.root), "evaluation": summary,
            "exr_dir": str(ws.exr_dir), "train": ws.stage_entry("train").get("summary", {})}
