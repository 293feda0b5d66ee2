"""Where the independent runs of ``batch`` and ``ablation`` execute: the engine interface.

A command describes its work as a list of :class:`Task` s (one per scene, or one per mode x seed run
plus the upstream stages the runs share) and hands it to an engine:

- :class:`LocalEngine` (the default) runs them one after another in this process, in list order;
- ``pipeline.runner.engine_ray.RayEngine`` (``--engine ray``) runs each as a Ray task on a
  cluster, with the CPUs (and GPU) it needs, dependencies first.

Both call the same task functions, so the local code path is the one path: a task function is a
module-level function ``func(*args, needs={name: result of that task}) -> JSON-able result``, and
writes only inside its workspace, atomically, keyed so that a rerun (or Ray's retry after a lost
node) resumes rather than repeats. Bpy-free and Ray-free.
"""
from __future__ import annotations

import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ..core.atomic import write_json_atomic
from ..core.errors import PoIError

ENGINES = ("local", "ray")


@dataclass
class Task:
    """One independent piece of work.

    ``needs``: names of earlier tasks whose results ``func`` receives (``needs={name: result}``);
    the task starts only once they have finished. ``cpus`` / ``gpus``: what it needs on a node.
    ``progress``: the workspace folder whose progress files tell what it is doing (the stage
    running there, its iteration and ETA: :func:`read_progress`)."""

    name: str
    func: Callable
    args: tuple = ()
    needs: tuple = ()
    cpus: float = 1.0
    gpus: float = 0.0
    progress: str | None = None


class LocalEngine:
    """Runs the tasks here, one after another in list order (a task's ``needs`` come before it)."""

    name = "local"

    def run(self, tasks: list[Task], root=None, on_result: Callable | None = None) -> dict:
        """``{task name: result}``; ``on_result(name, result)`` after each task. An error stops the run."""
        results: dict = {}
        for t in tasks:
            missing = [n for n in t.needs if n not in results]
            if missing:
                raise PoIError(f"task {t.name} needs {', '.join(missing)}, which come later in the list")
            results[t.name] = t.func(*t.args, needs={n: results[n] for n in t.needs})
            if on_result is not None:
                on_result(t.name, results[t.name])
        return results


def task_resources(cfg: dict) -> tuple[float, float]:
    """``(cpus, gpus)`` a run of ``cfg`` needs on one node: torch's CPU threads (``scr.threads``,
    default 2) and one GPU when any stage is asked to use CUDA (``scr.device`` cuda..., a gsplat
    rasteriser, a refiner on cuda)."""
    scr = cfg.get("scr") or {}
    cpus = float(max(1, int(scr.get("threads") or 2)))
    wants_cuda = str(scr.get("device") or "cpu").startswith("cuda")
    wants_cuda |= (cfg.get("gaussians") or {}).get("backend") == "gsplat"
    wants_cuda |= (cfg.get("render") or {}).get("backend") == "gsplat"
    refiner_device = ((cfg.get("render") or {}).get("refiner_options") or {}).get("device")
    wants_cuda |= str(refiner_device or "").startswith("cuda")
    return cpus, (1.0 if wants_cuda else 0.0)


def slug(name: str) -> str:
    """A file-name-safe form of a task name."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", str(name)).strip("._") or "task"


# ------------------------------------------------------------------------------------- progress

RUN_STATUS_FILE = "run_status.json"


@dataclass
class ProgressFile:
    """Progress of work that runs in this process (an ablation run's training and evaluation),
    written atomically to ``<folder>/run_status.json`` at most every ``interval_s`` so that a
    monitor elsewhere (the Ray driver) can show stage, iteration and ETA."""

    folder: Path
    interval_s: float = 1.0
    stage: str = ""
    _t0: tuple | None = field(default=None, repr=False)
    _last: float = field(default=0.0, repr=False)

    def start(self, stage: str) -> None:
        self.stage, self._t0 = stage, None
        self._write({"state": "running", "stage": stage, "step": 0, "total": 0, "eta": None})

    def update(self, step: int, total: int) -> None:
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = (now, step)
        t0, s0 = self._t0
        eta = (now - t0) / (step - s0) * max(0, total - step) if step > s0 else None
        if now - self._last >= self.interval_s or step >= total:
            self._write({"state": "running", "stage": self.stage, "step": int(step), "total": int(total), "eta": eta})

    def finish(self) -> None:
        self._write({"state": "done", "stage": self.stage})

    def _write(self, status: dict) -> None:
        self._last = time.monotonic()
        try:
            write_json_atomic(Path(self.folder) / RUN_STATUS_FILE, {**status, "time": time.time()}, durable=False)
        except OSError:
            pass  # progress is for the eyes only: never fail the run for it


def read_progress(folder) -> dict | None:
    """What the work in workspace ``folder`` is doing now: ``{"stage", "step", "total", "eta"}``
    from an in-process run's ``run_status.json``, else from the manifest's running stage and its
    background job's ``status.json``; None when nothing runs (or nothing is readable yet)."""
    import json

    folder = Path(folder)

    def load(path):
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            return None

    own = load(folder / RUN_STATUS_FILE)
    if own and own.get("state") == "running":
        return {k: own.get(k) for k in ("stage", "step", "total", "eta")}
    stages = (load(folder / "manifest.json") or {}).get("stages") or {}
    running = [(e.get("started") or 0, name) for name, e in stages.items() if e.get("status") == "running"]
    if not running:
        return None
    stage = max(running)[1]
    job = load(folder / "jobs" / stage / "status.json") or {}
    if job.get("state") not in ("running", "starting"):
        return {"stage": stage, "step": 0, "total": 0, "eta": None}
    return {"stage": stage, "step": job.get("step", 0), "total": job.get("total", 0), "eta": job.get("eta")}
