"""A real photo capture end to end, as users bring them: photos and a COLMAP model, no depth sensor.

entry-P10 of the Strecha benchmark (../shared/data/strecha): 7 mapping photos, 3 held-out queries
(every third photo; the model's points come from the mapping photos only). ``pipeline/run.py all``
with benchmarks/strecha_entry.toml at small sizes, in a subprocess: 3DGS from the sparse points,
Fisher sampling, the warp refiner through the Gaussians' depth, SCR on reprojection alone (no depth
term), localisation of the queries.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow  # end to end: left out of `scripts/test.sh --quick`

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "benchmarks" / "strecha_entry.toml"
# novel.strategy = auto (the config names fisher): auto's pick runs end to end on a photo capture
SMALL = ["--set", "novel.strategy=auto", "--set", "gaussians.iterations=150", "--set", "gaussians.max_side=160", "--set", "novel.count=4",
         "--set", "scr.iterations=250", "--set", "scr.buffer.target_entries=16000"]


@pytest.fixture(scope="module")
def entry(shared_data, tmp_path_factory):
    scene = shared_data / "strecha" / "entry-P10"
    if not (scene / "sparse").is_dir():
        pytest.fail(f"{scene}: the Strecha entry-P10 capture is missing from the shared data")
    ws = tmp_path_factory.mktemp("strecha") / "entry"
    cfg = CONFIG.read_text().replace("../shared/data", str(shared_data))  # the config's paths are from the repo root
    (ws.parent / "entry.toml").write_text(cfg)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.run([sys.executable, str(ROOT / "pipeline" / "run.py"), "all", "-w", str(ws), "-c",
                           str(ws.parent / "entry.toml"), *SMALL], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=1800)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return ws, json.loads((ws / "manifest.json").read_text())["stages"], proc.stdout


def test_every_third_photo_is_a_query_and_3dgs_starts_from_the_sparse_points(entry):
    ws, m, _ = entry
    cap = m["capture"]["summary"]
    assert cap["colmap"] and (cap["mapping"], cap["query"]) == (7, 3) and cap["points"] == 2509
    capture = json.loads((ws / "capture" / "capture.json").read_text())
    queries = sorted(v["name"] for v in capture["views"] if v.get("kind") == "query")
    assert queries == ["0002.jpg", "0005.jpg", "0008.jpg"], queries
    g = m["gaussians"]["summary"]
    # held out on the queries: measured 20.6 dB at this size (150 iterations, 160 px; Zen 5)
    assert g["gaussians"] >= 2509 and g["heldout"]["views"] == 3 and g["heldout"]["psnr"] > 16.0, g


def test_auto_places_the_novel_views_of_seven_photos_by_fisher_and_the_report_says_why(entry):
    ws, m, _ = entry
    s = m["sample"]["summary"]
    assert s["strategy"] == "fisher" and s["novel"] == 4, s
    assert s["strategy_reason"] == "7 anchors, a sparse set (under 20)", s
    report = (ws / "report" / "report.md").read_text()
    assert "Novel views: 4, placed by `fisher` (novel.strategy = auto: 7 anchors, a sparse set (under 20))." in report


def test_novel_views_are_warped_photos_through_the_gaussian_depth(entry):
    from pipeline.io.exr import read_view_exr

    ws, m, _ = entry
    r = m["render"]["summary"]
    assert r["refiner"] == "warp" and r["rendered"] == 4 and r["reference_depths_rendered"] == 7, r
    files = sorted((ws / "novel" / "exr").glob("*.exr"))
    assert len(files) == 4
    for f in files:
        L = read_view_exr(f).layers
        covered = np.asarray(L["Beauty"])[..., 3] > 0.5
        depth = np.asarray(L["Depth"])
        # the cameras stand 5-20 units (COLMAP's scale) from the facade: the Gaussians give a positive
        # depth at every covered pixel, their median that far (measured 23-34; the sky's reach 150)
        assert covered.mean() > 0.5 and np.all(np.isfinite(depth[covered]) & (depth[covered] > 0)), f.name
        assert 5 < np.median(depth[covered]) < 80, (f.name, float(np.median(depth[covered])))
        weight = np.asarray(L["WarpWeight"])
        assert (weight > 0).mean() > 0.2, (f.name, float((weight > 0).mean()))  # mapping photos' pixels in it
        assert np.isfinite(np.asarray(L["Refined"])).all()
    assert r["warped_fraction"] > 0.3, r


def test_scr_trains_on_reprojection_alone_and_localises_the_queries(entry):
    ws, m, _ = entry
    cfg = json.loads((ws / "config.json").read_text())
    assert not float(cfg["scr"].get("depth_weight") or 0)  # photos carry no depth: no 3D term
    t = m["train"]["summary"]
    assert t["mode"] == "poi" and t["novel_total"] > 0 and 0 < t["poi_kept"] <= t["novel_total"], t
    log = (ws / "jobs" / "train" / "log.txt").read_text()
    assert "with a depth point" not in log
    s = json.loads((ws / "eval" / "summary.json").read_text())
    assert s["frames"] == 3
    rows = (ws / "eval" / "poses.csv").read_text().splitlines()[1:]
    assert len(rows) == 3 and all(int(row.split(",")[3]) >= 30 for row in rows), rows  # inliers per query
    # What a user relies on: the queries are placed in the scene. Measured at this size (250 SCR
    # iterations; Zen 5, bfloat16): median 1.07 m / 4.2 deg, the cameras 5-20 units from the facade
    # (300 iterations: 0.9 m / 3.4 deg). Bound: median under 15 deg and 4 m.
    assert s["median_rotation_deg"] < 15 and s["median_translation_cm"] < 400, s
