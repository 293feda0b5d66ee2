"""Entry point of a background job process: ``python pipeline/runner/job_worker.py WORKDIR``.

Also runs as ``python -m pipeline.runner.job_worker WORKDIR``. Reads ``WORKDIR/job.json``, runs the
registered job kind (:data:`pipeline.workspace.job.JOB_KINDS`, imported here: every module it names
ranks below this entry point) with a :class:`pipeline.workspace.job.JobReporter`, hands the stages the
Blender adapters (:func:`pipeline.blender.adapters.install`), and writes the final status
(``finished``, ``cancelled`` or ``failed`` with the traceback). SIGTERM asks the job to stop at
its next ``should_stop()`` check; a second SIGTERM ends the process.
"""
from __future__ import annotations

import importlib
import os
import signal
import sys
import traceback
from pathlib import Path
from typing import Callable


def _die_with_launcher() -> None:
    """Under a Ray task (``POI_JOB_DIE_WITH_PARENT`` = the task's pid, set by
    ``pipeline/runner/engine_ray.py``): end with the process that launched this job (Linux:
    PR_SET_PDEATHSIG), so that a job never outlives a lost task nor runs beside its retry. Elsewhere
    a job is detached on purpose (it survives Blender). Not passed on to this job's own children."""
    launcher = os.environ.pop("POI_JOB_DIE_WITH_PARENT", "")
    if not launcher or not sys.platform.startswith("linux"):
        return
    import ctypes

    ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
    if str(os.getppid()) != launcher:  # the launcher was already gone
        os._exit(1)


def _as_package_module():
    """Run as a script: this very file imported as a module of the package that holds it
    (pipeline/runner, under its folder names), so that its relative imports work; the folder itself
    is kept off sys.path so that its modules cannot shadow top-level ones."""
    package_dir = Path(__file__).resolve().parent
    sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != package_dir]
    sys.path.insert(0, str(package_dir.parent.parent))
    return importlib.import_module(f"{package_dir.parent.name}.{package_dir.name}.{Path(__file__).stem}")


def resolve_job_kind(kind: str) -> Callable:
    """The ``run_job`` function registered for ``kind`` (imports its module)."""
    from ..core.errors import StageError
    from ..workspace.job import JOB_KINDS

    target = JOB_KINDS.get(kind)
    if target is None:
        raise StageError(f"unknown job kind {kind!r}; known kinds: {', '.join(sorted(JOB_KINDS))}")
    module_name, _, func_name = target.partition(":")
    if module_name == "pipeline" or module_name.startswith("pipeline."):
        module_name = __package__.rpartition(".")[0] + module_name[len("pipeline"):]
    module = importlib.import_module(module_name)
    try:
        return getattr(module, func_name)
    except AttributeError:
        raise StageError(f"job kind {kind!r}: {module_name} has no function {func_name}") from None


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: job_worker.py WORKDIR", file=sys.stderr)
        return 2
    _die_with_launcher()
    from ..blender.adapters import install as install_blender_adapters
    from ..workspace import job

    install_blender_adapters()
    workdir = Path(argv[0]).resolve()
    spec = job.read_json(workdir / job.JOB_FILE)
    if spec is None:
        print(f"{workdir / job.JOB_FILE}: missing", file=sys.stderr)
        return 2
    reporter = job.JobReporter(workdir, kind=spec["kind"], run=int(spec.get("runs", 1)))

    def on_sigterm(signum, frame):
        if reporter.should_stop():
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            raise SystemExit(128 + signum)
        reporter.log("SIGTERM received: stopping at the next checkpoint")
        reporter.request_stop()

    signal.signal(signal.SIGTERM, on_sigterm)
    reporter.start()
    try:
        run_job = resolve_job_kind(spec["kind"])
        result = run_job(spec.get("params", {}), reporter)
    except SystemExit as exc:
        if not reporter.should_stop():
            raise
        reporter.finish("cancelled", error="terminated after a cancel request; the last checkpoint may be older")
        return int(exc.code or 1)
    except BaseException as exc:  # noqa: BLE001 -- every failure must reach status.json
        text = traceback.format_exc()
        print(text, file=sys.stderr, flush=True)
        reporter.finish("failed", error=f"{type(exc).__name__}: {exc}", traceback=text)
        return 1
    result = dict(result or {})
    state = "cancelled" if result.get("status") == "cancelled" else "finished"
    reporter.finish(state, result=result)
    print(f"job {spec['kind']} {state}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main() if __package__ else _as_package_module().main())
