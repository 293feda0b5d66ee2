"""When a stage is current (pipeline.stages.base): settings, upstream results, input file contents
and its own outputs; a stage refuses to run while one it depends on is not current.

The first tests use small real stages (functions writing real files in a real workspace); the
last ones run the pipeline's own stages on real redkitchen frames through run.py in subprocesses.
"""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.core.config import build_config
from pipeline.core.errors import StageError
from pipeline.workspace.workspace import Workspace
from pipeline.stages import run_stage, stale_reason
from pipeline.stages.base import Stage, StageContext, file_signature, why_not_current

ROOT = Path(__file__).resolve().parents[1]
RUN = ROOT / "pipeline" / "run.py"
PY = sys.executable


def _stage(name, calls, depends=(), sections=("novel",), fail=False, inputs=None):
    def run(ctx):
        calls.append(name)
        if fail:
            raise RuntimeError("boom")
        out = ctx.ws.root / f"{name}.txt"
        out.write_text(str(ctx.config["novel"]["count"]))
        return {"outputs": [out.name], "value": ctx.config["novel"]["count"]}

    return Stage(name, run, sections=sections, depends=depends, inputs=inputs)


def _ctx(tmp_path, cfg=None):
    return StageContext(Workspace(tmp_path), cfg or build_config(), log=lambda m: None)


def test_stage_skips_when_unchanged_and_reruns_when_settings_change(tmp_path):
    calls = []
    a = _stage("a", calls)
    b = _stage("b", calls, depends=("a",), sections=())
    reg = {"a": a, "b": b}
    ctx = _ctx(tmp_path)
    assert not run_stage(ctx, a, registry=reg).skipped
    assert not run_stage(ctx, b, registry=reg).skipped
    assert run_stage(ctx, a, registry=reg).skipped and run_stage(ctx, b, registry=reg).skipped
    assert calls == ["a", "b"]
    # a setting of a's section changes: a reruns, and b (which reads a) reruns too
    ctx2 = _ctx(tmp_path, build_config(overrides=["novel.count=7"]))
    assert why_not_current(ctx2, a) == "its settings changed (novel)"
    assert not run_stage(ctx2, a, registry=reg).skipped
    assert why_not_current(ctx2, b) == "the 'a' stage it reads from has new results"
    assert not run_stage(ctx2, b, registry=reg).skipped
    assert calls == ["a", "b", "a", "b"]
    m = json.loads(ctx.ws.manifest_path.read_text())
    assert m["stages"]["a"]["summary"]["value"] == 7 and m["stages"]["a"]["status"] == "done"
    assert m["stages"]["a"]["seconds"] >= 0 and "peak_rss_mb" in m["stages"]["a"]


def test_missing_or_edited_output_and_failure_rerun(tmp_path):
    calls = []
    a = _stage("a", calls)
    ctx = _ctx(tmp_path)
    run_stage(ctx, a, registry={"a": a})
    (tmp_path / "a.txt").unlink()
    assert why_not_current(ctx, a) == "its output a.txt is missing"
    assert not run_stage(ctx, a, registry={"a": a}).skipped
    (tmp_path / "a.txt").write_text("edited by hand")
    assert why_not_current(ctx, a) == "its output a.txt was changed after the stage wrote it"
    bad = _stage("bad", calls, fail=True)
    with pytest.raises(RuntimeError):
        run_stage(ctx, bad, registry={"bad": bad})
    entry = ctx.ws.stage_entry("bad")
    assert entry["status"] == "failed" and "boom" in entry["error"]
    assert why_not_current(ctx, bad) == "its last run failed"


def test_an_input_file_edited_in_place_reruns_the_stage(tmp_path):
    src = tmp_path / "cameras.txt"
    src.write_text("1 PINHOLE 640 480 500 500 320 240\n")
    calls = []
    a = _stage("a", calls, inputs=lambda ctx: [src])
    ctx = _ctx(tmp_path / "ws")
    run_stage(ctx, a, registry={"a": a})
    assert run_stage(ctx, a, registry={"a": a}).skipped
    st = src.stat()
    src.write_text("1 PINHOLE 640 480 501 500 320 240\n")  # same size, same mtime: content decides
    os.utime(src, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert why_not_current(ctx, a) == f"its input {src.resolve()} changed"
    assert not run_stage(ctx, a, registry={"a": a}).skipped
    assert calls == ["a", "a"]


def test_the_same_input_files_elsewhere_are_the_same_inputs(tmp_path):
    """A clone whose .venv (the demo's photographs) sits elsewhere, or a dataset moved: the files
    are keyed by their place in their common folder, so nothing reruns and the output key (which
    the stages downstream compare) is unchanged; an edit in the new place still reruns."""
    import shutil

    from pipeline.stages.base import relative_inputs

    first = tmp_path / "clone_a" / ".venv" / "world"
    (first / "sub").mkdir(parents=True)
    (first / "forest.exr").write_bytes(b"forest" * 100)
    (first / "sub" / "city.exr").write_bytes(b"city" * 100)
    second = tmp_path / "elsewhere" / "venv2" / "world"
    shutil.copytree(first, second)
    where = {"folder": first}
    calls = []
    a = _stage("a", calls, inputs=lambda ctx: sorted(p for p in where["folder"].rglob("*") if p.is_file()))
    b = _stage("b", calls, depends=("a",), sections=())
    reg = {"a": a, "b": b}
    ctx = _ctx(tmp_path / "ws")
    run_stage(ctx, a, registry=reg)
    run_stage(ctx, b, registry=reg)
    key = ctx.ws.stage_entry("a")["output_key"]
    recorded = ctx.ws.stage_entry("a")["inputs"]
    assert set(relative_inputs(recorded)) == {"forest.exr", "sub/city.exr"}
    where["folder"] = second
    assert why_not_current(ctx, a) is None
    # run anyway (as a re-run from the other clone would): same output key, b stays current
    assert not run_stage(ctx, a, registry=reg, force=True).skipped
    assert ctx.ws.stage_entry("a")["output_key"] == key
    assert why_not_current(ctx, b) is None and run_stage(ctx, b, registry=reg).skipped
    assert calls == ["a", "b", "a"]
    # an edit in the new place is a change, named where the file is now
    (second / "sub" / "city.exr").write_bytes(b"town" * 100)
    assert why_not_current(ctx, a) == f"its input {(second / 'sub' / 'city.exr').resolve()} changed"
    (second / "sub" / "city.exr").unlink()
    assert why_not_current(ctx, a) == "its input sub/city.exr changed"
    # a lone file is keyed by its name, whichever folder holds it
    assert relative_inputs({"/x/y/cameras.txt": [3, "ab"]}) == relative_inputs({"/z/cameras.txt": [3, "ab"]})


def test_a_stage_refuses_to_run_while_a_stage_it_reads_is_not_current(tmp_path):
    calls = []
    a = _stage("a", calls)
    b = _stage("b", calls, depends=("a",), sections=())
    reg = {"a": a, "b": b}
    ctx = _ctx(tmp_path)
    with pytest.raises(StageError, match="needs the 'a' stage, which is not current: it has not run yet; run 'a' first"):
        run_stage(ctx, b, registry=reg)
    run_stage(ctx, a, registry=reg)
    ctx.ws.update_stage("a", status="running")  # as a killed job leaves it
    with pytest.raises(StageError, match="its last run was interrupted"):
        run_stage(ctx, b, registry=reg)
    assert calls == ["a"]


def test_a_stage_below_a_stale_one_is_not_current_before_that_one_runs_again(tmp_path):
    # as after re-sampling and rendering: render has new results, train has not run again, so
    # evaluate and report (which read train) are not current either, and refuse naming train
    calls = []
    a = _stage("a", calls)
    b = _stage("b", calls, depends=("a",), sections=())
    c = _stage("c", calls, depends=("b",), sections=())
    reg = {"a": a, "b": b, "c": c}
    ctx = _ctx(tmp_path)
    for s in (a, b, c):
        run_stage(ctx, s, registry=reg)
    assert [stale_reason(ctx, s, reg) for s in (a, b, c)] == [None, None, None]
    ctx2 = _ctx(tmp_path, build_config(overrides=["novel.count=7"]))
    run_stage(ctx2, a, registry=reg)
    assert why_not_current(ctx2, c) is None  # its own record is unchanged ...
    assert stale_reason(ctx2, b, reg) == "the 'a' stage it reads from has new results"
    assert stale_reason(ctx2, c, reg) == ("the 'b' stage it depends on is not current "
                                          "(the 'a' stage it reads from has new results)")  # ... but b is stale
    with pytest.raises(StageError, match="needs the 'b' stage, which is not current: the 'a' stage it reads "
                                         "from has new results; run 'b' first"):
        run_stage(ctx2, c, registry=reg)
    assert calls == ["a", "b", "c", "a"]
    run_stage(ctx2, b, registry=reg)
    assert not run_stage(ctx2, c, registry=reg).skipped and stale_reason(ctx2, c, reg) is None


def test_file_signature_hashes_small_files_and_stats_large_ones(tmp_path):
    small = tmp_path / "s.bin"
    small.write_bytes(b"x" * 100)
    big = tmp_path / "b.bin"
    with open(big, "wb") as f:
        f.truncate(5 << 20)
    assert file_signature(small)[0] == 100 and isinstance(file_signature(small)[1], str)
    assert file_signature(big) == [5 << 20, big.stat().st_mtime_ns]
    assert file_signature(tmp_path / "nope") is None


# ------------------------------------------------------------------------------- the real stages

def test_an_edited_colmap_model_reruns_the_capture_stage(tmp_path, maupertuis):
    import shutil

    from pipeline.stages import capture as capture_stage
    from pipeline.stages import run_pipeline

    model = tmp_path / "maupertuis"
    shutil.copytree(maupertuis, model)
    cfg = build_config(overrides=[f'scene.source="colmap"', f'scene.path="{model / "reconstruction"}"',
                                  f'scene.images="{model / "images"}"', "scene.query_every=0"])
    ws = tmp_path / "ws"
    run_pipeline(ws, cfg, ["capture"], log=lambda m: None)
    ctx = StageContext(Workspace(ws), cfg, log=lambda m: None)
    names = {p.name for p in capture_stage.inputs(ctx)}
    assert {"cameras.txt", "images.txt", "points3D.txt", "00.jpg", "03.jpg"} <= names
    assert why_not_current(ctx, capture_stage.STAGE) is None
    cams = model / "reconstruction" / "cameras.txt"
    cams.write_text(cams.read_text().replace("SIMPLE_PINHOLE 1919 1079 ", "SIMPLE_PINHOLE 1919 1079 1"))
    assert "cameras.txt changed" in why_not_current(ctx, capture_stage.STAGE)
    out = run_pipeline(ws, cfg, ["capture"], log=lambda m: None)
    assert not out[0].skipped


def _cli(*args, timeout=900):
    return subprocess.run([PY, str(RUN), *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def rk_ws(tmp_path_factory, redkitchen):
    """A small redkitchen workspace (16 frames, a tiny 3DGS model, 4 novel views, rendered)."""
    root = tmp_path_factory.mktemp("currency")
    conf = root / "rk.toml"
    conf.write_text(f"""
[scene]
source = "7scenes"
path = "{redkitchen}"
max_frames = 16
query_every = 8
depth_points = 3000
[gaussians]
iterations = 60
max_side = 80
max_gaussians = 4000
[novel]
count = 4
min_coverage = 0.0
[scr]
iterations = 400
head_width = 64
[scr.buffer]
image_height = 120
samples_per_image = 256
""")
    ws = root / "ws"
    for stage in ("capture", "gaussians", "sample", "render"):
        proc = _cli(stage, "-w", str(ws), "-c", str(conf))
        assert proc.returncode == 0, proc.stdout + proc.stderr
    return ws, conf


def _exr_poses(ws):
    from pipeline.io.exr import read_view_exr

    out = {}
    for p in sorted((ws / "novel" / "exr").glob("*.exr")):
        v = read_view_exr(p)
        out[p.stem] = (np.asarray(v.R), np.asarray(v.t))
    return out


def _views(ws):
    from pipeline.core.capture import read_capture_json

    return {v.name: v for v in read_capture_json(ws / "novel" / "views.json").views}


def _render_summary(ws):
    return json.loads((ws / "manifest.json").read_text())["stages"]["render"]["summary"]


@pytest.mark.slow
def test_status_says_which_stages_are_current_and_why_the_others_are_not(rk_ws):
    ws, _ = rk_ws
    proc = _cli("status", "-w", str(ws))
    assert proc.returncode == 0, proc.stderr
    lines = {line.split()[0]: line for line in proc.stdout.splitlines() if line.strip()}
    assert list(lines) == ["capture", "gaussians", "sample", "render", "train", "evaluate", "report"]
    for name in ("capture", "gaussians", "sample", "render"):
        assert lines[name].split()[1] == "done" and lines[name].endswith("current"), lines[name]
    assert lines["train"].endswith("to run: it has not run yet")
    proc = _cli("status", "-w", str(ws), "--set", "render.backend=cpu")
    lines = {line.split()[0]: line for line in proc.stdout.splitlines() if line.strip()}
    assert lines["render"].endswith("to run: its settings changed (render)") and lines["sample"].endswith("current")


@pytest.mark.slow
def test_currency_is_judged_without_the_openexr_module(rk_ws):
    """Blender's process decides whether stages are current but must never load the pip OpenEXR
    module (it crashes Blender): the whole check runs here with OpenEXR blocked."""
    ws, _ = rk_ws
    code = ("import json, sys; sys.modules['OpenEXR'] = None\n"
            "from pipeline.core.config import build_config\n"
            "from pipeline.stages import stage_status\n"
            f"cfg = build_config(base=json.load(open({str(ws / 'config.json')!r})))\n"
            f"print(json.dumps(stage_status({str(ws)!r}, cfg)))\n")
    proc = subprocess.run([PY, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    status = dict(json.loads(proc.stdout))
    assert status["render"] is None and status["capture"] is None


@pytest.mark.slow
def test_rerender_follows_the_views_and_the_model_and_nothing_else(rk_ws):
    ws, conf = rk_ws
    views, poses = _views(ws), _exr_poses(ws)
    assert set(poses) == set(views) and len(views) == 4
    # nothing changed: skipped; forced: the job renders none of the views again
    proc = _cli("render", "-w", str(ws))
    assert proc.returncode == 0 and "[render] up to date, skipped" in proc.stdout, proc.stdout + proc.stderr
    mtimes = {p.name: p.stat().st_mtime_ns for p in (ws / "novel" / "exr").glob("*.exr")}
    proc = _cli("render", "-w", str(ws), "--force")
    assert proc.returncode == 0, proc.stderr
    assert {"rendered": 0, "kept": 4, "removed": 0}.items() <= _render_summary(ws).items()
    assert {p.name: p.stat().st_mtime_ns for p in (ws / "novel" / "exr").glob("*.exr")} == mtimes
    # fewer, other views: render refuses until sample has run, then renders exactly what changed
    proc = _cli("render", "-w", str(ws), "--set", "novel.count=3", "--set", "novel.seed=5")
    assert proc.returncode == 2 and "needs the 'sample' stage, which is not current: its settings changed" in proc.stderr
    for stage in ("sample", "render"):
        proc = _cli(stage, "-w", str(ws), "--set", "novel.count=3", "--set", "novel.seed=5")
        assert proc.returncode == 0, proc.stdout + proc.stderr
    views, poses = _views(ws), _exr_poses(ws)
    assert set(poses) == set(views) and len(views) == 3  # no orphan EXR
    for name, v in views.items():
        np.testing.assert_allclose(poses[name][0], v.R, atol=1e-9)
        np.testing.assert_allclose(poses[name][1], v.t, atol=1e-9)
    s = _render_summary(ws)
    assert s["removed"] == 1 and s["rendered"] + s["kept"] == 3 and s["rendered"] >= 1
    # another Gaussian model (sampling reads the model too: same poses at min_coverage 0): every view again
    for stage in ("gaussians", "sample", "render"):
        proc = _cli(stage, "-w", str(ws), "--set", "gaussians.seed=1")
        assert proc.returncode == 0, proc.stdout + proc.stderr
    assert {"rendered": 3, "kept": 0, "removed": 0}.items() <= _render_summary(ws).items()


@pytest.mark.slow
def test_evaluate_is_refused_after_a_killed_training_and_works_after_the_resume(rk_ws):
    ws, _ = rk_ws
    launcher = subprocess.Popen([PY, str(RUN), "train", "-w", str(ws)], cwd=ROOT, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, start_new_session=True)
    status = ws / "jobs" / "train" / "status.json"
    progress = ws / "jobs" / "train" / "progress.jsonl"
    deadline = time.time() + 600
    while time.time() < deadline:  # wait for the job to train (a checkpoint or progress past the start)
        if progress.is_file() and '"step"' in progress.read_text() and status.is_file():
            break
        time.sleep(0.5)
    pid = json.loads(status.read_text())["pid"]
    os.kill(pid, signal.SIGKILL)
    os.killpg(launcher.pid, signal.SIGKILL)
    launcher.wait(timeout=60)
    proc = _cli("evaluate", "-w", str(ws))
    assert proc.returncode == 2
    assert "needs the 'train' stage, which is not current: its last run was interrupted; run 'train' first" in proc.stderr
    assert "Traceback" not in proc.stderr
    proc = _cli("train", "-w", str(ws))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "resuming" in proc.stdout
    proc = _cli("evaluate", "-w", str(ws))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert json.loads((ws / "eval" / "summary.json").read_text())["frames"] == 2
    # re-sampled and rendered: train has not run again, so neither evaluate nor report is current
    proc = _cli("report", "-w", str(ws))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    for stage in ("sample", "render"):
        proc = _cli(stage, "-w", str(ws), "--set", "novel.seed=9")
        assert proc.returncode == 0, proc.stdout + proc.stderr
    proc = _cli("status", "-w", str(ws))
    rows = {line.split()[0]: line for line in proc.stdout.splitlines() if line.split()}
    assert "to run: " in rows["train"], proc.stdout
    for stage in ("evaluate", "report"):
        assert "the 'train' stage it depends on is not current" in rows[stage], proc.stdout
    proc = _cli("report", "-w", str(ws))
    assert proc.returncode == 2 and "up to date" not in proc.stdout
    assert "needs the 'train' stage, which is not current: " in proc.stderr, proc.stderr
    assert "run 'train' first" in proc.stderr and "Traceback" not in proc.stderr


def test_training_in_mode_base_does_not_need_the_rendered_views():
    from pipeline.stages import train

    assert train.STAGE.dependencies({"scr": {"mode": "base"}}) == ("capture",)
    assert train.STAGE.dependencies({"scr": {"mode": "poi"}}) == ("capture", "render")


def test_a_truncated_manifest_is_an_error_naming_it(tmp_path):
    from pipeline.core.errors import InputError

    calls = []
    a = _stage("a", calls)
    ctx = _ctx(tmp_path)
    run_stage(ctx, a, registry={"a": a})
    text = ctx.ws.manifest_path.read_text()
    ctx.ws.manifest_path.write_text(text[: len(text) // 2])
    with pytest.raises(InputError, match=r"manifest.json: unreadable workspace manifest .*delete it to rerun"):
        run_stage(ctx, a, registry={"a": a})
    ctx.ws.manifest_path.write_text("[1, 2]")
    with pytest.raises(InputError, match="manifest.json: not a PoI workspace manifest"):
        ctx.ws.read_manifest()
