"""One lock per workspace (pipeline.workspace.workspace.WorkspaceLock): two real run.py
commands on one workspace never run two workers in one jobs/<stage> folder. A second command
that asks for the same attaches to the first and waits for it; any other is refused with one
line naming the holder and its pid; the lock of a killed holder is taken over.

The workspace is 8 redkitchen frames with a tiny 3DGS model (the gaussians stage: the smallest
stage that runs a background job).
"""
import json
import os
import signal
import subprocess
import time

import pytest

from cli_helpers import PY, ROOT, run_cli, start_cli, tiny_redkitchen_toml
from pipeline.core.errors import InputError, StageError
from pipeline.workspace.job import process_alive
from pipeline.workspace.workspace import LOCK_INFO_FILE, Workspace, WorkspaceLock, refuse_if_busy, sweep_temp_files


def _cli(*args, timeout=600):
    return run_cli(*args, timeout=timeout)


_start = start_cli


@pytest.fixture()
def ws(tmp_path, redkitchen):
    conf = tmp_path / "rk.toml"
    conf.write_text(tiny_redkitchen_toml(redkitchen))
    ws = tmp_path / "ws"
    proc = _cli("capture", "-w", str(ws), "-c", str(conf))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return ws, conf


def _runs_of_the_job(ws) -> int:
    """How many workers the gaussians job folder has seen (one '--- run' line each)."""
    return (ws / "jobs" / "gaussians" / "log.txt").read_text().count("--- run ")


def _wait_for_job(ws, pid, timeout=120) -> dict:
    """The lock's info once the command ``pid`` holds it and has started its job."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            info = json.loads((ws / LOCK_INFO_FILE).read_text())
        except (OSError, ValueError):
            info = {}
        if info.get("pid") == pid and info.get("job_pid"):
            return info
        time.sleep(0.2)
    raise AssertionError(f"no job started by pid {pid}")


def _one_line_refusal(proc, ws):
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"error: {ws.resolve()}: busy: "), proc.stderr
    assert "Traceback" not in proc.stderr
    return lines[0]


@pytest.mark.slow
def test_two_commands_of_other_settings_started_together_one_runs_the_other_is_refused(ws):
    ws, conf = ws
    common = ("gaussians", "-w", str(ws), "-c", str(conf))
    a = _start(*common, "--set", "gaussians.iterations=30")
    b = _start(*common, "--set", "gaussians.iterations=31")
    outs = {p: p.communicate(timeout=600) for p in (a, b)}
    codes = sorted(p.returncode for p in (a, b))
    assert codes == [0, 2], {p.pid: outs[p] for p in outs}
    winner, loser = (a, b) if a.returncode == 0 else (b, a)
    err = outs[loser][1]
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert f"busy: run.py running stage 'gaussians' (pid {winner.pid}" in err, err
    assert "other settings or stages" in err
    assert _runs_of_the_job(ws) == 1
    iterations = 30 if winner is a else 31
    assert f"finished at iteration {iterations}" in outs[winner][0]
    # the refused command saved nothing: config.json holds the settings of the one that ran
    assert json.loads((ws / "config.json").read_text())["gaussians"]["iterations"] == iterations


@pytest.mark.slow
def test_a_command_asking_for_the_same_attaches_and_the_model_is_written_once(ws):
    ws, conf = ws
    common = ("gaussians", "-w", str(ws), "-c", str(conf), "--set", "gaussians.iterations=30")
    a = _start(*common)
    b = _start(*common)
    outs = {p: p.communicate(timeout=600) for p in (a, b)}
    assert a.returncode == 0 and b.returncode == 0, outs
    texts = [outs[p][0] for p in (a, b)]
    attached = [t for t in texts if "[workspace] attaching to the running run.py running stage 'gaussians'" in t]
    assert len(attached) == 1, texts
    assert "[gaussians] up to date, skipped" in attached[0]  # the first made it: not made again
    assert _runs_of_the_job(ws) == 1
    mtime = (ws / "gaussians" / "model.ply").stat().st_mtime_ns
    time.sleep(1)  # no worker left behind rewrites the model
    assert (ws / "gaussians" / "model.ply").stat().st_mtime_ns == mtime


def test_the_job_holds_the_lock_after_its_command_is_killed_and_a_dead_holder_is_taken_over(ws):
    ws, conf = ws
    a = _start("gaussians", "-w", str(ws), "-c", str(conf), "--set", "gaussians.iterations=400")
    info = {}
    try:
        info = _wait_for_job(ws, a.pid)
        job_pid = info["job_pid"]
        # the add-on's check before it exports a scene or starts its job
        with pytest.raises(StageError, match=rf"busy: .*\(pid {a.pid}\).*pid {job_pid}"):
            refuse_if_busy(ws)
        os.kill(a.pid, signal.SIGKILL)  # the command dies; its background job trains on, holding the lock
        a.wait(timeout=60)
        assert process_alive(job_pid)
        line = _one_line_refusal(_cli("capture", "-w", str(ws), "-c", str(conf), "--force"), ws)
        assert f"(pid {a.pid}) (gone), stage 'gaussians' in job {ws.resolve() / 'jobs' / 'gaussians'} " \
               f"(pid {job_pid})" in line, line
        # a killed write's temporary file, swept by the next command that takes the lock
        leftover = ws / "capture" / ".capture.json.k1ll3d_x.tmp"
        leftover.write_bytes(b"partial")
        os.utime(leftover, (time.time() - 60, time.time() - 60))  # the killed write was a minute ago
        os.kill(job_pid, signal.SIGKILL)
        deadline = time.time() + 30
        while process_alive(job_pid) and time.time() < deadline:
            time.sleep(0.1)
        proc = _cli("capture", "-w", str(ws), "-c", str(conf), "--force")
        assert proc.returncode == 0, proc.stdout + proc.stderr
        assert not leftover.exists()
        assert json.loads((ws / LOCK_INFO_FILE).read_text())["pid"] != a.pid
    finally:
        for pid in (a.pid, info.get("job_pid")):
            try:
                os.kill(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError, TypeError):
                pass


def test_lock_in_process_reentrant_and_refusal_names_the_holder(tmp_path):
    root = tmp_path / "w"
    root.mkdir()
    with WorkspaceLock(root, "outer", "r1"):
        with WorkspaceLock(root, "inner", "r2"):  # the same process: re-entrant
            pass
        code = ("import sys; from pipeline.workspace.workspace import WorkspaceLock\n"
                f"WorkspaceLock({str(root)!r}, 'other', 'r9').__enter__()\n")
        proc = subprocess.run([PY, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert proc.returncode != 0 and f"busy: outer (pid {os.getpid()})" in proc.stderr, proc.stderr
    # released: another process takes it
    proc = subprocess.run([PY, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


def test_workspace_that_is_a_file_or_missing_or_read_only(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(InputError, match=f"^{f}: not a folder"):
        Workspace(f)
    proc = _cli("capture", "-w", str(f))
    assert proc.returncode == 2 and proc.stderr.strip() == f"error: {f}: not a folder: a workspace is a folder " \
        "(choose another --workspace)", proc.stderr
    proc = _cli("status", "-w", str(tmp_path / "missing"))
    assert proc.returncode == 2 and "no such workspace folder" in proc.stderr, proc.stderr
    assert not (tmp_path / "missing").exists()
    if os.geteuid() != 0:  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        try:
            with pytest.raises(InputError, match="cannot write in the workspace"):
                with WorkspaceLock(ro, "x"):
                    pass
        finally:
            ro.chmod(0o755)


def test_sweep_removes_only_temp_files_of_atomic_writes(tmp_path):
    from pipeline.core.atomic import atomic_path

    keep = [tmp_path / "novel" / "exr" / "novel_00003.exr", tmp_path / ".poi.lock", tmp_path / "notes.tmp"]
    for p in keep:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"x")
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(keep[0]) as tmp:  # the name a killed write leaves (atomic_path removes its own)
            name = tmp.name
            raise KeyboardInterrupt
    gone = tmp_path / "novel" / "exr" / name
    gone.write_bytes(b"partial")
    fresh = gone.with_name(name.replace(".tmp", ".npz"))  # a write that may still be going on: kept
    fresh.write_bytes(b"being written")
    os.utime(gone, (time.time() - 60, time.time() - 60))
    inner = tmp_path / "compare" / "base"  # a workspace inside, with its own lock: not swept from outside
    inner.mkdir(parents=True)
    (inner / ".poi.lock").write_bytes(b"")
    (inner / name).write_bytes(b"theirs")
    os.utime(inner / name, (time.time() - 60, time.time() - 60))
    assert sweep_temp_files(tmp_path) == [str(gone)]
    assert all(p.exists() for p in keep) and (inner / name).exists() and fresh.exists()


def test_batch_scene_without_a_name_is_one_line_naming_the_file(tmp_path):
    spec = tmp_path / "scenes.toml"
    spec.write_text('[[scene]]\nname = "a"\nset = ["scene.source=demo"]\n\n[[scene]]\nset = ["scene.source=demo"]\n')
    proc = _cli("batch", str(spec), "--out", str(tmp_path / "out"))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.strip().startswith(f"error: {spec}: [[scene]] entry 2 has no name"), proc.stderr
    assert not (tmp_path / "out").exists()


ADDON_TRAIN = r"""
model, ws = sys.argv[1:3]
scene = bpy.context.scene
bpy.ops.poi.import_colmap(filepath=os.path.join(model, "cameras.txt"))
bpy.ops.poi.novel_sample()
scene.poi_train.workspace_dir = ws
prefs.addons[MODULE].preferences.python_executable = sys.executable
try:
    bpy.ops.poi.train_start(wait="DETACH")
    RESULT["error"] = ""
except RuntimeError as exc:
    RESULT["error"] = str(exc)
RESULT["capture_written"] = os.path.isfile(os.path.join(ws, "capture", "capture.json"))
RESULT["jobs"] = sorted(os.listdir(os.path.join(ws, "jobs"))) if os.path.isdir(os.path.join(ws, "jobs")) else []
"""


def test_the_addon_refuses_to_export_or_start_while_a_command_holds_the_workspace(tmp_path, maupertuis):
    pytest.importorskip("bpy")
    from addon_helpers import run_addon_script

    ws = tmp_path / "ws"
    ws.mkdir()
    with WorkspaceLock(ws, "run.py running stage 'train'", "some-request"):
        r = run_addon_script(ADDON_TRAIN, tmp_path, args=[maupertuis / "reconstruction", ws])
    assert f"busy: run.py running stage 'train' (pid {os.getpid()})" in r["error"], r
    assert not r["capture_written"] and r["jobs"] == [], r  # nothing rewritten under the running command
