"""What a stage is, when it is current, and how it runs (in this process or as a background job).

A stage is current only when all of this holds, else it runs (and says why):
- its last run finished (``done``; an interrupted run shows ``running`` in the manifest, a failed
  one ``failed``);
- its settings (the config sections it reads), the files it reads from outside the workspace
  (a COLMAP model, the photos, a .ply to import: content hash for small files, size + mtime for
  large ones) and the output keys of the stages it depends on are what they were then; the
  files are compared by their place in their common folder, not by absolute path, so the same
  files somewhere else (a clone whose .venv, holding the demo's photographs, sits elsewhere; a
  dataset moved with its workspace) are the same inputs;
- its outputs exist and are as it wrote them (an output edited in place makes it run again).

A stage's *output key* (in the manifest) is the fingerprint of what it ran with plus what it wrote:
a stage downstream reruns exactly when something it reads has changed. A stage refuses to run
while a stage it depends on is not current and names it (``run 'train' first``).

Stages get a :class:`StageContext` (workspace, config, log, and inside a job its reporter) instead
of module globals.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ..core.capture import Capture, View, read_capture_json
from ..core.config import validate_config, with_threads
from ..core.errors import StageError
from ..workspace.workspace import Workspace, fingerprint, note_lock_job

# Files up to this size are keyed by their content (sha256), larger ones by size and mtime.
HASH_LIMIT_BYTES = 4 << 20


def _print(msg: str) -> None:
    print(msg, flush=True)


@dataclass
class StageContext:
    """What a stage works with: the workspace, the (validated) config, where messages go, and
    inside a background job that job's reporter (progress, log, cancel requests)."""

    ws: Workspace
    config: dict
    log: Callable[[str], None] = _print
    reporter: object | None = None
    # Inside a 'pipeline' job (the add-on's Run button): the outer job's reporter, to which each
    # stage job's progress and cancel requests are forwarded, and this stage's place in the run.
    parent: object | None = None
    index: int = 0
    count: int = 1
    # Torch threads of this run's jobs when not scr.threads: how much of the machine a job may use,
    # not what it computes (threads change results by float rounding only), so it is in no key and
    # not in config.json. The demo sets it when it trains two modes side by side.
    job_threads: int | None = None
    # The train stage of a poi run with the hold: hand a base run of the same settings its state at
    # the gate (scr.base_fork.BaseFork.spec(), JSON for the job: the train job adds it to its
    # hooks). Like job_threads it changes how the machine is shared, not what the run computes: in no key.
    scr_fork: dict | None = None

    def section(self, name: str) -> dict:
        return self.config.get(name) or {}


@dataclass(frozen=True)
class Stage:
    """One pipeline stage.

    ``run(ctx) -> dict``: a summary stored in the manifest, with ``outputs`` (paths relative to the
    workspace that must exist for the stage to count as done) and optionally ``content``
    (a JSON-able description of what it wrote, used for its output key instead of the outputs'
    file signatures: the render stage gives each view's render key, because the train stage adds
    layers to the same EXRs). ``job(ctx) -> dict``: the torch part, run in a background job.
    ``inputs(ctx) -> list[Path]``: files outside the workspace the stage reads. ``check(ctx, entry)``:
    whether outputs described by ``content`` are still as written (a reason when not).
    """

    name: str
    run: Callable[[StageContext], dict]
    sections: tuple = ()
    depends: tuple = ()
    description: str = ""
    job: Callable[[StageContext], dict] | None = None
    inputs: Callable[[StageContext], list] | None = None
    check: Callable[[StageContext, dict], str | None] | None = None  # extra output check: a reason or None
    # the stages it reads for a given config, when that depends on the config (train in mode
    # 'base' reads no novel view, so not 'render'); default: ``depends``
    depends_for: Callable[[dict], tuple] | None = None

    def dependencies(self, config: dict) -> tuple:
        return tuple(self.depends_for(config)) if self.depends_for is not None else tuple(self.depends)


@dataclass
class StageOutcome:
    name: str
    skipped: bool
    seconds: float = 0.0
    summary: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------- file signatures

def file_signature(path) -> list | None:
    """``[size, sha256]`` for files up to HASH_LIMIT_BYTES, ``[size, mtime_ns]`` above, a listing
    of signatures for a folder, None for a missing path."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError:
        return None
    if path.is_dir():
        return sorted([p.name, file_signature(p)] for p in path.iterdir() if not p.name.startswith("."))
    if st.st_size <= HASH_LIMIT_BYTES:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        return [st.st_size, h.hexdigest()[:20]]
    return [st.st_size, st.st_mtime_ns]


def input_signatures(paths) -> dict:
    """``{absolute path: file_signature}`` of a stage's input files (what the manifest records)."""
    return {str(Path(p).resolve()): file_signature(p) for p in sorted({str(p) for p in paths})}


def relative_inputs(signatures: dict) -> dict:
    """The path-free form of :func:`input_signatures`: each file keyed by its path relative to the
    files' common folder (a lone file: its name). Two sets of input files are the same inputs when
    this is equal, wherever they sit; the stage's fingerprint, and so its output key, uses it."""
    if not signatures:
        return {}
    paths = sorted(signatures)
    try:
        root = os.path.commonpath(paths) if len(paths) > 1 else os.path.dirname(paths[0])
    except ValueError:  # on two Windows drives: no common folder, the paths stay as they are
        return {p: signatures[p] for p in paths}
    if root in signatures:  # the common path is one of the files (a file and a folder named like it)
        root = os.path.dirname(root)
    return {Path(os.path.relpath(p, root)).as_posix(): signatures[p] for p in paths}


# ------------------------------------------------------------------------------- currency

def stage_settings(stage: Stage, config: dict) -> dict:
    return {s: config.get(s) for s in stage.sections}


def upstream_keys(ctx: StageContext, stage: Stage) -> dict:
    return {d: ctx.ws.stage_entry(d).get("output_key") for d in stage.dependencies(ctx.config)}


def stage_inputs(ctx: StageContext, stage: Stage) -> dict:
    return input_signatures(stage.inputs(ctx)) if stage.inputs else {}


def stage_fingerprint(ctx: StageContext, stage: Stage) -> str:
    return fingerprint(stage.name, stage_settings(stage, ctx.config), upstream_keys(ctx, stage),
                       relative_inputs(stage_inputs(ctx, stage)))


def output_signatures(ws: Workspace, outputs) -> dict:
    return {p: file_signature(ws.root / p) for p in outputs}


def output_key(fp: str, ws: Workspace, outputs, content) -> str:
    return fingerprint(fp, content if content is not None else output_signatures(ws, outputs))


def why_not_current(ctx: StageContext, stage: Stage) -> str | None:
    """None when ``stage`` is current, else the reason in a few words."""
    ws = ctx.ws
    entry = ws.stage_entry(stage.name)
    status = entry.get("status")
    if not entry:
        return "it has not run yet"
    if status == "running":
        return "its last run was interrupted"
    if status != "done":
        return f"its last run {status or 'did not finish'}"
    for p in entry.get("outputs", []):
        if not (ws.root / p).exists():
            return f"its output {p} is missing"
    if entry.get("content") is None:
        recorded = entry.get("output_signatures") or {}
        for p, sig in recorded.items():
            if file_signature(ws.root / p) != sig:
                return f"its output {p} was changed after the stage wrote it"
    if stage.check is not None:
        reason = stage.check(ctx, entry)
        if reason is not None:
            return reason
    if entry.get("origin") == "scene":  # written from a Blender scene (the add-on): the scene is the source
        return None
    if "settings" not in entry:
        return "it was recorded by an older version of the pipeline"
    if entry["settings"] != fingerprint(stage_settings(stage, ctx.config)):
        return f"its settings changed ({', '.join(stage.sections)})"
    upstream = upstream_keys(ctx, stage)
    for d, key in (entry.get("upstream") or {}).items():
        if upstream.get(d) != key:
            return f"the '{d}' stage it reads from has new results"
    inputs = stage_inputs(ctx, stage)
    new, old = relative_inputs(inputs), relative_inputs(entry.get("inputs") or {})
    changed = [p for p in sorted(set(new) | set(old)) if new.get(p) != old.get(p)]
    if changed:
        more = f" and {len(changed) - 1} more" if len(changed) > 1 else ""
        where = {rel: p for rel, p in zip(new, sorted(inputs))}  # name it where it is now, if it still is
        return f"its input {where.get(changed[0], changed[0])}{more} changed"
    return None


def record_scene_stage(ws: Workspace, name: str, outputs, summary: dict) -> None:
    """Record a stage whose outputs were written from a Blender scene (the add-on's capture and
    novel cameras): current while its outputs are unchanged, whatever the config says."""
    fp = fingerprint(name, "scene", output_signatures(ws, outputs))
    ws.update_stage(name, replace=True, status="done", origin="scene", fingerprint=fp, finished=time.time(),
                    outputs=list(outputs), summary=summary, output_signatures=output_signatures(ws, outputs),
                    content=None, output_key=output_key(fp, ws, outputs, None))


# ------------------------------------------------------------------------------- workspace reads

def load_capture(ws: Workspace) -> Capture:
    path = ws.capture_dir / "capture.json"
    if not path.is_file():
        raise StageError(f"{path}: no capture yet; run the 'capture' stage first")
    return read_capture_json(path)


def load_novel_views(ws: Workspace) -> list[View]:
    path = ws.novel_dir / "views.json"
    if not path.is_file():
        raise StageError(f"{path}: no novel views yet; run the 'sample' stage first")
    return read_capture_json(path).views


def remove_orphans(folder: Path, keep_stems, suffix: str) -> list[str]:
    """Delete ``folder/*suffix`` files whose stem is not in ``keep_stems``; returns their names."""
    removed = []
    keep = set(keep_stems)
    for p in sorted(Path(folder).glob(f"*{suffix}")) if Path(folder).is_dir() else []:
        if p.name[: -len(suffix)] not in keep:
            p.unlink()
            removed.append(p.name)
    return removed


# ------------------------------------------------------------------------------- background jobs

def run_request(stages, cfg: dict, force: bool = False) -> str:
    """What a run asks for (its set of stages and validated settings), as the workspace lock
    compares it: a second run of the same attaches to the first, any other is refused while it runs."""
    return fingerprint("run", sorted(stages), validate_config(cfg), bool(force))


def _job_python(cfg: dict) -> str | None:
    from ..workspace.job import find_job_python

    return find_job_python(cfg.get("job", {}).get("python", "") or "", preferred_source="setting job.python")


def run_in_job(ctx: StageContext, name: str) -> dict:
    """Run stage ``name``'s torch part as a background job and wait for it, printing progress.

    The job folder is ``jobs/<name>``. A job of the same settings that was cancelled or failed is
    resumed (it continues from its checkpoints); one with other settings is replaced.
    """
    from ..workspace.job import JOB_FILE, follow_job, read_json, read_status, resume_job, start_job

    ws, cfg = ctx.ws, ctx.config
    workdir = ws.root / "jobs" / name
    params = {"stage": name, "workspace": str(ws.root), "config": cfg}
    key = fingerprint(params)
    params["config"] = with_threads(cfg, ctx.job_threads)  # a share of the machine: the job's config, not its key
    if ctx.scr_fork is not None:
        params["scr_fork"] = dict(ctx.scr_fork)  # neither: how two runs share their common part
    existing = read_json(workdir / JOB_FILE) if (workdir / JOB_FILE).exists() else None
    python = _job_python(cfg)
    status = read_status(workdir) if existing is not None else None
    job_pid = status.pid if status is not None else None
    # The stage runs because it is not current (or --force): a finished job is run again; one of
    # the same settings that was interrupted resumes; a running one is attached to.
    if status is not None and existing.get("params", {}).get("key") == key and status.state != "finished":
        if status.active:
            ctx.log(f"[{name}] attaching to the running job (pid {status.pid})")
        else:
            ctx.log(f"[{name}] resuming the {status.state} job from its checkpoint")
            job_pid = resume_job(workdir, python).pid
    else:
        if status is not None and status.active:  # never delete the folder of a job that still runs
            raise StageError(f"{workdir}: a '{name}' job of other settings is still running there (pid {status.pid}); "
                             "wait for it to end or cancel it")
        if workdir.exists():
            shutil.rmtree(workdir)
        job_pid = start_job("stage", {**params, "key": key}, workdir, python).pid
    note_lock_job(ws.root, stage=name, job=str(workdir), job_pid=job_pid)  # another command's refusal names it
    status = follow_job(workdir) if ctx.parent is None else _follow_nested(ctx, workdir, name)
    if status.state == "cancelled":
        raise StageError(f"[{name}] cancelled; run again to resume from the checkpoint ({workdir})")
    if status.state != "finished":
        raise StageError(f"[{name}] job failed: {status.error or 'see ' + str(workdir / 'log.txt')}")
    return dict(status.result or {})


def _follow_nested(ctx: StageContext, workdir: Path, name: str):
    """Inside a 'pipeline' job: forward the stage job's progress and the outer cancel request."""
    from ..workspace.job import request_cancel, wait_job

    parent = ctx.parent
    state = {"cancelled": False}

    def on_event(event):
        if event.get("type", "progress") == "progress" and event.get("total"):
            frac = float(event.get("step", 0)) / float(event["total"])
            metrics = {k: v for k, v in event.items() if isinstance(v, (int, float))
                       and k not in ("time", "step", "total", "elapsed", "eta")}
            parent.progress(ctx.index * 1000 + int(1000 * frac), ctx.count * 1000, stage=name, **metrics)
        elif event.get("message"):
            parent.log(f"[{name}] {event['message']}")
        if parent.should_stop() and not state["cancelled"]:
            state["cancelled"] = True
            request_cancel(workdir)

    return wait_job(workdir, on_event=on_event)
