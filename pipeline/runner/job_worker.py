"""Entry point of a background job process: ``python pipeline/runner/job_worker.py WORKDIR``.

Also runs as ``python -m pipeline.runner.job_worker WORKDIR``. Reads ``WORKDIR/job.json``, runs the
registered job kind with a :class:`pipeline.runner.job.JobReporter`, and writes the final status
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


def _job_module():
    if __package__:
        return importlib.import_module(".job", __package__)
    # Run as a script: import the package that holds this file (pipeline/runner) under its folder
    # names, and keep the folder itself off sys.path so that its modules cannot shadow top-level ones.
    package_dir = Path(__file__).resolve().parent
    sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != package_dir]
    sys.path.insert(0, str(package_dir.parent.parent))
    return importlib.import_module(f"{package_dir.parent.name}.{package_dir.name}.job")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: job_worker.py WORKDIR", file=sys.stderr)
        return 2
    _die_with_launcher()
    job = _job_module()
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
        run_job = job.resolve_job_kind(spec["kind"])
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
    sys.exit(main())
