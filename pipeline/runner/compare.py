"""Other SCR modes beside a workspace's own run, on the same capture and novel views (the demo
puts ``base`` next to the default mode).

Each mode trains and is evaluated in ``compare/<mode>/``, a sub-workspace that links the
workspace's capture, Gaussian model and novel views and carries their manifest entries: the
``train`` and ``evaluate`` stages run there exactly as in the workspace itself (background jobs,
checkpoints and resume, skipped while current), with ``scr.mode`` set to the mode. The report
(:func:`.report.current_comparisons`) shows every mode whose run used the workspace's current capture and settings.
"""
from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path

from ..core.config import deep_merge, schema_default
from ..scr.base_fork import BaseFork, forks_to_base
from ..stages import STAGE_NAMES, run_pipeline, run_request
from ..stages.report_writer import COMPARE_DIR, SHARED_STAGES
from ..workspace.workspace import Workspace

SHARED_FOLDERS = ("capture", "gaussians", "novel")
SCR_STAGES = ("train", "evaluate")  # what each compared mode runs for itself


def comparison_workspace(ws: Workspace, mode: str) -> Workspace:
    """``compare/<mode>/``: links to the workspace's shared folders and a copy of their stages'
    manifest entries (refreshed on every call, so a changed capture makes the mode run again)."""
    sub = Workspace(ws.root / COMPARE_DIR / mode)
    sub.root.mkdir(parents=True, exist_ok=True)
    for folder in SHARED_FOLDERS:
        link = sub.root / folder
        if not link.exists() and not link.is_symlink():
            os.symlink(os.path.relpath(ws.root / folder, sub.root), link, target_is_directory=True)
    for name in SHARED_STAGES:
        entry = ws.stage_entry(name)
        if entry:
            sub.update_stage(name, replace=True, **entry)
    return sub


def comparison_config(cfg: dict, mode: str) -> dict:
    return deep_merge(cfg, {"scr": {"mode": mode, "export_layers": False}})


def run_comparison(workspace, cfg: dict, modes=("base",), *, force: bool = False,
                   job_threads: int | None = None) -> list[str]:
    """Train and evaluate each of ``modes`` beside the workspace's own run; returns the modes that
    ran (the others were current). ``job_threads``: see :func:`run_pipeline`."""
    ws = Workspace(workspace)
    ran = []
    for mode in [m for m in modes if m != cfg["scr"].get("mode")]:
        sub = comparison_workspace(ws, mode)

        def log(msg, mode=mode):
            print(f"[{mode}] {msg}", flush=True)

        outcomes = run_pipeline(sub.root, comparison_config(cfg, mode), list(SCR_STAGES), force=force, log=log,
                                job_threads=job_threads)
        if any(not o.skipped for o in outcomes):
            ran.append(mode)
    return ran


def run_with_comparison(workspace, cfg: dict, modes=("base",), *, force: bool = False,
                        parallel: bool = False) -> None:
    """Every stage of the workspace, with ``modes`` trained and evaluated beside it before the
    report (which puts them side by side).

    ``parallel``: the workspace's own SCR stages and the modes' run at the same time, each job with
    an equal share of ``scr.threads`` (at least one). The share is in no key and not in
    config.json (threads change results by float rounding only), so the workspace stays current
    for ``all`` with the same config. On the 2-core VM two one-thread trainings side by side take
    less wall time than two two-thread ones in turn (docs/results.md, "The demo room").

    With ``base`` among the modes and a poi run that holds its novel pixels until the gate (the
    demo), the two are the same computation up to the gate: the poi run trains that part alone
    with every thread and hands base its state there (:class:`pipeline.scr.base_fork.BaseFork`); base
    then resumes from it beside the rest of the poi run, each with its share. Base's result is
    the one it would reach on its own (tested bit for bit at equal threads)."""
    # One hold of the workspace's lock for the whole command (the runs inside re-enter it), so that
    # no other command slips in between its stages.
    label = f"{Path(sys.argv[0]).name or 'python'} running all stages with {', '.join(modes)} beside"
    request = run_request(STAGE_NAMES, cfg, force) + ":" + ",".join(modes)
    with Workspace(workspace).lock(label, request):
        _run_with_comparison(workspace, cfg, modes, force, parallel)


def _run_with_comparison(workspace, cfg: dict, modes, force: bool, parallel: bool) -> None:
    others = [m for m in modes if m != cfg["scr"].get("mode")]
    run_pipeline(workspace, cfg, [n for n in STAGE_NAMES if n not in SCR_STAGES + ("report",)], force=force)
    if parallel and others:
        threads = max(1, int(cfg["scr"].get("threads", schema_default("scr.threads"))))
        share = max(1, threads // (1 + len(others)))
        if forks_to_base(cfg.get("scr"), others):
            ran = _fork_then_side_by_side(workspace, cfg, others, force, threads, share)
        else:
            _, ran = _side_by_side(
                lambda: run_pipeline(workspace, cfg, list(SCR_STAGES), force=force, job_threads=share),
                lambda: run_comparison(workspace, cfg, others, force=force, job_threads=share))
    else:
        run_pipeline(workspace, cfg, list(SCR_STAGES), force=force)
        ran = run_comparison(workspace, cfg, others, force=force)
    run_pipeline(workspace, cfg, ["report"], force=force or bool(ran))


def _fork_then_side_by_side(workspace, cfg: dict, others, force: bool, threads: int, share: int) -> list[str]:
    """The own (poi) SCR stages with every thread until the poi run's gate, then the other modes
    beside the rest of it, each with ``share`` threads; returns the modes that ran. Base starts when
    the poi run has forked (or said why it cannot), or when the own stages have ended (their train
    stage current, or failed)."""
    sub = comparison_workspace(Workspace(workspace), "base")
    fork = BaseFork.into(sub.root, sub.scr_dir, share)  # base's checkpoint and buffer in its scr/, its fork.json
    signal = fork.signal
    signal.unlink(missing_ok=True)
    own_done = threading.Event()

    def own():
        try:
            return run_pipeline(workspace, cfg, list(SCR_STAGES), force=force, job_threads=threads,
                                scr_fork=fork.spec())
        finally:
            own_done.set()

    def rest():
        while not (signal.exists() or own_done.is_set()):
            time.sleep(0.5)
        return run_comparison(workspace, cfg, others, force=force,
                              job_threads=threads if own_done.is_set() else share)

    return _side_by_side(own, rest)[1]


def _side_by_side(*calls):
    """Run ``calls`` in threads at the same time and return their results in order; the first
    error (in call order) is raised in the calling thread once all have ended."""
    results: list = [None] * len(calls)

    def work(i, fn):
        try:
            results[i] = ("ok", fn())
        except BaseException as e:  # re-raised in the calling thread below
            results[i] = ("error", e)

    runs = [threading.Thread(target=work, daemon=True, args=(i, fn)) for i, fn in enumerate(calls)]
    for t in runs:
        t.start()
    for t in runs:
        while t.is_alive():  # a timed join keeps Ctrl-C working in the calling thread
            t.join(0.5)
    for state, value in results:
        if state == "error":
            raise value
    return [value for _, value in results]
