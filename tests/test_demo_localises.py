"""The demo as a new user runs it (the full preset, not ``--small``) localises its queries.

``pipeline/run.py demo`` in a subprocess: Cycles renders of the photo-textured room, the cheap
depth-supervised 3DGS, 96 warp-refined novel views, SCR in the default mode and base beside it
(480-px working height, 6000 iterations each; their common part up to the PoI gate trained once
with both threads, then side by side on one thread each), and the report.
About 9 minutes on 2 idle cores (docs/results.md, "The demo room"). Measured on seeds 0-2 of the preset
(24 mapping views, 16 queries off the path): poi 2.8-4.1 cm / 1.2-1.3 deg median and 81-100 % of the
16 queries within 10 cm / 5 deg; base 3.6-3.8 cm (benchmarks/results/demo_sparse_seeds.json). The
bounds below leave room for the float rounding that moves a median by up to a centimetre, and stay
far below what the former presets gave (poi 6.2-7.1 cm on seeds 0-2) or a broken stage gives (the
former procedural room: 34.8 cm; a head that did not learn: metres). The main figures are the refined
poses' (evaluate.refine, the default); the SCR pose's stay beside them (``*_before``).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # end to end: left out of `scripts/test.sh --quick`

ROOT = Path(__file__).resolve().parents[1]


def test_the_demo_localises_its_queries_and_reports_both_modes(tmp_path):
    ws = tmp_path / "demo"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    # hang guard only, far above the ~6 min idle run (a loaded CI machine takes several times that)
    proc = subprocess.run([sys.executable, str(ROOT / "pipeline" / "run.py"), "demo", "--workspace", str(ws)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=7200)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    poi = json.loads((ws / "eval" / "summary.json").read_text())
    base = json.loads((ws / "compare" / "base" / "eval" / "summary.json").read_text())
    assert poi["frames"] == 16 and base["frames"] == 16
    assert poi["median_translation_cm"] < 6.0 and poi["median_rotation_deg"] < 3.0, poi
    assert poi["recall_10cm_5deg"] >= 0.625, poi  # 10 of the 16 queries
    assert base["median_translation_cm"] < 8.0, base  # base is trained and evaluated on the same capture
    train = json.loads((ws / "manifest.json").read_text())["stages"]["train"]["summary"]
    assert 0.02 < train["poi_fraction"] < 0.6, train  # the filter kept some novel cells, not all
    # base went on from the poi run's state at its gate (the common part trained once)
    assert json.loads((ws / "compare" / "base" / "fork.json").read_text())["forked_at"] == train["gate_opened_at"] + 1
    report = (ws / "report" / "report.md").read_text()
    for label, s in (("poi (default)", poi), ("base", base)):
        row = next(line for line in report.splitlines() if line.startswith(f"| {label} |"))
        cells = [c.strip() for c in row.split("|")[1:-1]]
        assert cells[1] == "16" and cells[2] == f"{s['median_translation_cm']:.2f}", row
        assert f"{100 * s['recall_10cm_5deg']:.1f} %" in cells, row
    # the default pose refinement: on the preset's 5 seeds every query accepted, 2.78 -> 0.61 cm
    # (docs/refine.md); the bounds leave room for another CPU's SCR poses
    assert poi["refine"]["accepted"] >= 12 and poi["median_translation_cm"] < 2.0, poi
    for s in (poi, base):
        assert s["median_translation_cm"] < s["median_translation_cm_before"], s
    assert "Test-time refinement (`evaluate.refine`) was accepted" in report
