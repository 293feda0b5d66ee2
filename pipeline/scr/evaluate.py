"""Pose accuracy as ACE reports it: per-frame errors, medians, recalls; CSV, JSON and a PNG plot.

Translation error: distance of camera centres (cm). Rotation error: angle of ``R_est R_gt^T``
(degrees). Median = ``sorted[N // 2]``. Recall thresholds use strict ``<``. A failed
localisation counts as infinite error.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from ..core.atomic import atomic_path, write_json_atomic, write_text_atomic
from ..core.camera import camera_centre, rotation_angle_deg

THRESHOLDS = ((10.0, 5.0), (5.0, 5.0), (2.0, 2.0), (1.0, 1.0))  # (cm, deg)


def pose_error(R_est, t_est, R_gt, t_gt) -> tuple[float, float]:
    """``(translation cm, rotation deg)`` between two world-to-camera poses."""
    dt = np.linalg.norm(camera_centre(R_est, t_est) - camera_centre(R_gt, t_gt)) * 100.0
    return float(dt), rotation_angle_deg(R_est, R_gt)


def summarize(t_cm, r_deg) -> dict:
    t = np.asarray(t_cm, float)
    r = np.asarray(r_deg, float)
    n = len(t)
    if n == 0:
        raise ValueError("no frames to evaluate")
    out = {"frames": n, "median_translation_cm": float(np.sort(t)[n // 2]),
           "median_rotation_deg": float(np.sort(r)[n // 2])}
    for tc, rd in THRESHOLDS:
        out[f"recall_{tc:g}cm_{rd:g}deg"] = float(np.mean((t < tc) & (r < rd)))
    return out


def evaluate(estimates, ground_truth: dict, out_dir=None, title: str = "") -> dict:
    """Compare estimates (``localize.PoseEstimate``) with ground truth ``{name: View}``.

    With ``out_dir``: writes ``poses.csv`` (per frame), ``summary.json`` and ``errors.png``.
    """
    rows = []
    for e in estimates:
        if e.name not in ground_truth:
            raise KeyError(f"no ground-truth pose for query {e.name!r}")
        gt = ground_truth[e.name]
        if e.ok:
            tcm, rdeg = pose_error(e.R, e.t, gt.R, gt.t)
        else:
            tcm, rdeg = math.inf, math.inf
        rows.append({"name": e.name, "translation_cm": tcm, "rotation_deg": rdeg, "inliers": e.inliers,
                     "correspondences": e.correspondences, "seconds": e.seconds,
                     "est_centre": camera_centre(e.R, e.t), "gt_centre": gt.centre})
    summary = summarize([r["translation_cm"] for r in rows], [r["rotation_deg"] for r in rows])
    summary["mean_seconds"] = float(np.mean([r["seconds"] for r in rows]))
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        fields = ["name", "translation_cm", "rotation_deg", "inliers", "correspondences", "seconds",
                  "est_x", "est_y", "est_z", "gt_x", "gt_y", "gt_z"]
        import io

        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(fields)
        for r in rows:
            w.writerow([r["name"], f"{r['translation_cm']:.4f}", f"{r['rotation_deg']:.4f}", r["inliers"],
                        r["correspondences"], f"{r['seconds']:.4f}", *[f"{x:.5f}" for x in r["est_centre"]],
                        *[f"{x:.5f}" for x in r["gt_centre"]]])
        write_text_atomic(out / "poses.csv", buf.getvalue())
        write_json_atomic(out / "summary.json", summary, sort_keys=False)
        plot_errors(rows, out / "errors.png", title)
    return summary


def plot_errors(rows, path: Path, title: str = "") -> None:
    """Error CDFs (translation, rotation) and estimated vs true camera centres (top view)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 4))
    ax_t, ax_r, ax_p = fig.subplots(1, 3)
    for ax, key, unit in ((ax_t, "translation_cm", "cm"), (ax_r, "rotation_deg", "deg")):
        v = np.sort([r[key] for r in rows])
        ax.plot(v, np.arange(1, len(v) + 1) / len(v))
        ax.set_xlabel(f"{key.split('_')[0]} error ({unit})")
        ax.set_ylabel("fraction of frames")
        ax.grid(True, alpha=0.3)
        finite = v[np.isfinite(v)]
        if len(finite):
            ax.set_xlim(0, max(float(np.percentile(finite, 95)) * 1.2, 1e-3))
    est = np.array([r["est_centre"] for r in rows])
    gt = np.array([r["gt_centre"] for r in rows])
    ax_p.plot(gt[:, 0], gt[:, 1], "g.-", label="ground truth", markersize=3)
    ax_p.plot(est[:, 0], est[:, 1], "r.", label="estimated", markersize=3)
    ax_p.set_aspect("equal", adjustable="datalim")
    ax_p.legend()
    ax_p.set_title("camera centres (x, y)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
