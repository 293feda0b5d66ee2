"""``--engine ray`` of ``batch`` and ``ablation`` on a real Ray cluster that the tests start on
this machine's loopback addresses: a head node and a second node of one CPU each, each with its
own temp dir (and, for the last test, a third node that cannot see the workspace folder).

What is shown, with tiny settings on the shared redkitchen frames (the runs are those a user
runs: ``pipeline/run.py`` in a subprocess, the real cluster, real stage jobs):
- a two-scene batch and a two-seed ablation give the local engine's figures to the digit;
- killing the second node's raylet during a run still finishes every run, the lost run resumed
  from its checkpoint on the head, nothing written twice;
- a workspace folder that a node cannot see is a one-line error before anything runs;
- ``--engine ray`` without ray is a one-line error; ``blender -b -P`` runs the driver in the job Python.

The cluster (``tests/ray_cluster.py``) lives on 127.0.0.2, .3, .4 (Ray replaces 127.0.0.1 by the
machine's outbound address). The tests run in file order and share the cluster and the workspaces
(module fixtures); the fixture always stops the cluster, by pid.
"""
from __future__ import annotations

import csv
import importlib.util
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ray_cluster import HEAD_IP, NODE2_IP, NODE3_IP, RAY, LocalCluster  # noqa: E402

from pipeline.runner.ablation import comparable  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RUN = ROOT / "pipeline" / "run.py"

pytestmark = [pytest.mark.skipif(importlib.util.find_spec("ray") is None or not RAY.is_file(),
                                 reason="ray is not installed (bash scripts/setup_env.sh installs requirements-ray.txt)"),
              pytest.mark.slow]  # end to end: left out of `scripts/test.sh --quick`


def tiny_config(redkitchen: Path, model: Path | None = None) -> dict:
    """24 redkitchen frames (21 mapping, 3 queries), a 40-iteration 3DGS model at 64 px, 4 novel
    views, a 64-wide SCR head for 200 iterations of 512 pixels at 120 px height, one torch thread."""
    cfg = {"scene": {"source": "7scenes", "path": str(redkitchen), "max_frames": 24, "query_every": 8,
                     "depth_points": 3000},
           "gaussians": {"iterations": 40, "max_side": 64, "max_gaussians": 3000},
           "novel": {"count": 4, "min_coverage": 0.3},
           "scr": {"iterations": 200, "head_width": 64, "batch_size": 512, "threads": 1,
                   "buffer": {"image_height": 120, "samples_per_image": 256}}}
    if model is not None:
        cfg["gaussians"]["ply"] = str(model)
    return cfg


@pytest.fixture(scope="module")
def share(tmp_path_factory) -> Path:
    """The folder every node sees (on this machine: the same file system)."""
    return tmp_path_factory.mktemp("share")


@pytest.fixture(scope="module")
def cluster(share):
    c = LocalCluster()
    try:
        c.start("head", HEAD_IP, head=True)
        c.start("node2", NODE2_IP)
        yield c
    finally:
        c.stop_all(also_mentioning=str(share))


def run_cli(*args, env=None, timeout=1500, **kw):
    return subprocess.run([sys.executable, str(RUN), *map(str, args)], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=env or {**os.environ, "PYTHONUNBUFFERED": "1"}, **kw)


@pytest.fixture(scope="module")
def scenes(share, redkitchen) -> Path:
    """A two-scene batch file whose scenes import one Gaussian model (trained here once): 3DGS
    training is the one stage whose last digits may differ between two runs of the same settings
    on a loaded machine (docs/results.md), so the engines are compared on the same model."""
    model_ws = share / "model"
    cfg = share / "train_model.json"
    cfg.write_text(json.dumps(tiny_config(redkitchen)))
    for stage in ("capture", "gaussians"):
        proc = run_cli(stage, "--workspace", model_ws, "--config", cfg)
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    tiny = share / "tiny.json"
    tiny.write_text(json.dumps(tiny_config(redkitchen, model_ws / "gaussians" / "model.ply")))
    spec = share / "scenes.toml"
    spec.write_text(f'[[scene]]\nname = "a"\nconfig = "{tiny}"\n\n'
                    f'[[scene]]\nname = "b"\nconfig = "{tiny}"\nset = ["novel.seed=1", "scr.seed=1"]\n')
    return spec


def rows(out: Path) -> dict:
    """results.csv without what differs between any two runs (seconds, the workspace path)."""
    return {r["scene"]: {k: v for k, v in r.items() if k not in ("seconds", "workspace")}
            for r in csv.DictReader(open(out / "results.csv"))}


def figures(ablation_json: Path) -> dict:
    """ablation.json without timings (and run keys)."""
    return comparable(json.loads(ablation_json.read_text()))


def attempts(records: Path, task: str) -> list[dict]:
    return json.loads((records / "tasks" / f"{task}.json").read_text())["attempts"]


# ------------------------------------------------------------------------------------ the tests

def test_batch_on_ray_gives_the_local_results_and_spreads_over_the_nodes(cluster, share, scenes):
    local = run_cli("batch", scenes, "--out", share / "local")
    assert local.returncode == 0, local.stdout[-3000:] + local.stderr[-3000:]
    ray = run_cli("batch", scenes, "--out", share / "ray", "--engine", "ray", "--address", cluster.address,
                  env=cluster.env)
    assert ray.returncode == 0, ray.stdout[-3000:] + ray.stderr[-3000:]
    assert rows(share / "ray") == rows(share / "local")
    assert {r["status"] for r in rows(share / "ray").values()} == {"done"}
    for scene in ("a", "b"):  # every stage ran, in the scene's own workspace
        m = json.loads((share / "ray" / scene / "manifest.json").read_text())["stages"]
        assert all(e["status"] == "done" for e in m.values()) and len(m) == 7
    out = ray.stdout
    nodes_line = next(line for line in out.splitlines() if line.startswith("[ray] 2 node(s): "))
    assert "127.0.0.2 (1 CPU)" in nodes_line and "127.0.0.3 (1 CPU)" in nodes_line, nodes_line
    assert re.search(r"\[ray\] a on 127\.0\.0\.[23]: (capture|gaussians|sample|render|train)", out), out
    assert "[ray] what ran where:" in out
    # one CPU per node and two scenes at once: one on each node
    summary = json.loads((share / "ray" / "ray" / "summary.json").read_text())
    assert sorted(n.split()[0] for n in summary["nodes"]) == [HEAD_IP, NODE2_IP]
    assert all(len(t["attempts"]) == 1 and t["attempts"][0]["state"] == "done" for t in summary["tasks"])


def test_ablation_on_ray_gives_the_local_table(cluster, share, scenes):
    """base, poi and por (which waits for poi's kept count) for two seeds on scene a's workspace of
    each engine: the upstream stages are current there, so they are skipped, once."""
    args = ["--modes", "base,poi,por", "--seeds", "0,1"]
    local = run_cli("ablation", "--workspace", share / "local" / "a", *args)
    assert local.returncode == 0, local.stdout[-3000:] + local.stderr[-3000:]
    ray = run_cli("ablation", "--workspace", share / "ray" / "a", *args, "--engine", "ray", "--address",
                  cluster.address, env=cluster.env)
    assert ray.returncode == 0, ray.stdout[-3000:] + ray.stderr[-3000:]
    expect, got = figures(share / "local" / "a" / "ablation" / "ablation.json"), \
        figures(share / "ray" / "a" / "ablation" / "ablation.json")
    assert sorted(got["runs"]) == ["base_s0", "base_s1", "poi_s0", "poi_s1", "por_s0", "por_s1"]
    assert got == expect
    local_md = (share / "local" / "a" / "ablation" / "ablation.md").read_text()
    ray_md = (share / "ray" / "a" / "ablation" / "ablation.md").read_text()
    strip = lambda md: [re.sub(r"\| \d+ \|$", "|", line) for line in md.splitlines()]  # noqa: E731 (training s)
    assert strip(ray_md) == strip(local_md)
    records = share / "ray" / "a" / "ablation" / "ray"
    assert "[render] up to date, skipped" in (records / "logs" / "upstream.log").read_text()
    upstream_end = attempts(records, "upstream")[-1]["ended"]
    assert all(attempts(records, n)[0]["started"] >= upstream_end for n in got["runs"])  # the runs waited
    for seed in (0, 1):
        assert attempts(records, f"por_s{seed}")[0]["started"] >= attempts(records, f"poi_s{seed}")[-1]["ended"]


def test_a_lost_node_is_retried_elsewhere_and_the_run_resumes(cluster, share, scenes):
    """poi for two seeds, 1500 iterations: once the run on the second node is past a checkpoint its
    raylet is killed (SIGKILL); Ray retries the run on the head, which resumes from the checkpoint
    and gives the uninterrupted local run's figures."""
    args = ["--modes", "poi", "--seeds", "0,1", "--set", "scr.iterations=1500"]
    local = run_cli("ablation", "--workspace", share / "local" / "b", *args)
    assert local.returncode == 0, local.stdout[-3000:] + local.stderr[-3000:]
    ws = share / "ray" / "b"
    records = ws / "ablation" / "ray"
    proc = subprocess.Popen([sys.executable, str(RUN), "ablation", "--workspace", str(ws), *args, "--engine", "ray",
                             "--address", cluster.address], cwd=ROOT, env=cluster.env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        killed = None
        deadline = time.time() + 900
        while killed is None and time.time() < deadline and proc.poll() is None:
            for task in ("poi_s0", "poi_s1"):
                try:
                    last = attempts(records, task)[-1]
                    st = json.loads((ws / "ablation" / task / "run_status.json").read_text())
                except (OSError, ValueError, KeyError):
                    continue
                # on the second node, past the checkpoint at iteration 150
                if last["node_ip"] == NODE2_IP and last["state"] == "running" and st.get("stage") == "train" \
                        and st.get("step", 0) >= 400:
                    os.kill(cluster.raylet("node2"), signal.SIGKILL)
                    killed = (task, st["step"])
                    break
            time.sleep(0.2)
        out, _ = proc.communicate(timeout=1200)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert killed is not None, "no run got going on the second node"
    assert proc.returncode == 0, out[-4000:]
    task, step = killed
    tries = attempts(records, task)
    assert [(a["node_ip"], a["state"]) for a in tries] == [(NODE2_IP, "lost"), (HEAD_IP, "done")], tries
    log = (records / "logs" / f"{task}.log").read_text()
    resumed = [int(n) for n in re.findall(r"resumed from iteration (\d+)", log)]
    # resumed from a checkpoint, not from the start; it may be past the step seen at the kill: the
    # stage job can outlive its raylet by a few checkpoints before it is fenced (measured: killed
    # at 500, resumed from 750), and what it wrote is whole (the checks below)
    assert len(resumed) == 1 and 150 <= resumed[0] < 1500 and resumed[0] >= step - 150, log[-3000:]
    assert f"[ray] {task}: attempt 2 on {HEAD_IP}" in out and "resuming from its checkpoints" in out
    assert re.search(r"\[ray\] poi_s[01] on 127\.0\.0\.[23]: train \d+/1500 \(\d+%\) ETA \d+:\d\d:\d\d", out), out
    # the same figures as the uninterrupted local runs, and nothing twice: one checkpoint and one
    # buffer per run, a training history with every report once, in order
    assert figures(ws / "ablation" / "ablation.json") == figures(share / "local" / "b" / "ablation" / "ablation.json")
    import torch

    for name in ("poi_s0", "poi_s1"):
        scr = ws / "ablation" / name / "scr"
        checkpoints, buffers = sorted(scr.glob("checkpoint-*.pt")), sorted(scr.glob("buffer-*.pt"))
        assert len(checkpoints) == 1 and len(buffers) == 1, sorted(p.name for p in scr.iterdir())
        history = [h["iteration"] for h in torch.load(checkpoints[0], weights_only=False)["history"]]
        assert history == list(range(50, 1501, 50)), history
        assert not list(scr.glob(".*"))  # no temporary file left behind
    cluster.stop("node2")  # what is left of it


def test_fencing_marks_a_job_of_a_lost_host_failed_so_that_it_resumes(tmp_path):
    """A stage job whose status still says running on another machine that left the cluster: its
    process cannot be checked from here, so the retried task marks it failed (and resumes it)."""
    from pipeline.runner.engine_ray import fence_lost_jobs
    from pipeline.workspace.job import read_status, start_job, wait_job

    workdir = tmp_path / "jobs" / "train"
    start_job("count_test", {"steps": 2, "step_seconds": 0.01}, workdir)
    assert wait_job(workdir, timeout=120).state == "finished"
    status = json.loads((workdir / "status.json").read_text())
    status.update(state="running", host="a-machine-that-left")  # as that machine's job left it
    (workdir / "status.json").write_text(json.dumps(status))
    assert read_status(workdir).active
    assert fence_lost_jobs(tmp_path, "some-other-machine") == []
    assert fence_lost_jobs(tmp_path, "a-machine-that-left") == [str(workdir)]
    st = read_status(workdir)
    assert st.state == "failed" and "left the Ray cluster" in st.error


def test_a_workspace_folder_a_node_cannot_see_is_a_clear_error(cluster, share, scenes):
    if os.geteuid() != 0:
        pytest.skip("a node that cannot see the folder needs its own mount namespace (unshare as root)")
    hidden = share / "hidden"
    hidden.mkdir()
    cluster.start("node3", NODE3_IP, hide=hidden)
    try:
        proc = run_cli("batch", scenes, "--out", hidden / "out", "--engine", "ray", "--address", cluster.address,
                       env=cluster.env)
    finally:
        cluster.stop("node3")
    assert proc.returncode == 2, proc.stdout[-2000:] + proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: node 127.0.0.4 ")
    assert f"cannot see the workspace folder {hidden / 'out'}" in lines[0]
    assert "every node must see the workspace folder" in lines[0]
    assert not (hidden / "out" / "a").exists()  # nothing ran


def test_engine_ray_without_ray_is_a_one_line_error(share, scenes):
    code = ("import sys; sys.modules['ray'] = None; from pipeline.runner.cli import main; "
            f"sys.exit(main(['run.py', 'batch', {str(scenes)!r}, '--out', {str(share / 'noray')!r}, '--engine', 'ray']))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"error: --engine ray needs the ray package, which {sys.executable} does not have: install it with "
        "`.venv/bin/python -m pip install -r requirements-ray.txt` (bash scripts/setup_env.sh does)"]


@pytest.mark.skipif(shutil.which("blender") is None, reason="no blender binary on the PATH (CI installs Debian's)")
def test_blender_runs_the_ray_driver_in_the_job_python(cluster, share, scenes):
    """``blender -b -P pipeline/run.py -- batch ... --engine ray``: Blender's process hands the
    command to the job Python (the .venv beside the project); the scenes are current, so the
    cluster's tasks skip every stage and the table is the same."""
    proc = subprocess.run(["blender", "-b", "--factory-startup", "-P", str(RUN), "--", "batch", str(scenes), "--out",
                           str(share / "ray"), "--engine", "ray", "--address", cluster.address],
                          cwd=ROOT, capture_output=True, text=True, timeout=900, env=cluster.env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert f"[ray] Blender: the Ray driver runs in the job Python {ROOT / '.venv' / 'bin' / 'python'}" in proc.stdout
    assert "[ray] what ran where:" in proc.stdout
    assert rows(share / "ray") == rows(share / "local")
    log = (share / "ray" / "ray" / "logs" / "a.log").read_text()
    assert "[train] up to date, skipped" in log  # this run's tasks found every stage current
