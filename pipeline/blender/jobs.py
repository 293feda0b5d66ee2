"""Blender side of background jobs: job state in scene properties, timer polling, reattach on load.

A *slot* is a property group on the scene (e.g. ``scene.poi_train``, defined by the add-on) with
these fields, written here and drawn by the panels:

``kind, workdir, pid, host, state, step, total, progress (0..1), metrics_text, eta_text, message,
error, results_loaded`` (:func:`slot_properties`: declare them once, in every slot's property group)

Stages register how to find their slot (:func:`register_slot`) and, per job kind, how to load a
finished job's results back into the scene (:func:`register_result_loader`, e.g. PoI masks onto
the novel cameras). In the UI a ``bpy.app.timers`` poll keeps slots up to date and a ``load_post``
handler re-attaches to jobs that run while their .blend was closed. Under ``blender -b`` timers
never fire, so :func:`start_scene_job` blocks there, printing progress, and loads the results.
"""
from __future__ import annotations

import socket
from pathlib import Path
from typing import Callable

from ..core.errors import InputError, PoIError, StageError
from ..workspace import job as jobs

POLL_INTERVAL_S = 1.0

# scene -> slot (or None); one getter per stage UI that runs jobs.
_SLOT_GETTERS: list[Callable] = []
# job kind -> loader(scene, slot, status) -> optional message; called once when a job finished.
RESULT_LOADERS: dict[str, Callable] = {}


def slot_properties() -> dict:
    """The slot fields as ``bpy.props`` definitions, for a property group's ``__annotations__``."""
    from bpy.props import BoolProperty, FloatProperty, IntProperty, StringProperty

    return {
        "kind": StringProperty(name="Job Kind", default=""),
        "workdir": StringProperty(name="Job Folder", subtype="DIR_PATH", default=""),
        "pid": IntProperty(name="Process", default=0),
        "host": StringProperty(name="Host", default=""),
        "state": StringProperty(name="State", default=""),
        "step": IntProperty(name="Step", default=0),
        "total": IntProperty(name="Total", default=0),
        "progress": FloatProperty(name="Progress", subtype="FACTOR", min=0.0, max=1.0, default=0.0),
        "metrics_text": StringProperty(name="Metrics", default=""),
        "eta_text": StringProperty(name="Time", default=""),
        "message": StringProperty(name="Message", default=""),
        "error": StringProperty(name="Error", default=""),
        "results_loaded": BoolProperty(name="Results Loaded", default=False),
    }


def register_slot(getter: Callable) -> None:
    if getter not in _SLOT_GETTERS:
        _SLOT_GETTERS.append(getter)


def unregister_slot(getter: Callable) -> None:
    if getter in _SLOT_GETTERS:
        _SLOT_GETTERS.remove(getter)


def register_result_loader(kind: str, loader: Callable) -> None:
    """``loader(scene, slot, status)`` runs once when a ``kind`` job has finished; may return a message."""
    RESULT_LOADERS[kind] = loader


def unregister_result_loader(kind: str) -> None:
    RESULT_LOADERS.pop(kind, None)


# ---------------------------------------------------------------- slots

def update_slot(scene, slot, status: jobs.JobStatus | None = None) -> jobs.JobStatus:
    """Copy the job's status into ``slot``; load results once when it has finished."""
    status = status or jobs.read_status(slot.workdir)
    slot.state = status.state
    slot.pid = int(status.pid or 0)
    slot.host = status.host
    slot.step = status.step
    slot.total = status.total
    slot.progress = status.fraction
    slot.metrics_text = "  ".join(f"{k} {jobs._format_metric(v)}" for k, v in status.metrics.items())
    slot.eta_text = format_eta(status)
    slot.message = status.message[:1000]
    if status.active and status.host and status.host != socket.gethostname():
        slot.message = f"runs on host {status.host}: its process cannot be checked from here"
    slot.error = status.error[:1000]
    if status.state == "finished" and not slot.results_loaded:
        slot.results_loaded = True  # before loading: a failing loader must not run again every poll
        loader = RESULT_LOADERS.get(status.kind)
        if loader is not None:
            message = loader(scene, slot, status)
            if message:
                slot.message = str(message)[:1000]
    return status


def format_eta(status: jobs.JobStatus) -> str:
    if status.active:
        return f"{jobs.format_duration(status.elapsed)} elapsed, ETA {jobs.format_duration(status.eta)}"
    return f"took {jobs.format_duration(status.elapsed)}" if status.elapsed is not None else ""


def start_scene_job(scene, slot, kind: str, params: dict, workdir, python_preference: str = "",
                    block: bool | None = None) -> jobs.JobStatus:
    """Launch a job for ``scene`` and track it in ``slot``.

    ``block`` defaults to ``bpy.app.background``: headless Blender waits for the job and prints its
    progress; the UI returns at once and polls with a timer.
    """
    import bpy

    if slot.workdir and slot.state in jobs.ACTIVE_STATES and _still_active(slot):
        raise StageError(f"a {slot.kind} job is still running in {slot.workdir}: cancel it first")
    python = jobs.find_job_python(python_preference)
    job = jobs.start_job(kind, params, workdir, python)
    return _track(bpy, scene, slot, kind, job, block)


def resume_scene_job(scene, slot, python_preference: str = "", block: bool | None = None) -> jobs.JobStatus:
    """Start the slot's cancelled or failed job again; it continues from its checkpoint."""
    import bpy

    if not slot.workdir:
        raise StageError("no job to resume")
    spec = jobs.read_json(Path(slot.workdir) / jobs.JOB_FILE) or {}
    if spec.get("kind") == "pipeline" and spec.get("params", {}).get("workspace"):
        from ..workspace.workspace import refuse_if_busy

        refuse_if_busy(spec["params"]["workspace"])  # the job would take the workspace's lock
    python = jobs.find_job_python(python_preference) if python_preference else None
    job = jobs.resume_job(slot.workdir, python)
    return _track(bpy, scene, slot, slot.kind, job, block)


def _track(bpy, scene, slot, kind: str, job: jobs.Job, block: bool | None) -> jobs.JobStatus:
    slot.kind = kind
    slot.workdir = str(job.workdir)
    slot.results_loaded = False
    slot.error = ""
    status = update_slot(scene, slot)
    if block is None:
        block = bool(bpy.app.background)
    if block:
        return update_slot(scene, slot, jobs.follow_job(job.workdir))
    ensure_polling()
    return status


def _still_active(slot) -> bool:
    try:
        return jobs.read_status(slot.workdir).active
    except InputError:
        return False


def cancel_scene_job(slot) -> None:
    """Ask the slot's job to checkpoint and stop; the poll escalates to terminating it after a timeout."""
    if not slot.workdir:
        raise StageError("no job to cancel")
    jobs.request_cancel(slot.workdir)
    ensure_polling()


# ---------------------------------------------------------------- polling and reattaching

def _slots(bpy):
    for scene in bpy.data.scenes:
        for getter in _SLOT_GETTERS:
            slot = getter(scene)
            if slot is not None and slot.workdir:
                yield scene, slot


def _needs_update(slot) -> bool:
    return slot.state in jobs.ACTIVE_STATES or (slot.state == "finished" and not slot.results_loaded)


def poll_jobs() -> float | None:
    """Timer callback: update every tracked job's slot; keeps running while a job is active."""
    import bpy

    jobs.reap_children()
    any_active = False
    for scene, slot in _slots(bpy):
        if not _needs_update(slot):
            continue
        try:
            status = jobs.read_status(slot.workdir)
            if status.active and status.cancel_requested:
                jobs.escalate_cancel(slot.workdir)
            update_slot(scene, slot, status)
        except PoIError as exc:
            slot.state, slot.error = "failed", str(exc)[:1000]
            continue
        except Exception as exc:  # noqa: BLE001 -- a broken result loader must not kill the timer
            slot.error = f"{type(exc).__name__}: {exc}"[:1000]
            print(f"PoI: updating job {slot.workdir} failed: {slot.error}")
            continue
        any_active = any_active or status.active
    _tag_redraw(bpy)
    return POLL_INTERVAL_S if any_active else None


def ensure_polling() -> None:
    import bpy

    if not bpy.app.timers.is_registered(poll_jobs):
        bpy.app.timers.register(poll_jobs, first_interval=POLL_INTERVAL_S, persistent=True)


def reattach_jobs(*_args) -> None:
    """``load_post`` handler: pick up jobs recorded in the loaded file (still running or ended meanwhile)."""
    import bpy

    for _scene, slot in _slots(bpy):
        if _needs_update(slot):
            if not Path(slot.workdir).is_dir():
                slot.state, slot.error = "failed", f"{slot.workdir}: job folder is missing"
                continue
            ensure_polling()
            break
    poll_jobs()


def _tag_redraw(bpy) -> None:
    wm = getattr(bpy.context, "window_manager", None)
    for window in getattr(wm, "windows", ()):
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()


_handler = None


def register() -> None:
    """Install the load_post handler (call from the add-on's register)."""
    import bpy

    global _handler
    if _handler is None:
        _handler = bpy.app.handlers.persistent(reattach_jobs)
    if _handler not in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.append(_handler)


def unregister() -> None:
    import bpy

    if _handler is not None and _handler in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(_handler)
    if bpy.app.timers.is_registered(poll_jobs):
        bpy.app.timers.unregister(poll_jobs)
