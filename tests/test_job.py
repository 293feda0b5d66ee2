"""Background jobs with real subprocesses: progress, cancel + resume, crashes, detached survival, kill -9.

Every job here runs the built-in ``count_test`` kind (sums i*i, checkpoints every step) in a real
child Python process started through pipeline.workspace.job; nothing is mocked.
"""
from __future__ import annotations

import fcntl
import io
import json
import os
import pty
import signal
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path

import pytest

from pipeline.core.errors import InputError, StageError
from pipeline.runner.job_worker import resolve_job_kind
from pipeline.workspace import job

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def sum_of_squares(n: int) -> int:
    return n * (n + 1) * (2 * n + 1) // 6


def wait_for(predicate, timeout=30.0, interval=0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError("condition not reached in time")


def progress_events(workdir):
    events, _ = job.read_progress(workdir)
    return [e for e in events if e["type"] == "progress"]


def start_detached_launcher(workdir, params):
    """A launcher process in its own session that starts a job, prints its pid and waits to be killed."""
    code = (f"import sys, time; sys.path.insert(0, {str(ROOT)!r}); from pipeline.workspace.job import start_job; "
            f"j = start_job('count_test', {params!r}, {str(workdir)!r}, python=sys.executable); "
            "print(j.pid, flush=True); time.sleep(120)")
    launcher = subprocess.Popen([PY, "-c", code], stdout=subprocess.PIPE, text=True, start_new_session=True)
    job_pid = int(launcher.stdout.readline())
    return launcher, job_pid


def test_progress_is_reported_with_metrics_eta_and_result(tmp_path):
    workdir = tmp_path / "run"
    out = io.StringIO()
    status = job.run_job_blocking("count_test", {"steps": 6, "step_seconds": 0.05}, workdir, python=PY, stream=out)

    assert status.state == "finished"
    assert status.result == {"status": "finished", "steps": 6, "sum_of_squares": sum_of_squares(6), "resumed_from": 0}
    assert (status.step, status.total, status.fraction) == (6, 6, 1.0)
    events = progress_events(workdir)
    assert [e["step"] for e in events] == [1, 2, 3, 4, 5, 6]
    assert all(e["total"] == 6 for e in events)
    assert [e["loss"] for e in events] == pytest.approx([1 / s for s in range(1, 7)])
    assert events[0]["eta"] is None  # no rate known after the first step
    etas = [e["eta"] for e in events[1:]]
    assert all(eta >= 0 for eta in etas) and etas[-1] == 0
    assert etas[0] > 0.05 * 3  # four steps of 0.05 s remain after step 2
    elapsed = [e["elapsed"] for e in events]
    assert elapsed == sorted(elapsed) and elapsed[-1] >= 0.05 * 6
    # status.json is what a late reader sees first; read it back as written.
    on_disk = json.loads((workdir / job.STATUS_FILE).read_text())
    assert on_disk["state"] == "finished" and on_disk["result"]["sum_of_squares"] == 91
    assert on_disk["pid"] == status.pid and not job.process_alive(status.pid)
    # Not a TTY: plain lines, the last progress line complete.
    printed = out.getvalue().splitlines()
    assert any(line.startswith("count_test 6/6 (100%)") and "loss=0.1667" in line for line in printed)
    assert printed[-1] == "count_test: finished"


def test_reader_attaching_mid_run_sees_history_and_partial_lines_wait(tmp_path):
    workdir = tmp_path / "run"
    job.start_job("count_test", {"steps": 30, "step_seconds": 0.05}, workdir, python=PY)
    wait_for(lambda: len(progress_events(workdir)) >= 3)
    status = wait_for(lambda: (s := job.read_status(workdir)).step >= 1 and s)  # status.json lags <= 0.25 s
    assert status.state == "running" and job.process_alive(status.pid)
    history = progress_events(workdir)
    assert [e["step"] for e in history] == list(range(1, len(history) + 1))  # from the start, no gaps
    assert job.wait_job(workdir).result["sum_of_squares"] == sum_of_squares(30)

    # A line still being written is not returned until its newline arrives.
    _, end = job.read_progress(workdir)
    with open(workdir / job.PROGRESS_FILE, "a") as f:
        f.write('{"type": "log", "mess')
        f.flush()
        assert job.read_progress(workdir, end) == ([], end)
        f.write('age": "late"}\n')
    events, new_end = job.read_progress(workdir, end)
    assert events == [{"type": "log", "message": "late"}] and new_end > end


def test_status_catches_up_while_the_job_is_quiet(tmp_path):
    # After step 1 the job sleeps 5 s: status.json must still show step 1 long before step 2.
    workdir = tmp_path / "run"
    job.start_job("count_test", {"steps": 2, "step_seconds": 5.0}, workdir, python=PY)
    wait_for(lambda: len(progress_events(workdir)) == 1, timeout=30)
    first_event_at = time.monotonic()
    status = wait_for(lambda: (s := job.read_status(workdir)).step == 1 and s, timeout=4.0)
    assert len(progress_events(workdir)) == 1 and status.metrics == {"loss": 1.0, "poi_fraction": 0.75}
    assert time.monotonic() - first_event_at < 4.0
    assert job.cancel_job(workdir, grace_s=0.2).state == "cancelled"


def test_cancel_stops_the_process_and_resume_finishes(tmp_path):
    workdir = tmp_path / "run"
    first = job.start_job("count_test", {"steps": 60, "step_seconds": 0.05}, workdir, python=PY)
    wait_for(lambda: job.read_status(workdir).step >= 3)
    status = job.cancel_job(workdir)

    assert status.state == "cancelled" and not status.error
    stopped_at = json.loads((workdir / "count_checkpoint.json").read_text())
    assert 3 <= stopped_at["step"] < 60
    assert stopped_at["sum_of_squares"] == sum_of_squares(stopped_at["step"])
    assert status.result == {"status": "cancelled", "step": stopped_at["step"]}
    assert not job.process_alive(first.pid)
    with pytest.raises(InputError, match="already holds a job"):
        job.start_job("count_test", {"steps": 60}, workdir, python=PY)

    second = job.resume_job(workdir)
    assert second.pid != first.pid
    status = second.wait()
    assert status.state == "finished" and status.run == 2
    assert status.result["resumed_from"] == stopped_at["step"]
    assert status.result["sum_of_squares"] == sum_of_squares(60)
    steps = [e["step"] for e in progress_events(workdir)]
    assert steps == list(range(1, 61))  # the second run continued right after the checkpoint
    with pytest.raises(StageError, match="already finished"):
        job.resume_job(workdir)


def test_cancel_escalates_to_terminate_when_the_job_does_not_check(tmp_path):
    workdir = tmp_path / "run"
    started = job.start_job("count_test", {"steps": 3, "step_seconds": 60}, workdir, python=PY)
    wait_for(lambda: job.read_status(workdir).state == "running")
    t0 = time.monotonic()
    status = job.cancel_job(workdir, grace_s=0.3, terminate_s=5.0)
    assert time.monotonic() - t0 < 30  # did not wait for the 60 s step
    assert status.state == "cancelled" and "terminated after a cancel request" in status.error
    assert "terminated_at" in json.loads((workdir / job.CANCEL_FILE).read_text())
    assert not job.process_alive(started.pid)


def test_crashed_child_is_failed_with_its_traceback(tmp_path):
    workdir = tmp_path / "run"
    status = job.run_job_blocking("count_test", {"steps": 8, "fail_at": 3, "step_seconds": 0.01}, workdir,
                                  python=PY, stream=io.StringIO())
    assert status.state == "failed"
    assert status.error == "RuntimeError: count_test failed on purpose at step 3"
    assert "Traceback (most recent call last)" in status.traceback and "_count_test_job" in status.traceback
    assert status.step == 2  # the last reported step before the crash
    assert "count_test failed on purpose at step 3" in (workdir / job.LOG_FILE).read_text()


def test_job_survives_its_launcher_and_a_new_launcher_reattaches(tmp_path):
    workdir = tmp_path / "run"
    launcher, job_pid = start_detached_launcher(workdir, {"steps": 20, "step_seconds": 0.05})
    assert os.getsid(job_pid) == job_pid != os.getsid(launcher.pid)  # its own session
    os.killpg(launcher.pid, signal.SIGKILL)  # the launcher and its whole process group die (Blender crashed)
    launcher.wait()
    time.sleep(0.2)
    assert job.process_alive(job_pid)
    status = job.read_status(workdir)
    assert status.active and status.pid == job_pid

    seen = []
    status = job.wait_job(workdir, on_event=seen.append)  # this process never launched it
    assert status.state == "finished" and status.result["sum_of_squares"] == sum_of_squares(20)
    assert [e["step"] for e in seen if e["type"] == "progress"] == list(range(1, 21))
    assert seen[-1]["type"] == "end" and seen[-1]["state"] == "finished"


def test_child_killed_with_sigkill_is_detected_as_failed(tmp_path):
    # Launched by another process: this reader has only the pid (no exit code), as after reopening Blender.
    workdir = tmp_path / "other"
    launcher, job_pid = start_detached_launcher(workdir, {"steps": 200, "step_seconds": 0.05})
    wait_for(lambda: job.read_status(workdir).step >= 2)
    os.kill(job_pid, signal.SIGKILL)
    wait_for(lambda: not job.process_alive(job_pid))
    status = job.read_status(workdir)
    assert status.state == "failed" and "ended without a final status" in status.error
    assert json.loads((workdir / job.STATUS_FILE).read_text())["state"] == "running"  # what the child left
    os.killpg(launcher.pid, signal.SIGKILL)
    launcher.wait()

    # Launched here: the exit code is known too.
    workdir = tmp_path / "own"
    started = job.start_job("count_test", {"steps": 200, "step_seconds": 0.05}, workdir, python=PY)
    wait_for(lambda: job.read_status(workdir).step >= 2)
    os.kill(started.pid, signal.SIGKILL)
    status = job.wait_job(workdir)
    assert status.state == "failed" and "killed by SIGKILL" in status.error
    # A failed job can be resumed from its checkpoint.
    job.resume_job(workdir)
    resumed = wait_for(lambda: [e for e in job.read_progress(workdir)[0] if e["type"] == "log"])
    assert resumed[0]["message"].startswith("resuming from step ")
    assert job.cancel_job(workdir).state == "cancelled"


def test_worker_runs_as_module_and_as_script_path(tmp_path):
    for how in ("module", "script"):
        workdir = tmp_path / how
        workdir.mkdir()
        job.write_job_json(workdir / job.JOB_FILE, {"kind": "count_test", "params": {"steps": 3, "step_seconds": 0}})
        argv = ["-m", "pipeline.runner.job_worker"] if how == "module" else [str(ROOT / "pipeline" / "runner" / "job_worker.py")]
        done = subprocess.run([PY, *argv, str(workdir)], cwd=ROOT if how == "module" else tmp_path,
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        assert job.read_status(workdir).result["sum_of_squares"] == 14


def test_job_kinds_resolve_inside_the_package():
    assert resolve_job_kind("count_test") is job._count_test_job
    with pytest.raises(StageError, match="unknown job kind 'nope'"):
        resolve_job_kind("nope")
    for kind, target in job.JOB_KINDS.items():
        assert target.startswith("pipeline.") and ":" in target, kind


def test_bad_requests_leave_no_partial_state(tmp_path):
    with pytest.raises(StageError, match="unknown job kind"):
        job.start_job("nope", {}, tmp_path / "a", python=PY)
    with pytest.raises(InputError, match="not JSON"):
        job.start_job("count_test", {"when": object()}, tmp_path / "b", python=PY)
    with pytest.raises(InputError, match="no such Python"):
        job.start_job("count_test", {}, tmp_path / "c", python=str(tmp_path / "missing-python"))
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    with pytest.raises(InputError, match="job.json missing"):
        job.read_status(tmp_path)


def test_find_job_python_order_and_errors(tmp_path, monkeypatch):
    monkeypatch.delenv("POI_PYTHON", raising=False)
    no_torch = "/usr/bin/python3"  # Debian's system Python: no torch installed there
    assert job.find_job_python(PY, addon_dir=tmp_path) == PY
    with pytest.raises(InputError, match="no such Python interpreter"):
        job.find_job_python(str(tmp_path / "nothing"))
    with pytest.raises(InputError, match=r"/usr/bin/python3: \$POI_PYTHON: torch cannot be imported"):
        monkeypatch.setenv("POI_PYTHON", no_torch)
        job.find_job_python("", addon_dir=tmp_path)
    monkeypatch.delenv("POI_PYTHON")
    # A .venv beside the add-on: used when it has torch, skipped when it has not.
    (tmp_path / "with_torch").mkdir()
    (tmp_path / "with_torch" / ".venv").symlink_to(ROOT / ".venv", target_is_directory=True)
    assert job.find_job_python("", addon_dir=tmp_path / "with_torch") == str(tmp_path / "with_torch/.venv/bin/python")
    venv_python = tmp_path / "without_torch" / ".venv" / "bin" / "python"
    venv_python.parent.mkdir(parents=True)
    venv_python.symlink_to(no_torch)
    assert job.find_job_python("", addon_dir=tmp_path / "without_torch") == sys.executable
    with pytest.raises(StageError, match="no Python with no_such_module_anywhere found"):
        job.find_job_python("", addon_dir=tmp_path / "without_torch", module="no_such_module_anywhere")


def test_terminal_gets_a_tqdm_bar(tmp_path):
    """On a TTY (a real pseudo-terminal, 100 columns) progress is a tqdm bar with the metrics."""
    code = (f"import sys; sys.path.insert(0, {str(ROOT)!r}); from pipeline.workspace import job; "
            f"s = job.run_job_blocking('count_test', {{'steps': 5, 'step_seconds': 0.02}}, {str(tmp_path / 'run')!r}, "
            "python=sys.executable); print('STATE', s.state)")
    pid, fd = pty.fork()
    if pid == 0:  # child: give the terminal a size, then run the blocking job API
        try:
            fcntl.ioctl(1, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
            os.execv(PY, [PY, "-c", code])
        finally:
            os._exit(1)
    out = b""
    while True:
        try:
            chunk = os.read(fd, 4096)
        except OSError:
            break
        if not chunk:
            break
        out += chunk
    os.waitpid(pid, 0)
    text = out.decode("utf-8", "replace")
    assert "STATE finished" in text
    assert "count_test: 100%|" in text and "5/5 [" in text and "loss=0.2" in text


def test_headless_job_python_error_names_the_setting_not_the_add_on(tmp_path, monkeypatch):
    """run.py's `job.python` that names no interpreter: the one-line error speaks of that setting."""
    from pipeline.stages.base import _job_python

    monkeypatch.delenv("POI_PYTHON", raising=False)
    with pytest.raises(InputError, match=r"nowhere/python: setting job.python: no such Python interpreter") as err:
        _job_python({"job": {"python": str(tmp_path / "nowhere" / "python")}})
    assert "add-on" not in str(err.value)
