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
