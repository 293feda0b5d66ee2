"""novel.strategy = "auto": the strategy picked from the anchors alone, checked on the real captures
of the measured settings (docs/results.md), where each benchmark config names its own choice."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.core.capture import read_capture_json
from pipeline.views.sampling import SamplingSettings, choose_strategy

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = SamplingSettings()


def _mapping(tmp_path, shared_data, *args):
    """The mapping views of a capture made by ``run.py capture`` (a real subprocess)."""
    ws = tmp_path / "ws"
    cmd = [sys.executable, str(ROOT / "pipeline" / "run.py"), "capture", "-w", str(ws), *args]
    proc = subprocess.run([c.replace("../shared/data", str(shared_data)) for c in cmd], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return read_capture_json(ws / "capture" / "capture.json").views_of_kind("mapping")


def _choose(views, with_model=True):
    return choose_strategy(views, SETTINGS.gap_factor, SETTINGS.rotation_weight, with_model)


@pytest.mark.parametrize("config, expected, anchors", [
    ("redkitchen.toml", "neighbourhood", 263),                    # every 8th frame a query
    ("redkitchen_gaps_fill_warp_nohold.toml", "gaps", 260),       # runs of 8 frames held out
    ("redkitchen_sparse.toml", "fisher", 10),
    ("strecha_entry.toml", "fisher", 7),
    ("strecha_castle.toml", "fisher", 13),
])
def test_auto_picks_what_each_measured_setting_uses(tmp_path, shared_data, config, expected, anchors):
    views = _mapping(tmp_path, shared_data, "-c", str(ROOT / "benchmarks" / config))
    assert len(views) == anchors
    strategy, why = _choose(views)
    assert strategy == expected, why
    assert why.startswith(f"{anchors} anchors")
    # the config's own choice (the benchmark's measured strategy) is the one auto makes
    assert f'strategy = "{expected}"' in (ROOT / "benchmarks" / config).read_text()


def test_auto_without_a_model_judges_a_sparse_set_as_a_path(tmp_path, shared_data):
    views = _mapping(tmp_path, shared_data, "-c", str(ROOT / "benchmarks" / "strecha_entry.toml"))
    strategy, why = _choose(views, with_model=False)
    assert strategy == "neighbourhood" and "without gaps" in why, why


def test_gap_share_decides_between_gaps_and_neighbourhood(tmp_path, shared_data):
    """The interleaved capture has one gap (a seam of 7-Scenes sequences, 1 % of its path); with
    query runs the five gaps make up 17 %."""
    inter = _mapping(tmp_path / "a", shared_data, "-c", str(ROOT / "benchmarks" / "redkitchen.toml"))
    runs = _mapping(tmp_path / "b", shared_data, "-c", str(ROOT / "benchmarks" / "redkitchen_gaps.toml"))
    assert "(1 % of its length in gaps" in _choose(inter)[1]
    assert "5 gaps, 17 % of its length" in _choose(runs)[1]
