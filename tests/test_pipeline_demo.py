"""The headless pipeline end to end: the demo at reduced size (``--small``), run as a user runs it.

Real parts only: ``pipeline/run.py`` in a subprocess (bpy module, and a real ``blender -b -P``
where one is on the PATH), Cycles renders of the demo room, the background jobs, real EXR files
read back by OpenEXR, the saved ``scene.blend`` opened by Blender. The tests share one workspace
and run in file order: the full run, a rerun that skips everything, a settings change that reruns
only what depends on it, and a run killed during SCR training that resumes.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow  # end to end: left out of `scripts/test.sh --quick`

ROOT = Path(__file__).resolve().parents[1]
RUN = ROOT / "pipeline" / "run.py"
STAGES = ["capture", "gaussians", "sample", "render", "train", "evaluate", "report"]
SMALL = {"mapping": 16, "query": 4, "novel": 8, "width": 96, "height": 72}


def run_cli(*args, timeout=1200, **kw):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run([sys.executable, str(RUN), *args], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=timeout, **kw)


def manifest(ws: Path) -> dict:
    return json.loads((ws / "manifest.json").read_text())["stages"]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    ws = tmp_path_factory.mktemp("demo") / "ws"
    proc = run_cli("demo", "--small", "--workspace", str(ws))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return ws, proc.stdout


def test_demo_runs_every_stage_and_prints_where_the_outputs_are(demo):
    ws, out = demo
    m = manifest(ws)
    assert [n for n in STAGES if m[n]["status"] == "done"] == STAGES
    assert "Outputs:" in out and str(ws / "report" / "report.md") in out and str(ws / "scene.blend") in out
    assert m["capture"]["summary"]["mapping"] == SMALL["mapping"] and m["capture"]["summary"]["query"] == SMALL["query"]
    # the Gaussians were trained, and generalise to the held-out query views of the room
    g = m["gaussians"]["summary"]
    assert g["gaussians"] > 2000 and g["heldout"]["psnr"] > 15.0, g  # the sparse-point start: ~10 dB
    # one checkpoint, named by the settings (another setting must not resume this model)
    assert len(list((ws / "gaussians").glob("checkpoint-*.pt"))) == 1
    # every torch stage ran in a job process whose peak memory is recorded
    assert all(m[n]["summary"]["job_peak_rss_mb"] > 50 for n in ("gaussians", "render", "train", "evaluate"))


def test_novel_view_exrs_carry_render_depth_and_poi_layers(demo):
    from pipeline.io.exr import read_view_exr

    ws, _ = demo
    files = sorted((ws / "novel" / "exr").glob("*.exr"))
    assert len(files) == SMALL["novel"]
    fractions = json.loads((ws / "novel" / "poi_summary.json").read_text())
    errors = []
    for f in files:
        exr = read_view_exr(f)
        L = exr.layers
        assert {"Beauty", "Depth", "POI", "ReprojError", "SceneCoord"} <= set(L)
        beauty, depth, poi = L["Beauty"], np.asarray(L["Depth"]), np.asarray(L["POI"])
        assert beauty.shape == (SMALL["height"], SMALL["width"], 4)
        covered = beauty[..., 3] > 0.5
        # inside a 4 x 3 x 2.5 m room every surface is closer than the room's diagonal
        assert covered.mean() > 0.5 and np.all((depth[covered] > 0.05) & (depth[covered] < 5.7))
        assert set(np.unique(poi)) <= {0.0, 1.0}
        assert abs(float((poi >= 0.5).mean()) - fractions[f.stem]) < 1e-6
        err = np.asarray(L["ReprojError"])
        assert np.all(np.isfinite(err[covered & (poi >= 0.5)]))
        errors.append((err[(poi >= 0.5) & np.isfinite(err)], err[(poi < 0.5) & np.isfinite(err)]))
        assert (ws / "novel" / "masks" / f"{f.stem}.png").is_file()
    # the filter kept the consistent pixels: their final reprojection error is the lower one
    kept = np.concatenate([k for k, _ in errors])
    rejected = np.concatenate([r for _, r in errors])
    assert len(kept) and len(rejected) and np.median(kept) < np.median(rejected)
    train = manifest(ws)["train"]["summary"]
    assert train["mode"] == "poi" and 0 <= train["poi_fraction"] <= 1 and train["gate_opened_at"] is not None
    from pipeline.scr.precision import precision_name  # what this CPU computes in (tests/test_precision.py)
    assert train["precision"] == precision_name("cpu", None)


def test_report_localisation_and_plots(demo):
    import cv2

    ws, _ = demo
    s = json.loads((ws / "eval" / "summary.json").read_text())
    assert s["frames"] == SMALL["query"]
    for key in ("median_translation_cm", "median_rotation_deg", "recall_10cm_5deg", "recall_5cm_5deg",
                "recall_2cm_2deg", "recall_1cm_1deg"):
        assert key in s and np.isfinite(s[key]) or s[key] == float("inf")
    rows = (ws / "eval" / "poses.csv").read_text().splitlines()
    assert len(rows) == 1 + SMALL["query"]
    img = cv2.imread(str(ws / "eval" / "errors.png"))
    assert img is not None and img.shape[0] > 200 and img.std() > 5  # a drawn plot, not a blank file
    report = (ws / "report" / "report.md").read_text()
    assert "median" in report.lower() and "poi" in report.lower()


def test_report_puts_base_and_the_default_mode_side_by_side(demo):
    """The demo trains base beside the default mode on the same capture (compare/base/), and the
    report has one table with both modes' figures, a sentence with the difference, one plot with
    both CDFs and trajectories, the masks over the renders, and its stage table in pipeline order."""
    import cv2

    ws, _ = demo
    poi = json.loads((ws / "eval" / "summary.json").read_text())
    base = json.loads((ws / "compare" / "base" / "eval" / "summary.json").read_text())
    sub = manifest(ws / "compare" / "base")
    assert sub["train"]["summary"]["mode"] == "base" and sub["train"]["summary"]["novel_total"] == 0
    assert sub["capture"]["output_key"] == manifest(ws)["capture"]["output_key"]  # the same capture
    report = (ws / "report" / "report.md").read_text()
    rows = {line.split("|")[1].strip(): line for line in report.splitlines() if line.startswith("| poi") or line.startswith("| base")}
    assert set(rows) >= {"poi (default)", "base"}, report
    for label, s in (("poi (default)", poi), ("base", base)):
        cells = [c.strip() for c in rows[label].split("|")[1:-1]]
        assert cells[1] == str(SMALL["query"]) and cells[2] == f"{s['median_translation_cm']:.2f}"
        assert cells[3] == f"{s['median_rotation_deg']:.2f}" and f"{100 * s['recall_10cm_5deg']:.1f} %" in cells
    assert "localises the 4 queries at" in report and "for **base**" in report
    stage_rows = [line.split("|")[1].strip() for line in report.split("## Stages")[1].split("##")[0].splitlines()
                  if line.startswith("| ") and not line.startswith("| stage")]
    assert stage_rows == STAGES, stage_rows
    assert "| report | (this page) |" in report and "running" not in report
    for png in ("localisation.png", "poi_masks.png"):
        assert f"]({png})" in report
        img = cv2.imread(str(ws / "report" / png))
        assert img is not None and img.shape[0] > 150 and img.std() > 5


def test_demo_trains_both_modes_at_once_on_a_share_of_the_threads(demo):
    """The demo's poi run holds its novel pixels until the gate, so up to there it is base's own
    computation: it trains that part alone with every thread (scr.threads, 2), hands base its state
    at the gate (compare/base/fork.json, base's checkpoint), and from there the two train side by
    side (their train stages overlap in time), base with half of the threads. The shares are not
    in config.json, so the workspace stays what `all` with the same config computes (the batch test
    checks it reruns nothing). That the fork is base's own run bit for bit: tests/test_scr_train.py."""
    ws, _ = demo
    own, base = manifest(ws)["train"], manifest(ws / "compare" / "base")["train"]
    assert own["started"] < base["started"] < own["finished"] and base["started"] < own["finished"], (own, base)
    gate = own["summary"]["gate_opened_at"]
    assert gate is not None
    assert json.loads((ws / "compare" / "base" / "fork.json").read_text()) == {"forked_at": gate + 1, "reason": ""}
    assert f"base mode forked at iteration {gate + 1}" in (ws / "jobs" / "train" / "log.txt").read_text()
    assert f"resumed from iteration {gate + 1}" in (ws / "compare" / "base" / "jobs" / "train" / "log.txt").read_text()
    assert base["summary"]["iterations"] == own["summary"]["iterations"]
    for w, threads in ((ws, 2), (ws / "compare" / "base", 1)):
        job = json.loads((w / "jobs" / "train" / "job.json").read_text())
        assert job["params"]["config"]["scr"]["threads"] == threads
        assert "threads" not in json.loads((w / "config.json").read_text())["scr"]


def test_scene_blend_opens_with_capture_novel_cameras_and_gaussians(demo):
    ws, _ = demo
    gaussians = manifest(ws)["gaussians"]["summary"]["gaussians"]
    code = f"""
import bpy, json
bpy.ops.wm.open_mainfile(filepath={str(ws / 'scene.blend')!r})
cams = [o for o in bpy.data.objects if o.type == 'CAMERA']
novel = [o for o in cams if o.get('poi_exr_path')]
g = bpy.data.objects.get('PoI Gaussians')
print(json.dumps({{"cameras": len(cams), "novel": len(novel), "exr_exist": all(__import__('os').path.isfile(o['poi_exr_path']) for o in novel),
                   "gaussians": len(g.data.vertices) if g is not None else 0,
                   "room": 'PoI Demo Room' in bpy.data.collections}}))
import os; os._exit(0)
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    assert info == {"cameras": SMALL["mapping"] + SMALL["query"] + SMALL["novel"], "novel": SMALL["novel"],
                    "exr_exist": True, "gaussians": gaussians, "room": True}


def test_rerun_skips_every_finished_stage(demo):
    ws, _ = demo
    before = manifest(ws)
    proc = run_cli("demo", "--small", "--workspace", str(ws))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert all(f"[{n}] up to date, skipped" in proc.stdout for n in STAGES), proc.stdout
    assert all(f"[base] [{n}] up to date, skipped" in proc.stdout for n in ("train", "evaluate")), proc.stdout
    after = manifest(ws)
    assert all(after[n]["finished"] == before[n]["finished"] for n in STAGES)


def test_batch_collects_every_scene_into_one_table_and_reports_failures(demo, tmp_path):
    """Two scenes: the demo workspace itself (its config file equals ``demo --small``, so every stage
    is current) and a scene whose COLMAP folder does not exist."""
    from pipeline.runner.cli import SMALL_DEMO
    from pipeline.core.config import deep_merge

    ws, _ = demo
    before = manifest(ws)
    cfg = tmp_path / "small.json"
    cfg.write_text(json.dumps(deep_merge(SMALL_DEMO, {"scene": {"source": "demo", "name": "demo room"}})))
    missing = tmp_path / "no_such_model"
    spec = tmp_path / "scenes.toml"
    spec.write_text(f'[[scene]]\nname = "{ws.name}"\nconfig = "{cfg}"\n\n'
                    f'[[scene]]\nname = "broken"\nset = ["scene.source=colmap", "scene.path={missing}"]\n')
    proc = run_cli("batch", str(spec), "--out", str(ws.parent))
    assert proc.returncode == 1  # one scene failed
    assert f"scene broken failed" in proc.stderr and str(missing) in proc.stderr
    import csv

    rows = {r["scene"]: r for r in csv.DictReader(open(ws.parent / "results.csv"))}
    assert rows[ws.name]["status"] == "done" and rows["broken"]["status"].startswith("failed")
    summary = json.loads((ws / "eval" / "summary.json").read_text())
    assert float(rows[ws.name]["median_translation_cm"]) == pytest.approx(summary["median_translation_cm"])
    assert all(manifest(ws)[n]["finished"] == before[n]["finished"] for n in STAGES)  # nothing reran
    assert "| broken |" in (ws.parent / "results.md").read_text()


def test_changed_setting_reruns_only_the_stages_that_depend_on_it(demo):
    ws, _ = demo
    before = manifest(ws)
    proc = run_cli("demo", "--small", "--workspace", str(ws), "--set", "evaluate.ransac=cv2")
    assert proc.returncode == 0, proc.stderr[-2000:]
    after = manifest(ws)
    for n in ("capture", "gaussians", "sample", "render", "train"):
        assert f"[{n}] up to date, skipped" in proc.stdout and after[n]["finished"] == before[n]["finished"]
    for n in ("evaluate", "report"):
        assert after[n]["finished"] > before[n]["finished"]
    # the compared base run is localised again with the new solver, not trained again
    assert "[base] [train] up to date, skipped" in proc.stdout and "[base] [evaluate] localise" in proc.stdout


def test_ablation_modes_on_the_demo_workspace(demo):
    """base / poi / por, plus 3dgs+poi because the EXRs carry a Refined layer (added here from the
    render itself, so the fixture's workspace needs no second render stage)."""
    from pipeline.io.exr import add_layers, read_view_exr

    ws, _ = demo
    for f in sorted((ws / "novel" / "exr").glob("*.exr")):
        beauty = read_view_exr(f).layers["Beauty"][..., :3]
        add_layers(f, stage="test-refined", refined=np.ascontiguousarray(beauty * 0.9))
    proc = run_cli("ablation", "--small", "--workspace", str(ws), "--modes", "base,poi,por,poi_3dgs", "--seeds", "0")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    result = json.loads((ws / "ablation" / "ablation.json").read_text())
    runs, table = result["runs"], result["table"]
    assert sorted(runs) == ["base_s0", "poi_3dgs_s0", "poi_s0", "por_s0"]
    assert runs["base_s0"]["train"]["novel_total"] == 0  # base never reads the novel views
    kept = runs["poi_s0"]["train"]["poi_kept"]
    assert runs["por_s0"]["train"]["poi_kept"] == kept  # por keeps as many random pixels as poi
    assert runs["poi_3dgs_s0"]["train"]["novel_total"] > 0
    for run in runs.values():
        assert run["eval"]["frames"] == SMALL["query"]
    md = (ws / "ablation" / "ablation.md").read_text()
    assert "| 3dgs+poi |" in md and "| warp+poi |" in md and "| base |" in md  # the demo's refiner names the row
    assert set(table) == {"base", "poi", "por", "poi_3dgs"}
    paired = result["paired"]  # poi against each other mode on the shared seed
    assert set(paired) == {"base", "por", "poi_3dgs"}
    assert paired["base"]["mean_cm"] == pytest.approx(runs["poi_s0"]["eval"]["median_translation_cm"]
                                                      - runs["base_s0"]["eval"]["median_translation_cm"])
    assert "| poi - base | 1 |" in md
    # the demo's poi run holds the novel pixels until its gate, so it ran first and handed base its state
    # there: base trained only the part after it (its equality to a base run from the start:
    # tests/test_scr_train.py::test_base_fork_at_the_gate_equals_a_base_run_from_the_start)
    forked = json.loads((ws / "ablation" / "base_s0" / "fork.json").read_text())["forked_at"]
    assert forked is not None and 0 < forked < 300
    assert f"[poi_s0] base mode forked at iteration {forked}" in proc.stdout
    assert f"[base_s0] resumed from iteration {forked}" in proc.stdout
    assert proc.stdout.index("[ablation] poi_s0") < proc.stdout.index("[ablation] base_s0")


def test_ctrl_c_in_an_ablation_says_so_in_one_line_and_the_rerun_resumes(demo):
    """The local ablation trains in its own process: Ctrl-C (SIGINT to its process group, as a
    terminal sends it) ends it with exit status 130 and one line, no traceback, and the same
    command then resumes the run from its checkpoint."""
    ws, _ = demo
    args = ["ablation", "--small", "--workspace", str(ws), "--modes", "poa", "--seeds", "5"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    # SIGINT as a terminal leaves it (a test runner started in the background may ignore it, and an
    # ignored signal is inherited)
    proc = subprocess.Popen([sys.executable, str(RUN), *args], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    seen = ""
    for line in proc.stdout:  # progress lines "[poa_s5] N/300 ...": past the first checkpoints (every 50)
        seen += line
        m = re.search(r"\[poa_s5\] (\d+)/300", line)
        if m and int(m.group(1)) >= 120:
            break
    assert proc.poll() is None, seen[-3000:]
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, (out[-2000:], err[-2000:])
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith("interrupted: finished stages"), err
    resumed = run_cli(*args)
    assert resumed.returncode == 0, resumed.stdout[-3000:] + resumed.stderr[-2000:]
    assert re.search(r"\[poa_s5\] resumed from iteration (\d+)", resumed.stdout), resumed.stdout[-3000:]
    assert json.loads((ws / "ablation" / "poa_s5" / "result.json").read_text())["train"]["iterations"] == 300


def test_run_killed_during_scr_training_resumes_without_redoing_earlier_stages(demo):
    ws, _ = demo
    before = manifest(ws)
    args = ["demo", "--small", "--workspace", str(ws), "--set", "scr.iterations=600", "--set", "scr.seed=1"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, str(RUN), *args], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    status_file = ws / "jobs" / "train" / "status.json"
    deadline = time.time() + 600
    step = 0
    while time.time() < deadline and proc.poll() is None:
        try:
            st = json.loads(status_file.read_text())
            # a new job of the changed settings, past its first checkpoint (every 60 iterations)
            if st.get("total") == 600 and st.get("step", 0) >= 150:
                step = st["step"]
                job_pid = st["pid"]
                break
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.2)
    assert step >= 150, f"training never got going: {proc.poll()} {status_file}"
    # a hard stop of everything: the runner and the detached training job
    os.killpg(proc.pid, signal.SIGKILL)
    os.kill(job_pid, signal.SIGKILL)
    proc.wait()
    assert manifest(ws)["train"]["status"] == "running"
    resumed = run_cli(*args)
    assert resumed.returncode == 0, resumed.stdout[-3000:] + resumed.stderr[-2000:]
    after = manifest(ws)
    for n in ("capture", "gaussians", "sample", "render"):
        assert f"[{n}] up to date, skipped" in resumed.stdout and after[n]["finished"] == before[n]["finished"]
    assert "resuming the failed job from its checkpoint" in resumed.stdout
    log = (ws / "jobs" / "train" / "log.txt").read_text()
    resumed_at = [int(n) for n in re.findall(r"resumed from iteration (\d+)", log)]
    assert resumed_at and 60 <= resumed_at[-1] <= step, log[-2000:]
    assert after["train"]["status"] == "done" and after["train"]["summary"]["iterations"] == 600
    assert after["report"]["status"] == "done"


ADDON_RUN = r"""
import bpy, addon_utils, json, os, sys
from pathlib import Path
root, repo_dir, blend, ws2 = sys.argv[-4:]
(Path(repo_dir) / "poi_filter").symlink_to(root, target_is_directory=True)
bpy.context.preferences.extensions.repos.new(name="poi_run_test", module="poi_run_test",
                                              custom_directory=repo_dir, source="USER")
name = "bl_ext.poi_run_test.poi_filter"
assert addon_utils.enable(name, default_set=True, handle_error=None) is not None
bpy.context.preferences.addons[name].preferences.python_executable = sys.executable
bpy.ops.wm.open_mainfile(filepath=blend)
s = bpy.context.scene.poi_train
s.workspace_dir, s.mode, s.iterations, s.gaussian_iterations = ws2, "poi", 200, 50
bpy.context.scene.poi_refine.backend = "warp"  # the Refine panel's choice must reach the run
r = bpy.ops.poi.train_start(wait="WAIT")
novel = [o for o in bpy.context.scene.objects if o.type == "CAMERA" and o.get("poi_exr_path", "").startswith(ws2)]
print("RESULT " + json.dumps({"op": sorted(r), "state": s.state, "loaded": bool(s.results_loaded), "error": s.error,
      "novel": len(novel), "fractions": [float(o.get("poi_fraction", -1)) for o in novel],
      "backgrounds": sum(1 for o in novel if len(o.data.background_images) and o.data.background_images[0].image)}))
sys.stdout.flush()
os._exit(0)
"""


def test_addon_train_button_runs_the_same_stages_and_loads_the_masks_back(demo, tmp_path):
    """The artist's path: open the demo's scene.blend, press Train (extension enabled in the bpy
    module); the scene's capture, novel cameras and Gaussian object go to a new workspace, the
    pipeline's stages run as one background job and the masks come back onto the novel cameras."""
    ws, _ = demo
    ws2 = tmp_path / "from_blender"
    (tmp_path / "ext").mkdir()
    proc = subprocess.run([sys.executable, "-c", ADDON_RUN, str(ROOT), str(tmp_path / "ext"), str(ws / "scene.blend"),
                           str(ws2)], capture_output=True, text=True, timeout=900)
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert line, proc.stdout[-3000:] + proc.stderr[-3000:]
    info = json.loads(line[-1][len("RESULT "):])
    assert info["op"] == ["FINISHED"] and info["state"] == "finished" and info["loaded"], info
    assert info["novel"] == SMALL["novel"] and info["backgrounds"] == SMALL["novel"]
    assert all(0.0 <= f <= 1.0 for f in info["fractions"])
    m = manifest(ws2)
    # the scene replaced the capture and sample stages; the imported .ply replaced 3DGS training
    assert m["capture"]["summary"]["from"].startswith("scene") and m["sample"]["summary"]["from"] == "scene"
    assert m["capture"]["summary"]["mapping"] == SMALL["mapping"] and m["capture"]["summary"]["query"] == SMALL["query"]
    assert m["gaussians"]["summary"]["imported"].endswith("model.ply")
    assert all(m[n]["status"] == "done" for n in ("render", "train", "evaluate"))
    assert json.loads((ws2 / "eval" / "summary.json").read_text())["frames"] == SMALL["query"]
    # the warp refiner chosen in the Refine panel made the Refined layer SCR trained on
    assert m["render"]["summary"]["refiner"] == "warp" and m["render"]["summary"]["warped_fraction"] > 0.5
    from pipeline.io.exr import read_view_exr

    view = read_view_exr(sorted((ws2 / "novel" / "exr").glob("*.exr"))[0])
    assert {"Refined", "WarpWeight", "WarpSource"} <= set(view.layers)
    assert json.loads(view.header["poiWarpReferences"])


@pytest.mark.skipif(shutil.which("blender") is None, reason="no blender binary on the PATH (CI installs Debian's)")
def test_demo_under_a_real_blender_binary(tmp_path):
    ws = tmp_path / "ws"
    proc = subprocess.run(["blender", "-b", "--factory-startup", "-P", str(RUN), "--", "demo", "--small",
                           "--workspace", str(ws), "--set", "demo.n_mapping=12", "--set", "novel.count=4"],
                          cwd=ROOT, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    m = manifest(ws)
    assert all(m[n]["status"] == "done" for n in STAGES)
    version = subprocess.run(["blender", "--version"], capture_output=True, text=True).stdout.split()[1]
    if tuple(int(x) for x in version.split(".")[:2]) < (5, 0):
        assert "cannot read the 5.0 template; building the room in code" in proc.stdout
    assert json.loads((ws / "eval" / "summary.json").read_text())["frames"] == SMALL["query"]
    assert len(list((ws / "novel" / "exr").glob("*.exr"))) == 4 and (ws / "scene.blend").is_file()
    assert m["capture"]["python"].startswith("3.")  # the capture stage ran inside Blender's own Python
