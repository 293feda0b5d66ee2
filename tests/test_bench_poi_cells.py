"""benchmarks/bench_poi_cells.py reads what real training runs leave (feature buffer, final
checkpoint, head) and counts the cells each run kept as its own filter did; the judge's errors are
the reprojection errors of the novel cells under their novel cameras."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.scr.head import load_head
from pipeline.scr.loss import MAX_REPROJECTION, reprojection
from pipeline.scr.train import train_scr
from test_scr_train import TINY, tiny_scene  # noqa: F401 (the fixture)

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import bench_poi_cells  # noqa: E402


def test_cells_kept_and_judged_as_the_runs_left_them(tiny_scene, tmp_path):  # noqa: F811
    mapping, novel = tiny_scene
    runs = {}
    for label, extra in (("base", dict(mode="base")), ("first", dict(mode="poi", gate_rule="first")),
                         ("majority", dict(mode="poi", gate_rule="majority"))):
        runs[label] = train_scr(dict(TINY, iterations=40, tau_r=12.0, **extra), mapping, novel,
                                workdir=tmp_path / label)
    out = tmp_path / "cells.json"
    fig = tmp_path / "cells.png"
    assert bench_poi_cells.main(["--judge", str(tmp_path / "base" / "head.pt"), "--json", str(out),
                                 "--figure", str(fig), "--run", f"first={tmp_path / 'first'}",
                                 "--run", f"majority={tmp_path / 'majority'}"]) == 0
    r = json.loads(out.read_text())
    for label in ("first", "majority"):
        res = runs[label]
        assert r["runs"][label]["kept_share"] == pytest.approx(res.poi_kept / res.novel_total)
        assert r["runs"][label]["kept"].get("cells", 0) == res.poi_kept
        assert r["runs"][label]["kept"].get("cells", 0) + r["runs"][label]["rejected"].get("cells", 0) == res.novel_total
    # the judge's median over all novel cells, recomputed here from the buffer and the base head
    buf = torch.load(next((tmp_path / "first").glob("buffer-*.pt")), weights_only=True)
    head = load_head(tmp_path / "base" / "head.pt")
    sel = buf["is_novel"]
    fr = buf["frame"][sel]
    with torch.no_grad():
        _, err, valid = reprojection(head(buf["features"][sel].float()), buf["pixels"][sel], buf["frame_K"][fr],
                                     buf["frame_R"][fr], buf["frame_t"][fr])
    err = torch.where(valid, err, torch.full_like(err, MAX_REPROJECTION)).numpy()
    assert r["novel"]["p50"] == pytest.approx(float(np.percentile(err, 50)), rel=1e-5)
    assert r["novel"]["cells"] == int(sel.sum())
    assert fig.stat().st_size > 0


def test_runs_of_another_buffer_are_refused(tiny_scene, tmp_path):  # noqa: F811
    mapping, novel = tiny_scene
    for label, seed in (("a", 0), ("b", 1)):
        train_scr(dict(TINY, mode="poi", iterations=12, seed=seed), mapping, novel, workdir=tmp_path / label)
    with pytest.raises(SystemExit, match="not the first run's"):
        bench_poi_cells.main(["--judge", str(tmp_path / "a" / "head.pt"), "--run", f"a={tmp_path / 'a'}",
                              "--run", f"b={tmp_path / 'b'}"])
