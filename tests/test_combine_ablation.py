"""benchmarks/combine_ablation.py: runs taken from two ablation files, table and paired test as the ablation computes them."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(mode, seed, t):
    return {"mode": mode, "seed": seed, "eval": {"median_translation_cm": t, "median_rotation_deg": 0.5,
                                                   "recall_5cm_5deg": 1.0}, "train": {"seconds": 1.0}}


def test_combines_base_of_one_file_with_poi_of_another(tmp_path):
    a, b, out = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "out.json"
    a.write_text(json.dumps({"runs": {f"base_s{s}": _run("base", s, t) for s, t in enumerate([1.4, 1.5, 1.3])}
                             | {"poi_s0": _run("poi", 0, 9.9)}}))
    b.write_text(json.dumps({"runs": {f"poi_s{s}": _run("poi", s, t) for s, t in enumerate([1.3, 1.5, 1.2])}}))
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "combine_ablation.py"), str(out),
                           f"{a}:base", f"{b}:poi"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert sorted(data["runs"]) == ["base_s0", "base_s1", "base_s2", "poi_s0", "poi_s1", "poi_s2"]
    assert data["runs"]["poi_s0"]["from"] == str(b)  # a's poi_s0 (mode not asked for) is left out
    assert data["table"]["poi"]["t_cm_mean"] == pytest.approx((1.3 + 1.5 + 1.2) / 3)
    paired = data["paired"]["base"]
    assert paired["differences_cm"] == pytest.approx([-0.1, 0.0, -0.1]) and paired["wins"] == 2 and paired["ties"] == 1
    bad = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "combine_ablation.py"), str(out),
                          str(tmp_path / "missing.json:base")], capture_output=True, text=True)
    assert bad.returncode != 0 and "missing.json" in bad.stderr


def test_renames_a_variant_and_compares_the_scr_poses_before_refinement(tmp_path):
    """Two workspaces' poi runs (the paper's gate and a variant) side by side, on the SCR poses."""
    def refined(mode, seed, t_scr):
        r = _run(mode, seed, 0.5)
        r["eval"].update(median_translation_cm_before=t_scr, median_rotation_deg_before=0.9,
                         recall_5cm_5deg_before=0.5)
        return r

    a, b, out = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "out.json"
    a.write_text(json.dumps({"runs": {f"poi_s{s}": refined("poi", s, t) for s, t in enumerate([3.0, 4.0])}}))
    b.write_text(json.dumps({"runs": {f"poi_s{s}": refined("poi", s, t) for s, t in enumerate([2.0, 4.5])}}))
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "combine_ablation.py"), str(out),
                           f"{a}:poi", f"{b}:poi=poi_majority", "--reference", "poi_majority", "--before"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert sorted(data["runs"]) == ["poi_majority_s0", "poi_majority_s1", "poi_s0", "poi_s1"]
    assert data["figures"] == "SCR poses" and data["runs"]["poi_majority_s0"]["mode"] == "poi_majority"
    assert data["runs"]["poi_s0"]["eval_refined"]["median_translation_cm"] == 0.5
    assert data["table"]["poi_majority"]["t_cm_mean"] == pytest.approx(3.25)
    assert data["paired"]["poi"]["differences_cm"] == pytest.approx([-1.0, 0.5])
    # the combined file, combined again with the SCR poses: its runs keep their refined figures and
    # where they came from
    again = tmp_path / "again.json"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "combine_ablation.py"), str(again),
                           f"{out}:poi_majority", f"{a}:poi", "--reference", "poi_majority", "--before"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    twice = json.loads(again.read_text())["runs"]
    assert twice["poi_majority_s0"]["eval_refined"]["median_translation_cm"] == 0.5
    assert twice["poi_majority_s0"]["eval"]["median_translation_cm"] == 2.0
    assert twice["poi_majority_s0"]["from"] == f"{out} ({b})"
