"""A workspace folder per scene: every stage's output plus ``manifest.json`` of what ran with what.

The folder layout lives here (one place, so every stage and the add-on agree); when a stage counts
as current is decided in :mod:`pipeline.stages.base`.

One lock per workspace (:class:`WorkspaceLock`): an OS file lock on ``.poi.lock`` held by whatever
runs stages there (``run.py``, a batch or Ray task, the add-on's pipeline job) and by the background
jobs it starts (they inherit the locked file, so a job that outlives its command still holds it);
``.poi.lock.json`` says who holds it and what it runs. The OS drops the lock of a dead process, so a
stale lock is simply taken over. Taking it sweeps the temporary files that killed writes left.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import socket
import sys
import threading
import time
from pathlib import Path

from .. import __version__
from ..core.atomic import write_json_atomic
from ..core.errors import InputError, StageError
from .job import inherit_fds, process_alive

try:
    import resource
except ImportError:  # Windows
    resource = None

LOCK_FILE = ".poi.lock"
LOCK_INFO_FILE = ".poi.lock.json"
# The temporary file of an atomic write (pipeline/core/atomic.py: ".<name>.<mkstemp's 8>.<suffix>").
_TEMP_FILE = re.compile(r"^\..+\.[a-z0-9_]{8}\.(tmp|npz|npy|blend)$")


def fingerprint(*parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(json.dumps(p, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


def own_peak_rss_mb() -> float:
    """Peak resident memory of this process (MiB). Linux: ``VmHWM`` of /proc/self/status, which
    starts afresh at exec (``ru_maxrss`` of a job process would include its launcher's peak at
    fork time); elsewhere ``ru_maxrss``."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return round(int(line.split()[1]) / 1024, 1)
    except (OSError, ValueError, IndexError):
        pass
    if resource is None:
        return 0.0
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return round(kb / (1024 * 1024 if sys.platform == "darwin" else 1024), 1)


def peak_rss_mb() -> dict:
    """Peak resident memory of this process and of its waited-for children (MiB)."""
    child_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss if resource is not None else 0
    return {"self": own_peak_rss_mb(), "children": round(child_kb / 1024, 1)}


class Workspace:
    """Paths of one scene's workspace and its manifest.

    ``create=False``: the folder must exist already (``status`` of a workspace only reads it)."""

    def __init__(self, root, create: bool = True):
        self.root = Path(root).resolve()
        if self.root.exists() and not self.root.is_dir():
            raise InputError(self.root, "not a folder: a workspace is a folder (choose another --workspace)")
        if not create:
            if not self.root.is_dir():
                raise InputError(self.root, "no such workspace folder")
            return
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(self.root, f"cannot create the workspace folder ({exc.strerror or exc})") from None

    def lock(self, what: str, request: str = "", **kwargs) -> "WorkspaceLock":
        """The workspace's lock, for ``with ws.lock(...)`` (see :class:`WorkspaceLock`)."""
        return WorkspaceLock(self.root, what, request, **kwargs)

    # Folders and files each stage writes (one place, so every stage and the add-on agree).
    @property
    def capture_dir(self) -> Path:
        return self.root / "capture"

    @property
    def colmap_dir(self) -> Path:
        return self.root / "capture" / "colmap"

    @property
    def gaussians_dir(self) -> Path:
        return self.root / "gaussians"

    @property
    def gaussians_ply(self) -> Path:
        return self.root / "gaussians" / "model.ply"

    @property
    def novel_dir(self) -> Path:
        return self.root / "novel"

    @property
    def novel_colmap_dir(self) -> Path:
        return self.root / "novel" / "colmap"

    @property
    def exr_dir(self) -> Path:
        return self.root / "novel" / "exr"

    @property
    def scr_dir(self) -> Path:
        return self.root / "scr"

    @property
    def eval_dir(self) -> Path:
        return self.root / "eval"

    @property
    def report_dir(self) -> Path:
        return self.root / "report"

    @property
    def blend_path(self) -> Path:
        return self.root / "scene.blend"

    @property
    def manifest_path(self) -> Path:
        return self.root / "manifest.json"

    def read_manifest(self) -> dict:
        try:
            data = json.loads(self.manifest_path.read_text())
        except FileNotFoundError:
            return {"software_version": __version__, "stages": {}}
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError(self.manifest_path, f"unreadable workspace manifest ({exc}); delete it to rerun "
                                                 "every stage") from None
        if not isinstance(data, dict) or not isinstance(data.get("stages", {}), dict):
            raise InputError(self.manifest_path, "not a PoI workspace manifest (expected a table of stages)")
        data.setdefault("stages", {})
        return data

    def update_stage(self, name: str, *, replace: bool = False, **entry) -> None:
        """Merge ``entry`` into the stage's manifest entry (``replace``: start the entry afresh)."""
        m = self.read_manifest()
        m["stages"][name] = {**({} if replace else m["stages"].get(name, {})), **entry}
        m["software_version"] = __version__
        write_json_atomic(self.manifest_path, m)

    def stage_entry(self, name: str) -> dict:
        return self.read_manifest().get("stages", {}).get(name, {})


# ------------------------------------------------------------------------------- workspace lock

# Locks this process holds: root -> [file object, count, info]. Re-entrant within a process (a
# command that runs several pipelines on one workspace, a thread beside it); the fds are handed to
# the background jobs this process starts (:func:`held_lock_fds`).
_HELD: dict[str, list] = {}
_HELD_GUARD = threading.Lock()


def held_lock_fds(workdir) -> tuple[int, ...]:
    """The file descriptor of the held lock of the workspace ``workdir`` (a job's folder) lies in,
    the innermost one (compare/base/ is a workspace inside one): a job launched there inherits it,
    so the lock stays held while the job runs, even after its command has gone."""
    where = Path(workdir).resolve()
    with _HELD_GUARD:
        roots = [root for root in _HELD if where == Path(root) or Path(root) in where.parents]
        return (_HELD[max(roots, key=len)][0].fileno(),) if roots else ()


inherit_fds(held_lock_fds)


def _try_lock(f) -> bool:
    if os.name == "nt":
        import msvcrt

        try:
            f.seek(0)
            msvcrt.locking(f.fileno(), msvcrt.LK_NBLCK, 1)
            return True
        except OSError:
            return False
    import fcntl

    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False
    except OSError as exc:  # a file system without locks: say so rather than run unprotected
        raise InputError(f.name, f"cannot lock the workspace ({exc.strerror or exc})") from None


def _unlock(f) -> None:
    if os.name == "nt":
        import msvcrt

        with contextlib.suppress(OSError):
            f.seek(0)
            msvcrt.locking(f.fileno(), msvcrt.LK_UNLCK, 1)
    f.close()  # flock: closing the last descriptor of this open file drops the lock


def _pid_alive(pid) -> bool:
    return bool(pid) and process_alive(int(pid))


def read_lock_info(root) -> dict:
    """What ``.poi.lock.json`` says about the lock's holder ({} when nothing is recorded)."""
    try:
        data = json.loads((Path(root) / LOCK_INFO_FILE).read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def describe_holder(root, info: dict) -> str:
    """The holder in words: its command and pid, and the background job it is running."""
    text = f"{info.get('what') or 'a pipeline run'} (pid {info.get('pid', '?')}"
    text += f" on {info['host']})" if info.get("host") and info.get("host") != socket.gethostname() else ")"
    if not _pid_alive(info.get("pid")) and info.get("host") in (None, socket.gethostname()):
        text += " (gone)"
    if info.get("stage"):
        text += f", stage '{info['stage']}'"
    if info.get("job"):
        text += f" in job {info['job']}"
        if info.get("job_pid"):
            text += f" (pid {info['job_pid']})"
    return text


class WorkspaceLock:
    """``with WorkspaceLock(root, what, request):`` runs while no one else runs stages in ``root``.

    ``what``: what the holder runs, in words (``run.py gaussians``); ``request``: a fingerprint of
    what it asks for (its stages and settings). When another process holds the lock and asked for
    the same ``request``, this one attaches: it says so, waits for that run to end (``follow``
    is called about every ``poll_s`` while it waits, e.g. to print the running job's progress),
    then takes the lock and goes on (the stages the other run made are current by then). Otherwise
    it refuses with a :class:`StageError` naming the holder, its pid and what it runs.
    ``attach=False`` always refuses."""

    def __init__(self, root, what: str, request: str = "", *, attach: bool = True, log=print,
                 follow=None, poll_s: float = 0.5):
        self.root = Path(root).resolve()
        self.what, self.request = what, request
        self.attach, self.log, self.follow, self.poll_s = attach, log, follow, poll_s
        self.attached = False

    def __enter__(self) -> "WorkspaceLock":
        key = str(self.root)
        with _HELD_GUARD:
            if key in _HELD:
                _HELD[key][1] += 1
                return self
        f = self._open()
        try:
            if not _try_lock(f):
                self._busy(f)
        except BaseException:
            f.close()
            raise
        info = {"pid": os.getpid(), "host": socket.gethostname(), "what": self.what, "request": self.request,
                "since": time.time()}
        with _HELD_GUARD:
            _HELD[key] = [f, 1, info]
        self._write_info(info)
        sweep_temp_files(self.root)
        return self

    def __exit__(self, *exc) -> None:
        key = str(self.root)
        with _HELD_GUARD:
            entry = _HELD.get(key)
            if entry is None:
                return
            entry[1] -= 1
            if entry[1] > 0:
                return
            del _HELD[key]
        _unlock(entry[0])

    def _open(self):
        path = self.root / LOCK_FILE
        try:
            return open(path, "a+b")
        except OSError as exc:
            raise InputError(self.root, f"cannot write in the workspace ({exc.strerror or exc}): "
                                        "a workspace must be writable") from None

    def _write_info(self, info: dict) -> None:
        try:
            write_json_atomic(self.root / LOCK_INFO_FILE, info, durable=False)
        except OSError as exc:
            raise InputError(self.root / LOCK_INFO_FILE,
                             f"cannot write in the workspace ({exc.strerror or exc})") from None

    def _busy(self, f) -> None:
        info = self._holder_info()
        if not (self.attach and self.request and info.get("request") == self.request):
            raise StageError(f"{self.root}: busy: {describe_holder(self.root, info)} is running there with other "
                             f"settings or stages; wait for it to end (or cancel it) and run again")
        self.attached = True
        self.log(f"[workspace] attaching to the running {describe_holder(self.root, info)}: it asked for the same")
        while True:
            if self.follow is not None:
                self.follow(self.root, read_lock_info(self.root))
            if _try_lock(f):
                return
            time.sleep(self.poll_s)

    def _holder_info(self, wait_s: float = 5.0) -> dict:
        """The holder's info; a holder that has just taken the lock may not have written it yet."""
        deadline = time.monotonic() + wait_s
        while True:
            info = read_lock_info(self.root)
            fresh = info and (_pid_alive(info.get("pid")) or _pid_alive(info.get("job_pid"))
                              or info.get("host") != socket.gethostname())
            if fresh or time.monotonic() >= deadline:
                return info
            time.sleep(0.1)


def note_lock_job(root, **fields) -> None:
    """Record in the held lock's info what it runs now (``stage``, ``job``, ``job_pid``)."""
    key = str(Path(root).resolve())
    with _HELD_GUARD:
        entry = _HELD.get(key)
        if entry is None:
            return
        entry[2].update(fields)
        info = dict(entry[2])
    with contextlib.suppress(OSError):
        write_json_atomic(Path(key) / LOCK_INFO_FILE, info, durable=False)


# A temporary file modified this recently may belong to a write still going on (a run of the
# enclosing workspace writes into compare/base/ under its own lock): left for the next sweep.
SWEEP_MIN_AGE_S = 30.0


def sweep_temp_files(root, min_age_s: float = SWEEP_MIN_AGE_S) -> list[str]:
    """Remove the temporary files that killed atomic writes left in the workspace (run while its
    lock is held, so that no writer of this workspace is running); returns their paths."""
    removed, now = [], time.time()
    for dirpath, dirnames, filenames in os.walk(root):
        if dirpath != str(root) and LOCK_FILE in filenames:  # a workspace inside (compare/, ablation/): its own lock
            dirnames[:] = []
            continue
        for name in filenames:
            if _TEMP_FILE.match(name):
                path = os.path.join(dirpath, name)
                with contextlib.suppress(OSError):
                    if now - os.stat(path).st_mtime >= min_age_s:
                        os.remove(path)
                        removed.append(path)
    return removed


def refuse_if_busy(root, request: str = "") -> None:
    """Raise the lock's refusal when another process runs stages in ``root`` (for a launcher that
    starts the work elsewhere, such as the add-on's job): unless it runs ``request`` (then the
    job started will attach to it). Nothing is held afterwards."""
    root = Path(root).resolve()
    if not (root / LOCK_FILE).exists():
        return
    key = str(root)
    with _HELD_GUARD:
        if key in _HELD:
            return
    f = WorkspaceLock(root, "a check", request, attach=False)._open()
    try:
        if not _try_lock(f):
            info = WorkspaceLock(root, "a check")._holder_info()
            if not request or info.get("request") != request:
                raise StageError(f"{root}: busy: {describe_holder(root, info)} is running there; wait for it "
                                 "to end (or cancel it) and run again")
    finally:
        _unlock(f)
