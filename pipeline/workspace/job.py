"""Background jobs: a file protocol in a work folder, a detached launcher and a monitor (bpy-free).

A job is one child process (``pipeline/runner/job_worker.py WORKDIR``, the job process's entry) that
runs one registered job kind (``JOB_KINDS``) with JSON parameters. Everything about it lives in its
work folder, so any reader (the add-on, a re-opened .blend, ``blender -b``, a terminal) can attach at any time:

``job.json``        what to run: kind, params, python, run count (written by the launcher)
``launch.json``     pid, process identity and host of the latest run (written by the launcher)
``status.json``     latest state, step/total, metrics, elapsed, ETA, result or error
                    (rewritten atomically by the worker)
``progress.jsonl``  append-only history, one JSON object per line: ``{"type": "start"|"progress"|
                    "log"|"end", "time": ..., ...}``
``log.txt``         the child's stdout and stderr (tracebacks included)
``cancel.json``     cancel request (written by any reader; the job saves a checkpoint and stops)

States: ``starting``, ``running`` (active), ``finished``, ``cancelled``, ``failed`` (final).
A run whose process is gone without a final status is reported as ``failed`` (or ``cancelled``
when a cancel request had escalated to terminating it).

Job kinds implement ``run_job(params, reporter) -> dict``; the reporter offers
``progress(step, total, **metrics)``, ``log(message)``, ``should_stop()`` and ``workdir``.
A job that sees ``should_stop()`` saves a checkpoint in its workdir and returns
``{"status": "cancelled"}``; started again with :func:`resume_job` it continues from there.
"""
from __future__ import annotations

import datetime
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ..core.atomic import write_json_atomic
from ..core.errors import InputError, StageError

# Job kind -> "module:function", imported by the job process's entry (pipeline/runner/job_worker.py,
# which ranks above every module named here; tests/test_layout.py holds that). A module named
# "pipeline.x" is resolved inside this package, so the registry also works inside the installed
# extension (bl_ext.<repo>.poi_filter.pipeline).
JOB_KINDS = {
    "scr_train": "pipeline.scr.train:run_job",
    "gaussian_train": "pipeline.gaussians.train:run_job",
    "count_test": "pipeline.workspace.job:_count_test_job",
    "stage": "pipeline.stages:run_stage_job",  # the torch part of a pipeline stage (pipeline/stages/)
    "fisher_views": "pipeline.views.sampling:run_fisher_job",
    "pipeline": "pipeline.stages:run_pipeline_job",  # several stages for the add-on (pipeline/blender/pipeline_job.py)
}

ACTIVE_STATES = ("starting", "running")
FINAL_STATES = ("finished", "cancelled", "failed")

JOB_FILE = "job.json"
LAUNCH_FILE = "launch.json"
STATUS_FILE = "status.json"
PROGRESS_FILE = "progress.jsonl"
LOG_FILE = "log.txt"
CANCEL_FILE = "cancel.json"

# The job process runs the entry point beside the command line (a path to launch, not an import).
WORKER_SCRIPT = Path(__file__).parent.parent / "runner" / "job_worker.py"
ADDON_DIR = Path(__file__).resolve().parents[2]

# Cancel escalation: cancel request, then SIGTERM after CANCEL_GRACE_S, then SIGKILL after
# another CANCEL_TERMINATE_S.
CANCEL_GRACE_S = 30.0
CANCEL_TERMINATE_S = 10.0

# Children launched by this process, so that they can be reaped (no zombies) and their exit code read.
_LAUNCHED: dict[int, subprocess.Popen] = {}


# ---------------------------------------------------------------- small file helpers

def write_job_json(path, obj, durable: bool = True) -> None:
    """Write ``obj`` to ``path`` in the job files' format (indent 1, keys in order, numpy values as
    lists) through :func:`pipeline.core.atomic.write_json_atomic`.

    ``durable`` also flushes the data to disk first (checkpoints); status updates skip that.
    """
    write_json_atomic(path, obj, indent=1, sort_keys=False, default=_json_default, durable=durable)


def read_json(path) -> dict | None:
    """The JSON object in ``path``; None when the file does not exist."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(path, f"not valid JSON ({exc})") from None


def _json_default(value):
    # numpy scalars and arrays, Paths: what metrics and results typically contain.
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    return str(value)


def _append_line(path: Path, obj: dict) -> None:
    line = json.dumps(obj, default=_json_default) + "\n"
    with open(path, "a", encoding="utf-8") as f:
        f.write(line)


def _now_iso() -> str:
    return datetime.datetime.now().astimezone().isoformat(timespec="seconds")


def format_duration(seconds) -> str:
    if seconds is None:
        return "?"
    seconds = int(round(max(0.0, float(seconds))))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}"


# ---------------------------------------------------------------- processes

def process_identity(pid: int) -> str | None:
    """A token that changes when ``pid`` is reused (Linux: the process start time); None elsewhere."""
    try:
        with open(f"/proc/{int(pid)}/stat", "rb") as f:
            stat = f.read().decode("ascii", "replace")
    except OSError:
        return None
    fields = stat[stat.rfind(")") + 2:].split()
    return fields[19] if len(fields) > 19 else None


# Who hands a launched job file descriptors to keep (``provider(workdir) -> fds``): the workspace
# lock registers itself (pipeline/workspace/workspace.py), so that this module needs nothing of it.
_INHERITED_FDS: list = []


def inherit_fds(provider) -> None:
    """Every job launched from now on also inherits the descriptors ``provider(workdir)`` names."""
    _INHERITED_FDS.append(provider)


def process_alive(pid: int | None, identity: str | None = None) -> bool:
    """Whether process ``pid`` (with the recorded ``identity``, if any) still runs."""
    if not pid:
        return False
    pid = int(pid)
    proc = _LAUNCHED.get(pid)
    if proc is not None:
        return proc.poll() is None
    stat_path = f"/proc/{pid}/stat"
    if os.path.isdir("/proc/self"):
        try:
            with open(stat_path, "rb") as f:
                stat = f.read().decode("ascii", "replace")
        except OSError:
            return False
        fields = stat[stat.rfind(")") + 2:].split()
        if fields and fields[0] in ("Z", "X"):  # exited, not yet reaped
            return False
        return identity is None or len(fields) <= 19 or fields[19] == identity
    if os.name == "nt":
        return _windows_process_alive(pid)
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def reap_children() -> None:
    """Collect the exit status of ended children launched here (no zombies); cheap, non-blocking."""
    for proc in list(_LAUNCHED.values()):
        proc.poll()


def _windows_process_alive(pid: int) -> bool:
    import ctypes

    PROCESS_QUERY_LIMITED_INFORMATION, STILL_ACTIVE = 0x1000, 259
    kernel32 = ctypes.windll.kernel32
    handle = kernel32.OpenProcess(PROCESS_QUERY_LIMITED_INFORMATION, False, pid)
    if not handle:
        return False
    try:
        code = ctypes.c_ulong()
        kernel32.GetExitCodeProcess(handle, ctypes.byref(code))
        return code.value == STILL_ACTIVE
    finally:
        kernel32.CloseHandle(handle)


def _signal_process(pid: int, sig) -> None:
    """Send ``sig`` to the job's process group (it leads its own session) or to the process."""
    try:
        if os.name != "nt" and os.getpgid(pid) == pid:
            os.killpg(pid, sig)
        else:
            os.kill(pid, sig)
    except ProcessLookupError:
        pass


def _has_module(python: str, module: str) -> bool:
    code = f"import importlib.util, sys; sys.exit(importlib.util.find_spec({module!r}) is None)"
    try:
        done = subprocess.run([python, "-c", code], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return done.returncode == 0


def _venv_python(folder: Path) -> Path:
    return folder / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def find_job_python(preferred: str = "", addon_dir=None, module: str = "torch",
                    preferred_source: str = "add-on preference 'Job Python'") -> str:
    """The Python interpreter for background jobs.

    Order: ``preferred`` (the add-on preference, or headless the setting ``job.python``: named by
    ``preferred_source`` in errors), ``$POI_PYTHON``, a ``.venv`` beside the add-on, then
    ``sys.executable``. An interpreter that was asked for explicitly (preference or
    environment) must exist and have ``module``; otherwise the first candidate with ``module`` wins.
    """
    addon_dir = Path(addon_dir) if addon_dir is not None else ADDON_DIR
    for source, path in ((preferred_source, preferred), ("$POI_PYTHON", os.environ.get("POI_PYTHON", ""))):
        if not path:
            continue
        path = os.path.abspath(os.path.expanduser(path))
        if not os.path.isfile(path):
            raise InputError(path, f"{source}: no such Python interpreter")
        if not _has_module(path, module):
            raise InputError(path, f"{source}: {module} cannot be imported by this Python; install it there "
                                   f"(pip install -r requirements.txt) or choose another interpreter")
        return path
    tried = []
    for source, path in (("a .venv beside the add-on", _venv_python(addon_dir / ".venv")), ("Blender's Python", Path(sys.executable))):
        if path.is_file() and _has_module(str(path), module):
            return str(path)
        tried.append(f"{source} ({path})")
    raise StageError(f"no Python with {module} found (tried {', '.join(tried)}): set the {preferred_source} "
                     f"or $POI_PYTHON to an interpreter that has {module}")


# ---------------------------------------------------------------- status

@dataclass
class JobStatus:
    """What a reader knows about a job: from status.json, checked against the live process."""

    workdir: Path
    kind: str = ""
    state: str = "starting"
    pid: int | None = None
    host: str = ""
    run: int = 1
    step: int = 0
    total: int = 0
    metrics: dict = field(default_factory=dict)
    elapsed: float | None = None
    eta: float | None = None
    message: str = ""
    error: str = ""
    traceback: str = ""
    result: dict | None = None
    cancel_requested: bool = False

    @property
    def active(self) -> bool:
        return self.state in ACTIVE_STATES

    @property
    def fraction(self) -> float:
        return min(1.0, self.step / self.total) if self.total else 0.0

    def summary(self) -> str:
        """One line for a status bar or a terminal."""
        text = f"{self.kind} {self.state}"
        if self.total:
            text += f" {self.step}/{self.total} ({100 * self.fraction:.0f}%)"
        if self.metrics:
            text += " " + " ".join(f"{k}={_format_metric(v)}" for k, v in self.metrics.items())
        if self.active and self.eta is not None:
            text += f" ETA {format_duration(self.eta)}"
        if self.error:
            text += f": {self.error}"
        return text


def _format_metric(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _log_tail(workdir: Path, lines: int = 30) -> str:
    try:
        with open(workdir / LOG_FILE, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 16384))
            text = f.read().decode("utf-8", "replace")
    except OSError:
        return ""
    return "\n".join(text.splitlines()[-lines:])


def read_status(workdir) -> JobStatus:
    """The job's state; a run whose process is gone without a final status counts as failed."""
    workdir = Path(workdir).resolve()
    job = read_json(workdir / JOB_FILE)
    if job is None:
        raise InputError(workdir / JOB_FILE, "no job in this folder (job.json missing)")
    for attempt in range(2):
        raw = read_json(workdir / STATUS_FILE) or {}
        launch = read_json(workdir / LAUNCH_FILE) or {}
        status = _status_from_dict(workdir, job, raw, launch)
        if not status.active or status.host != socket.gethostname() or status.pid is None:
            return status
        if process_alive(status.pid, raw.get("identity") or launch.get("identity")):
            return status
        # Gone: it may have written its final status just now, so read once more.
    return _gone_without_final_status(status, workdir)


def _status_from_dict(workdir: Path, job: dict, raw: dict, launch: dict) -> JobStatus:
    run = int(job.get("runs", 1))
    if raw.get("run") == run and raw.get("pid"):
        pid = raw["pid"]
    elif launch.get("run") == run:
        pid = launch.get("pid")
    else:
        pid = None  # the launcher has not recorded this run's process yet
    return JobStatus(
        workdir=workdir,
        kind=job.get("kind", ""),
        state=raw.get("state", "starting"),
        pid=pid,
        host=raw.get("host") or launch.get("host", ""),
        run=run,
        step=int(raw.get("step", 0)),
        total=int(raw.get("total", 0)),
        metrics=dict(raw.get("metrics", {})),
        elapsed=raw.get("elapsed"),
        eta=raw.get("eta"),
        message=raw.get("message", ""),
        error=raw.get("error", ""),
        traceback=raw.get("traceback", ""),
        result=raw.get("result"),
        cancel_requested=(workdir / CANCEL_FILE).exists(),
    )


def _gone_without_final_status(status: JobStatus, workdir: Path) -> JobStatus:
    proc = _LAUNCHED.get(status.pid)
    code = proc.returncode if proc is not None else None
    how = ""
    if code is not None and code < 0:
        try:
            how = f" (killed by {signal.Signals(-code).name})"
        except ValueError:
            how = f" (killed by signal {-code})"
    elif code is not None:
        how = f" (exit code {code})"
    cancel = read_json(workdir / CANCEL_FILE)
    status.traceback = status.traceback or _log_tail(workdir)
    if cancel is not None and cancel.get("terminated_at"):
        status.state = "cancelled"
        status.error = f"process {status.pid} was terminated after a cancel request{how}; the last checkpoint may be older"
    else:
        status.state = "failed"
        status.error = f"process {status.pid} ended without a final status{how}: it crashed or was killed; see {workdir / LOG_FILE}"
    return status


def read_progress(workdir, offset: int = 0) -> tuple[list[dict], int]:
    """Complete events of ``progress.jsonl`` from byte ``offset`` on, and the offset after them."""
    path = Path(workdir) / PROGRESS_FILE
    try:
        with open(path, "rb") as f:
            f.seek(offset)
            data = f.read()
    except FileNotFoundError:
        return [], offset
    end = data.rfind(b"\n") + 1  # a line still being written is left for the next call
    events = []
    for line in data[:end].splitlines():
        if line.strip():
            try:
                events.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return events, offset + end


# ---------------------------------------------------------------- the reporter (child side)

class JobReporter:
    """What a running job uses to report progress and to learn about cancel requests.

    ``progress`` appends to progress.jsonl at once; status.json is rewritten by a background
    thread at most every STATUS_INTERVAL_S (a rename costs milliseconds on some file systems),
    and at once for logs and the final state.
    """

    STATUS_INTERVAL_S = 0.25

    def __init__(self, workdir, kind: str = "", run: int = 1):
        self.workdir = Path(workdir)
        self.kind = kind
        self.run = run
        self._started = time.monotonic()
        self._first_progress: tuple[float, int] | None = None
        self._stop_requested = False
        self._lock = threading.RLock()  # RLock: the SIGTERM handler may log while the main thread writes
        self._dirty = False
        self._flusher: threading.Thread | None = None
        self._ended = threading.Event()
        self._status = {"state": "running", "kind": kind, "run": run, "pid": os.getpid(),
                        "identity": process_identity(os.getpid()), "host": socket.gethostname(),
                        "started_at": _now_iso(), "step": 0, "total": 0, "metrics": {},
                        "elapsed": 0.0, "eta": None, "message": ""}

    # -- contract used by job kinds
    def progress(self, step: int, total: int, **metrics) -> None:
        now = time.monotonic()
        step, total = int(step), int(total)
        if self._first_progress is None:
            self._first_progress = (now, step)
        t0, s0 = self._first_progress
        eta = (now - t0) / (step - s0) * max(0, total - step) if step > s0 else None
        elapsed = now - self._started
        _append_line(self.workdir / PROGRESS_FILE, {"type": "progress", "time": time.time(), "step": step,
                                                    "total": total, "elapsed": elapsed, "eta": eta, **metrics})
        with self._lock:
            self._status.update(step=step, total=total, metrics=dict(metrics), elapsed=elapsed, eta=eta)
            self._dirty = True
        self._ensure_flusher()

    def log(self, message: str) -> None:
        message = str(message)
        print(message, flush=True)
        _append_line(self.workdir / PROGRESS_FILE, {"type": "log", "time": time.time(), "message": message})
        with self._lock:
            self._status["message"] = message
            self._write_status()

    def should_stop(self) -> bool:
        if not self._stop_requested and (self.workdir / CANCEL_FILE).exists():
            self._stop_requested = True
        return self._stop_requested

    # -- used by the worker
    def request_stop(self) -> None:
        self._stop_requested = True

    def start(self) -> None:
        _append_line(self.workdir / PROGRESS_FILE, {"type": "start", "time": time.time(), "kind": self.kind,
                                                    "run": self.run, "pid": os.getpid()})
        with self._lock:
            self._write_status()

    def finish(self, state: str, **extra) -> None:
        self._ended.set()
        if self._flusher is not None:
            self._flusher.join(timeout=5)
        with self._lock:
            self._status.update(state=state, elapsed=time.monotonic() - self._started, eta=None,
                                ended_at=_now_iso(), **extra)
            self._write_status()
        _append_line(self.workdir / PROGRESS_FILE, {"type": "end", "time": time.time(), "state": state,
                                                    **{k: v for k, v in extra.items() if k != "traceback"}})

    def _ensure_flusher(self) -> None:
        if self._flusher is None:
            self._flusher = threading.Thread(target=self._flush_loop, name="poi-job-status", daemon=True)
            self._flusher.start()

    def _flush_loop(self) -> None:
        while not self._ended.wait(self.STATUS_INTERVAL_S):
            with self._lock:
                if self._dirty:
                    self._write_status()

    def _write_status(self) -> None:
        self._status["updated_at"] = _now_iso()
        self._dirty = False
        running = self._status["state"] == "running"
        try:
            write_job_json(self.workdir / STATUS_FILE, self._status, durable=not running)
        except OSError:
            if not running:
                raise
            # A missed intermediate update is harmless (the next one replaces it); never fail the job for it.


# ---------------------------------------------------------------- launcher

@dataclass
class Job:
    """A job launched (or attached to) by this process."""

    workdir: Path
    pid: int | None = None

    def status(self) -> JobStatus:
        return read_status(self.workdir)

    def wait(self, **kwargs) -> JobStatus:
        return wait_job(self.workdir, **kwargs)

    def cancel(self) -> None:
        request_cancel(self.workdir)


def start_job(kind: str, params: dict, workdir, python: str | None = None) -> Job:
    """Launch ``kind`` with ``params`` in a new, empty (or not yet existing) ``workdir``.

    The child runs detached (its own session), so it survives the launcher. ``python`` defaults to
    :func:`find_job_python`.
    """
    if kind not in JOB_KINDS:
        raise StageError(f"unknown job kind {kind!r}; known kinds: {', '.join(sorted(JOB_KINDS))}")
    workdir = Path(workdir).resolve()
    if (workdir / JOB_FILE).exists():
        raise InputError(workdir, "already holds a job; resume it or choose another folder")
    try:
        json.dumps(params)
    except (TypeError, ValueError) as exc:
        raise InputError(workdir / JOB_FILE, f"job parameters are not JSON ({exc})") from None
    workdir.mkdir(parents=True, exist_ok=True)
    python = python or find_job_python()
    write_job_json(workdir / JOB_FILE, {"kind": kind, "params": params, "python": python,
                                           "created_at": _now_iso(), "runs": 0})
    return _launch(workdir, python)


def resume_job(workdir, python: str | None = None) -> Job:
    """Start the job in ``workdir`` again (after a cancel or a failure); it resumes from its checkpoint."""
    workdir = Path(workdir).resolve()
    status = read_status(workdir)
    if status.active:
        raise StageError(f"{workdir}: the job is still {status.state} (pid {status.pid})")
    if status.state == "finished":
        raise StageError(f"{workdir}: the job has already finished")
    job = read_json(workdir / JOB_FILE)
    return _launch(workdir, python or job.get("python") or find_job_python())


def _launch(workdir: Path, python: str) -> Job:
    if not os.path.isfile(python):
        raise InputError(python, "no such Python interpreter for the background job")
    job = read_json(workdir / JOB_FILE)
    run = int(job.get("runs", 0)) + 1
    job.update(runs=run, python=python)
    write_job_json(workdir / JOB_FILE, job)
    try:
        os.unlink(workdir / CANCEL_FILE)
    except FileNotFoundError:
        pass
    write_job_json(workdir / STATUS_FILE, {"state": "starting", "kind": job["kind"], "run": run,
                                              "updated_at": _now_iso()})
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    kwargs: dict = {}
    if os.name == "nt":
        kwargs["creationflags"] = subprocess.CREATE_NEW_PROCESS_GROUP | subprocess.DETACHED_PROCESS
    else:
        kwargs["start_new_session"] = True
        # The workspace lock held here: the job holds it too while it runs (pipeline/workspace/workspace.py).
        kwargs["pass_fds"] = tuple(fd for provider in _INHERITED_FDS for fd in provider(workdir))
    with open(workdir / LOG_FILE, "ab") as log:
        log.write(f"--- run {run} of {job['kind']} at {_now_iso()} with {python}\n".encode())
        log.flush()
        try:
            proc = subprocess.Popen([python, str(WORKER_SCRIPT), str(workdir)], cwd=workdir, env=env,
                                    stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                    close_fds=True, **kwargs)
        except OSError as exc:
            write_job_json(workdir / STATUS_FILE, {"state": "failed", "kind": job["kind"], "run": run,
                                                      "error": f"cannot start {python}: {exc}"})
            raise StageError(f"cannot start the background job with {python}: {exc}") from None
    _LAUNCHED[proc.pid] = proc
    write_job_json(workdir / LAUNCH_FILE, {"pid": proc.pid, "identity": process_identity(proc.pid),
                                              "host": socket.gethostname(), "run": run, "python": python,
                                              "launched_at": _now_iso()})
    return Job(workdir, proc.pid)


# ---------------------------------------------------------------- cancel

def request_cancel(workdir) -> None:
    """Ask the job to save a checkpoint and stop (it polls ``reporter.should_stop()``)."""
    workdir = Path(workdir)
    if read_json(workdir / CANCEL_FILE) is None:
        write_job_json(workdir / CANCEL_FILE, {"requested_at": time.time()})


def escalate_cancel(workdir, grace_s: float = CANCEL_GRACE_S, terminate_s: float = CANCEL_TERMINATE_S) -> str:
    """One non-blocking step of cancelling: SIGTERM once ``grace_s`` passed, SIGKILL ``terminate_s`` later.

    Returns what was done: ``"waiting"``, ``"terminated"``, ``"killed"`` or ``"ended"``.
    """
    workdir = Path(workdir)
    cancel = read_json(workdir / CANCEL_FILE)
    status = read_status(workdir)
    if cancel is None or not status.active or status.pid is None:
        return "ended" if not status.active else "waiting"
    waited = time.time() - float(cancel["requested_at"])
    if waited < grace_s:
        return "waiting"
    if "terminated_at" not in cancel:
        cancel["terminated_at"] = time.time()
        write_job_json(workdir / CANCEL_FILE, cancel)
        _signal_process(status.pid, signal.SIGTERM)
        return "terminated"
    if time.time() - float(cancel["terminated_at"]) >= terminate_s:
        _signal_process(status.pid, getattr(signal, "SIGKILL", signal.SIGTERM))
        return "killed"
    return "waiting"


def cancel_job(workdir, grace_s: float = CANCEL_GRACE_S, terminate_s: float = CANCEL_TERMINATE_S,
               on_event: Callable | None = None) -> JobStatus:
    """Request a cancel and wait for the job to stop, terminating it after the timeouts."""
    request_cancel(workdir)
    return wait_job(workdir, on_event=on_event, grace_s=grace_s, terminate_s=terminate_s)


# ---------------------------------------------------------------- waiting (headless path)

def wait_job(workdir, on_event: Callable | None = None, poll_s: float = 0.2, timeout: float | None = None,
             grace_s: float = CANCEL_GRACE_S, terminate_s: float = CANCEL_TERMINATE_S) -> JobStatus:
    """Block until the job ends; ``on_event`` gets each progress.jsonl event (history first).

    Waits on the child process itself when this process launched it (timers do not run under
    ``blender -b``), otherwise polls its pid. Honours cancel requests with escalation. With
    ``timeout``, returns the (still active) status when it passes.
    """
    workdir = Path(workdir).resolve()
    deadline = None if timeout is None else time.monotonic() + timeout
    offset = 0
    while True:
        events, offset = read_progress(workdir, offset)
        if on_event is not None:
            for event in events:
                on_event(event)
        status = read_status(workdir)
        if not status.active:
            proc = _LAUNCHED.get(status.pid) if status.pid else None
            if proc is not None:  # let it finish exiting, and reap it
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    pass
            events, offset = read_progress(workdir, offset)
            if on_event is not None:
                for event in events:
                    on_event(event)
            return status
        if deadline is not None and time.monotonic() >= deadline:
            return status
        if status.cancel_requested:
            escalate_cancel(workdir, grace_s, terminate_s)
        proc = _LAUNCHED.get(status.pid) if status.pid else None
        if proc is not None:
            try:
                proc.wait(timeout=poll_s)
            except subprocess.TimeoutExpired:
                pass
        else:
            time.sleep(poll_s)


class ProgressPrinter:
    """Prints job events: a tqdm bar on a terminal, plain throttled lines otherwise."""

    def __init__(self, stream=None, label: str = "", min_interval_s: float = 1.0):
        self.stream = stream or sys.stdout
        self.label = label
        self.min_interval_s = min_interval_s
        self._last_line = 0.0
        self._bar = None
        self._use_bar = False
        try:
            if self.stream.isatty():
                import tqdm  # noqa: F401  (not in Blender's own Python: plain lines then)

                self._use_bar = True
        except (ImportError, AttributeError, ValueError):
            self._use_bar = False

    def __call__(self, event: dict) -> None:
        kind = event.get("type")
        if kind == "progress":
            self._progress(event)
        elif kind == "log":
            self._write(f"{self.label}: {event.get('message', '')}" if self.label else str(event.get("message", "")))
        elif kind == "start":
            self.label = self.label or event.get("kind", "")
            self._write(f"{self.label}: run {event.get('run')} started (pid {event.get('pid')})")
        elif kind == "end":
            self.close()
            extra = f": {event['error']}" if event.get("error") else ""
            self._write(f"{self.label}: {event.get('state')}{extra}")

    def _progress(self, event: dict) -> None:
        step, total = int(event.get("step", 0)), int(event.get("total", 0))
        metrics = {k: v for k, v in event.items() if k not in ("type", "time", "step", "total", "elapsed", "eta")}
        if self._use_bar:
            from tqdm import tqdm

            if self._bar is None:
                self._bar = tqdm(total=total, desc=self.label or None, file=self.stream, dynamic_ncols=True)
            self._bar.total = total
            self._bar.n = step
            self._bar.set_postfix({k: _format_metric(v) for k, v in metrics.items()}, refresh=False)
            self._bar.refresh()
            return
        now = time.monotonic()
        if now - self._last_line < self.min_interval_s and step < total:
            return
        self._last_line = now
        text = " ".join(f"{k}={_format_metric(v)}" for k, v in metrics.items())
        pct = f" ({100 * step / total:.0f}%)" if total else ""
        self._write(f"{self.label} {step}/{total}{pct} {text} elapsed {format_duration(event.get('elapsed'))} "
                    f"ETA {format_duration(event.get('eta'))}".strip())

    def _write(self, text: str) -> None:
        if self._bar is not None:
            self._bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def follow_job(workdir, stream=None) -> JobStatus:
    """Block until the job ends while printing its progress; Ctrl-C cancels it (checkpoint kept)."""
    printer = ProgressPrinter(stream)
    try:
        try:
            status = wait_job(workdir, on_event=printer)
        except KeyboardInterrupt:
            printer._write("interrupted: cancelling the job (it saves a checkpoint) ...")
            status = cancel_job(workdir, on_event=printer)
    finally:
        printer.close()
    if status.state == "failed" and status.traceback:
        print(status.traceback, file=printer.stream, flush=True)
    return status


def run_job_blocking(kind: str, params: dict, workdir, python: str | None = None, stream=None) -> JobStatus:
    """Headless path (jobs, ``blender -b``): launch a job, print its progress, return its final status."""
    start_job(kind, params, workdir, python)
    return follow_job(workdir, stream)


# ---------------------------------------------------------------- built-in test job

def _count_test_job(params: dict, reporter) -> dict:
    """Deterministic job for tests: sums i*i for i = 1..steps, one step per ``step_seconds``.

    Checkpoints after every step (count_checkpoint.json, atomic), stops on cancel and resumes from
    the checkpoint; ``fail_at`` raises at that step.
    """
    total = int(params.get("steps", 10))
    step_seconds = float(params.get("step_seconds", 0.05))
    fail_at = params.get("fail_at")
    checkpoint = reporter.workdir / "count_checkpoint.json"
    state = read_json(checkpoint) or {"step": 0, "sum_of_squares": 0}
    resumed_from = int(state["step"])
    if resumed_from:
        reporter.log(f"resuming from step {resumed_from}")
    while state["step"] < total:
        if reporter.should_stop():
            write_job_json(checkpoint, state)
            reporter.log(f"cancelled at step {state['step']}; checkpoint saved")
            return {"status": "cancelled", "step": state["step"]}
        time.sleep(step_seconds)
        step = state["step"] + 1
        if fail_at is not None and step == int(fail_at):
            raise RuntimeError(f"count_test failed on purpose at step {step}")
        state = {"step": step, "sum_of_squares": state["sum_of_squares"] + step * step}
        write_job_json(checkpoint, state)
        reporter.progress(step, total, loss=1.0 / step, poi_fraction=1.0 - step / (2.0 * total))
    return {"status": "finished", "steps": total, "sum_of_squares": state["sum_of_squares"],
            "resumed_from": resumed_from}
