"""The capture stage on a 7-Scenes folder (real redkitchen frames): query split, the sparse
setting (a few mapping frames), 3DGS start points from the depth maps, and the COLMAP model."""
from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np

from pipeline.core.config import build_config
from pipeline.stages import run_pipeline
from pipeline.workspace.workspace import Workspace


def _capture(tmp_path, redkitchen, **scene):
    cfg = build_config(extra={"scene": {"source": "7scenes", "path": str(redkitchen), **scene}})
    ws = Workspace(tmp_path / "ws")
    run_pipeline(ws.root, cfg, ["capture"])
    return ws, json.loads((ws.capture_dir / "capture.json").read_text())


def test_every_eighth_frame_is_a_query_and_depth_gives_start_points(tmp_path, redkitchen):
    ws, cap = _capture(tmp_path, redkitchen, query_every=8)
    kinds = [v["kind"] for v in cap["views"]]
    n = len(kinds)
    assert kinds.count("query") == len(range(4, n, 8)) and kinds.count("mapping") == n - kinds.count("query")
    pts = np.asarray(cap["points"], float)
    # back-projected from the depth maps: inside the kitchen (a few metres around the cameras)
    centres = np.array([-np.asarray(v["R"]).T @ np.asarray(v["t"]) for v in cap["views"]])
    assert len(pts) > 5000 and np.all(np.isfinite(pts))
    assert np.median(np.linalg.norm(pts - centres.mean(0), axis=1)) < 4.0
    s = ws.stage_entry("capture")["summary"]
    assert s["points"] == len(pts) and s["colmap"] is True
    assert (ws.colmap_dir / "cameras.bin").is_file() and (ws.colmap_dir / "poi_images.json").is_file()


def test_sparse_setting_keeps_ten_evenly_spread_mapping_frames_and_every_query(tmp_path, redkitchen):
    _, full = _capture(tmp_path / "a", redkitchen, query_every=8)
    _, sparse = _capture(tmp_path / "b", redkitchen, query_every=8, max_mapping=10)
    q_full = [v["name"] for v in full["views"] if v["kind"] == "query"]
    q_sparse = [v["name"] for v in sparse["views"] if v["kind"] == "query"]
    mapping = [v["name"] for v in sparse["views"] if v["kind"] == "mapping"]
    assert q_sparse == q_full and len(mapping) == 10
    all_mapping = [v["name"] for v in full["views"] if v["kind"] == "mapping"]
    idx = [all_mapping.index(m) for m in mapping]
    assert idx[0] == 0 and idx[-1] == len(all_mapping) - 1
    gaps = np.diff(idx)
    assert gaps.max() - gaps.min() <= 1  # evenly spread over the sequence
    assert len(sparse["points"]) > 1000  # start points from the ten frames' depth


def test_novel_anchors_mapping_query_or_a_user_pose_file(tmp_path, redkitchen):
    """``novel.anchors``: the poses novel views are sampled around (the paper's dense protocol
    samples around the evaluation poses: "query")."""
    import pytest

    from pipeline.core.capture import Capture, read_capture_json, write_capture_json
    from pipeline.core.errors import InputError
    from pipeline.stages.sample import novel_anchors

    ws, _ = _capture(tmp_path, redkitchen, query_every=8)
    capture = read_capture_json(ws.capture_dir / "capture.json")
    cfg = build_config()
    names = lambda views: [v.name for v in views]  # noqa: E731
    assert names(novel_anchors(capture, cfg)) == names(capture.views_of_kind("mapping"))
    cfg["novel"]["anchors"] = "query"
    assert names(novel_anchors(capture, cfg)) == names(capture.views_of_kind("query"))
    route = capture.views_of_kind("mapping")[:3]
    write_capture_json(tmp_path / "route.json", Capture(views=route))
    cfg["novel"]["anchors"] = str(tmp_path / "route.json")
    got = novel_anchors(capture, cfg)
    assert names(got) == names(route) and np.allclose(got[1].R, route[1].R)
    cfg["novel"]["anchors"] = str(tmp_path / "missing.json")
    with pytest.raises(InputError, match="missing.json.*no such views.json"):
        novel_anchors(capture, cfg)


def test_query_block_holds_out_runs_of_consecutive_frames(tmp_path, redkitchen):
    """``scene.query_block``: queries come in runs (gaps in the mapping trajectory), every
    ``query_every``-th run; a bad value names the setting."""
    import pytest

    from pipeline.core.errors import InputError

    _, cap = _capture(tmp_path / "a", redkitchen, query_every=8, query_block=8)
    kinds = [v["kind"] for v in cap["views"]]
    starts = [i for i, k in enumerate(kinds) if k == "query" and (i == 0 or kinds[i - 1] != "query")]
    runs = [len(list(g)) for k, g in itertools.groupby(kinds) if k == "query"]
    # 300 frames = 37.5 runs of 8; runs 4, 12, 20, 28, 36 (every 8th, from the middle one) are queries
    assert len(kinds) == 300 and runs == [8] * 5
    assert starts == [4 * 8, 12 * 8, 20 * 8, 28 * 8, 36 * 8]
    # names sort in frame order: each query run is a contiguous stretch of the sequence
    names = [v["name"] for v in cap["views"]]
    assert names == sorted(names)
    with pytest.raises(InputError, match="query_block"):
        _capture(tmp_path / "b", redkitchen, query_every=8, query_block=0)


def test_a_relative_scene_path_gives_absolute_image_paths(tmp_path, redkitchen, monkeypatch):
    """scene.path relative to the working directory (as in benchmarks/*.toml): the photos are found
    from the workspace whatever the directory later stages run in (the path was joined twice)."""
    import os

    from pipeline.stages.base import load_capture

    monkeypatch.chdir(redkitchen.parent)
    ws, _ = _capture(tmp_path, redkitchen, path=os.path.relpath(redkitchen), max_frames=16)
    monkeypatch.chdir(tmp_path)
    capture = load_capture(ws)
    for v in capture.views:
        assert Path(v.image_path).is_absolute() and capture.image_path(v).is_file()
