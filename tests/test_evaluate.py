"""Pose metrics as ACE defines them, and the report files (CSV read back, JSON, PNG)."""
from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from PIL import Image

from pipeline.core.camera import look_at_pose
from pipeline.core.capture import View
from pipeline.core.camera import PinholeCamera
from pipeline.scr.evaluate import evaluate, pose_error, summarize
from pipeline.scr.localize import PoseEstimate

CAM = PinholeCamera(64, 48, 50.0, 50.0, 32.0, 24.0)


def _rot_z(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])


def test_pose_error_is_centre_distance_and_rotation_angle():
    R, t = look_at_pose([0, 0, 1], [1, 0, 1])
    C = -R.T @ t
    # Move the centre by 3 cm and 4 cm (5 cm) and rotate by 2 degrees about the optical axis.
    R2 = _rot_z(2.0) @ R
    C2 = C + np.array([0.03, 0.04, 0.0])
    dt, dr = pose_error(R2, -R2 @ C2, R, t)
    assert dt == pytest.approx(5.0, abs=1e-9)
    assert dr == pytest.approx(2.0, abs=1e-6)


def test_summary_uses_upper_median_and_strict_recall():
    s = summarize([1.0, 5.0, 2.0, 10.0], [0.5, 1.0, 2.0, 4.0])
    assert s["median_translation_cm"] == 5.0  # sorted[N // 2] = sorted[2]
    assert s["median_rotation_deg"] == 2.0
    # 10 cm is not < 10 cm, 5 cm is not < 5 cm, 2 cm/2 deg is not < 2: strict thresholds.
    assert s["recall_10cm_5deg"] == 0.75
    assert s["recall_5cm_5deg"] == 0.5
    assert s["recall_2cm_2deg"] == 0.25
    assert s["recall_1cm_1deg"] == 0.0


def test_report_files(tmp_path):
    gt, est = {}, []
    rng = np.random.default_rng(0)
    offsets_cm = [0.5, 1.5, 3.0, 20.0]
    for i, off in enumerate(offsets_cm):
        R, t = look_at_pose([0.1 * i, 0, 1], [0.1 * i, 1, 1])
        gt[f"q{i}"] = View(f"q{i}", CAM, R, t, kind="query")
        d = rng.normal(size=3)
        C2 = -R.T @ t + d / np.linalg.norm(d) * off / 100
        est.append(PoseEstimate(f"q{i}", R, -R @ C2, 100 + i, 500, 0.01, True))
    est.append(PoseEstimate("q4", np.eye(3), np.zeros(3), 0, 500, 0.01, False))
    R, t = look_at_pose([1, 0, 1], [1, 1, 1])
    gt["q4"] = View("q4", CAM, R, t, kind="query")
    summary = evaluate(est, gt, tmp_path, title="test")
    with open(tmp_path / "poses.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["name"] for r in rows] == ["q0", "q1", "q2", "q3", "q4"]
    assert [float(r["translation_cm"]) for r in rows[:4]] == pytest.approx(offsets_cm, abs=1e-3)
    assert rows[4]["translation_cm"] == "inf"  # a failed localisation counts as infinitely wrong
    assert int(rows[2]["inliers"]) == 102
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk == summary
    assert summary["frames"] == 5 and summary["median_translation_cm"] == pytest.approx(3.0, abs=1e-3)
    assert summary["recall_5cm_5deg"] == pytest.approx(3 / 5)
    with Image.open(tmp_path / "errors.png") as img:
        assert img.size[0] > 600 and img.size[1] > 200
        assert np.asarray(img.convert("L")).std() > 5  # something was drawn
    assert not list(tmp_path.glob(".*tmp*"))  # atomic writes leave no temporaries


def test_missing_ground_truth_is_named():
    R, t = look_at_pose([0, 0, 1], [1, 0, 1])
    with pytest.raises(KeyError, match="q9"):
        evaluate([PoseEstimate("q9", R, t, 10, 10, 0.0, True)], {})
