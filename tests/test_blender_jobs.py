"""Train UI and the Blender job adapter, in the real bpy module with the extension enabled in place.

Jobs are real child processes (the built-in ``count_test`` kind). Timers never fire in background
mode, so the tests call the timer's poll function themselves, as Blender would every second.
"""
from __future__ import annotations

import importlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

bpy = pytest.importorskip("bpy")
import addon_utils  # noqa: E402  (part of bpy)

from pipeline.workspace import job as jobs_cli  # noqa: E402  (top-level package: the same protocol on disk)

ROOT = Path(__file__).resolve().parents[1]
REPO_MODULE = "poi_jobs_test"
ADDON = f"bl_ext.{REPO_MODULE}.poi_filter"
SITE_PACKAGES = next(p for p in sys.path if p.endswith("site-packages") and p.startswith(sys.prefix))


def sum_of_squares(n: int) -> int:
    return n * (n + 1) * (2 * n + 1) // 6


@pytest.fixture(scope="module")
def extension(tmp_path_factory):
    """The extension enabled from this checkout (a user repository holding a poi_filter link to it)."""
    repo_dir = tmp_path_factory.mktemp("extensions")
    (repo_dir / "poi_filter").symlink_to(ROOT, target_is_directory=True)
    prefs = bpy.context.preferences
    repo = prefs.extensions.repos.new(name=REPO_MODULE, module=REPO_MODULE, custom_directory=str(repo_dir), source="USER")
    module = addon_utils.enable(ADDON, default_set=True, handle_error=None)
    assert module is not None and hasattr(bpy.types.Scene, "poi_train")
    yield importlib.import_module(f"{ADDON}.pipeline.blender.jobs")
    addon_utils.disable(ADDON, default_set=True)
    prefs.extensions.repos.remove(repo)


@pytest.fixture
def scene(extension, tmp_path):
    bpy.ops.wm.read_homefile(use_empty=True)
    if not hasattr(bpy.types.Scene, "poi_train"):  # another test reset the preferences
        addon_utils.enable(ADDON, default_set=True, handle_error=None)
    bpy.context.preferences.addons[ADDON].preferences.python_executable = sys.executable
    scene = bpy.context.scene
    scene.poi_train.jobs_dir = str(tmp_path / "jobs")
    return scene


@pytest.fixture
def loaded(extension):
    """The result hook for count_test: records each call and writes the result into the scene."""
    calls = []

    def load_count_result(scene, slot, status):
        calls.append((scene.name, slot.workdir, status.result))
        scene["poi_count_sum"] = status.result["sum_of_squares"]
        return f"loaded sum {status.result['sum_of_squares']}"

    extension.register_result_loader("count_test", load_count_result)
    yield calls
    extension.unregister_result_loader("count_test")


def start(steps, step_seconds=0.05, wait="DETACH"):
    return bpy.ops.poi.train_start(kind="count_test", wait=wait,
                                   params_json=json.dumps({"steps": steps, "step_seconds": step_seconds}))


def wait_gone(pid, timeout=30.0) -> bool:
    """The process has exited (it may take a moment after writing its final status)."""
    deadline = time.monotonic() + timeout
    while jobs_cli.process_alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    return not jobs_cli.process_alive(pid)


def poll_until_idle(blender_jobs, timeout=60.0):
    """Call the timer function like Blender's timer loop would, until it unregisters itself."""
    slot, seen = bpy.context.scene.poi_train, []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        interval = blender_jobs.poll_jobs()
        seen.append((slot.state, slot.step, slot.progress, slot.metrics_text))
        if interval is None:
            return seen
        time.sleep(0.05)
    raise AssertionError("job did not end")


def test_operator_launches_job_and_poll_updates_scene(extension, scene, loaded):
    assert start(15) == {"FINISHED"}
    slot = scene.poi_train
    workdir = Path(slot.workdir)
    assert workdir.parent == Path(scene.poi_train.jobs_dir) and workdir.name.startswith("count_test-")
    assert slot.kind == "count_test" and slot.state in ("starting", "running")
    assert slot.pid > 0 and jobs_cli.process_alive(slot.pid)
    assert bpy.app.timers.is_registered(extension.poll_jobs)
    params = json.loads((workdir / "job.json").read_text())["params"]
    assert params["steps"] == 15 and params["config"]["mode"] == "poi"  # panel settings are passed along

    seen = poll_until_idle(extension)
    steps = [s for state, s, _, _ in seen if state == "running"]
    assert steps == sorted(steps) and any(0 < s < 15 for s in steps)
    assert any(0.0 < p < 1.0 and "loss" in m for _, _, p, m in seen)
    assert (slot.state, slot.step, slot.total, slot.progress) == ("finished", 15, 15, 1.0)
    assert slot.results_loaded and slot.message == f"loaded sum {sum_of_squares(15)}"
    assert loaded == [(scene.name, str(workdir), {"status": "finished", "steps": 15,
                                                  "sum_of_squares": sum_of_squares(15), "resumed_from": 0})]
    assert scene["poi_count_sum"] == sum_of_squares(15)
    extension.poll_jobs()
    assert len(loaded) == 1  # results load once


def test_cancel_leaves_checkpoint_and_resume_finishes(extension, scene, loaded):
    start(200)
    slot = scene.poi_train
    deadline = time.monotonic() + 30
    while slot.step < 2 and time.monotonic() < deadline:
        extension.poll_jobs()
        time.sleep(0.05)
    assert bpy.ops.poi.train_resume.poll() is False
    assert bpy.ops.poi.train_cancel() == {"FINISHED"}
    poll_until_idle(extension)
    assert slot.state == "cancelled" and not slot.results_loaded and loaded == []
    checkpoint = json.loads((Path(slot.workdir) / "count_checkpoint.json").read_text())
    assert 2 <= checkpoint["step"] < 200 and wait_gone(slot.pid)

    # Resume waits here (WAIT), as a headless script would, and prints progress.
    fast = jobs_cli.read_json(Path(slot.workdir) / "job.json")
    fast["params"]["step_seconds"] = 0.001
    jobs_cli.write_job_json(Path(slot.workdir) / "job.json", fast)
    assert bpy.ops.poi.train_resume(wait="WAIT") == {"FINISHED"}
    assert slot.state == "finished" and slot.step == 200
    assert loaded[0][2]["resumed_from"] == checkpoint["step"]
    assert scene["poi_count_sum"] == sum_of_squares(200)


def test_reattach_after_saving_and_reopening_the_blend(extension, scene, loaded, tmp_path):
    start(40)
    extension.poll_jobs()
    slot = scene.poi_train
    workdir, pid = slot.workdir, slot.pid
    blend = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))

    # Reopened while the job runs: the load_post handler re-attaches and polling resumes.
    bpy.ops.wm.read_homefile(use_empty=True)
    if bpy.app.timers.is_registered(extension.poll_jobs):
        bpy.app.timers.unregister(extension.poll_jobs)
    assert bpy.context.scene.poi_train.workdir == ""
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    slot = bpy.context.scene.poi_train
    assert (slot.workdir, slot.pid) == (workdir, pid) and slot.state in ("starting", "running")
    assert bpy.app.timers.is_registered(extension.poll_jobs)
    poll_until_idle(extension)
    assert slot.state == "finished" and len(loaded) == 1

    # Reopened after the job ended while the file was closed (it was saved as running).
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    slot = bpy.context.scene.poi_train
    assert slot.state == "finished" and slot.results_loaded and len(loaded) == 2
    assert bpy.context.scene["poi_count_sum"] == sum_of_squares(40)


def test_reopened_blend_reports_a_job_killed_while_closed(extension, scene, loaded, tmp_path):
    start(400)
    extension.poll_jobs()
    blend = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    pid = scene.poi_train.pid
    bpy.ops.wm.read_homefile(use_empty=True)
    os.kill(pid, signal.SIGKILL)
    assert wait_gone(pid)
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    slot = bpy.context.scene.poi_train
    assert slot.state == "failed" and "ended without a final status" in slot.error
    assert bpy.ops.poi.train_resume.poll() and loaded == []


def test_background_mode_blocks_and_prints_progress(extension, scene, loaded, capfd):
    assert bpy.app.background
    assert start(5, step_seconds=0.01, wait="AUTO") == {"FINISHED"}
    slot = scene.poi_train
    assert slot.state == "finished" and slot.results_loaded and wait_gone(slot.pid)
    out = capfd.readouterr().out
    assert "count_test 5/5 (100%)" in out and "count_test: finished" in out


def test_missing_job_python_is_reported_and_nothing_starts(extension, scene, tmp_path):
    bpy.context.preferences.addons[ADDON].preferences.python_executable = str(tmp_path / "no-python")
    with pytest.raises(RuntimeError, match="no such Python interpreter"):
        start(3)
    assert scene.poi_train.workdir == "" and not (tmp_path / "jobs").exists()


@pytest.mark.blender_binary
def test_train_operator_under_blender_3_4_background(tmp_path):
    """Debian's Blender 3.4 loads the package as a legacy add-on; -b waits on the job it starts."""
    blender = shutil.which("blender")
    if blender is None:
        pytest.fail("blender executable not found on PATH (Debian package 'blender')")
    (tmp_path / "addons").mkdir()
    (tmp_path / "addons" / "poi_filter").symlink_to(ROOT, target_is_directory=True)
    script = tmp_path / "train.py"
    script.write_text(
        "import sys, json, bpy\n"
        f"sys.path.insert(0, {str(tmp_path / 'addons')!r})\n"
        f"sys.path.append({SITE_PACKAGES!r})  # numpy etc. for the other stages' modules\n"
        "import poi_filter\n"
        "poi_filter.register()\n"
        f"bpy.context.scene.poi_train.jobs_dir = {str(tmp_path / 'jobs')!r}\n"
        "r = bpy.ops.poi.train_start(kind='count_test', params_json=json.dumps({'steps': 4, 'step_seconds': 0.01}))\n"
        "s = bpy.context.scene.poi_train\n"
        "print('RESULT', r, s.state, s.step, s.total, flush=True)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "POI_PYTHON"}
    done = subprocess.run([blender, "-b", "--factory-startup", "-noaudio", "--python-exit-code", "1", "-P", str(script)],
                          capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "RESULT {'FINISHED'} finished 4 4" in done.stdout
    assert "count_test 4/4 (100%)" in done.stdout
    job = json.loads(next((tmp_path / "jobs").iterdir()).joinpath("job.json").read_text())
    assert job["python"] == str(ROOT / ".venv" / "bin" / "python")  # the .venv beside the add-on, not Blender's Python
