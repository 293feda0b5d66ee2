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
from ..core.camera import camera_centre, matrix_to_quat_wxyz, rotation_angle_deg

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


def evaluate(estimates, ground_truth: dict, out_dir=None, title: str = "", refined: dict | None = None) -> dict:
    """Compare estimates (``localize.PoseEstimate``) with ground truth ``{name: View}``.

    With ``out_dir``: writes ``poses.csv`` (per frame), ``summary.json`` and ``errors.png``.
    ``refined``: ``{name: ((R, t), RefineMeta)}`` from :func:`pipeline.scr.pose_refine.refine_pose`
    (evaluate.refine): the refined pose becomes the frame's pose (its error the main columns and
    medians), the SCR pose's error stays beside it (``*_before`` columns, ``summary["refine"]``).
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
        row = {"name": e.name, "translation_cm": tcm, "rotation_deg": rdeg, "inliers": e.inliers,
               "correspondences": e.correspondences, "seconds": e.seconds,
               "est_centre": camera_centre(e.R, e.t), "gt_centre": gt.centre}
        if refined is not None:
            row.update(_refined_row(row, e, gt, refined.get(e.name)))
        rows.append(row)
    summary = summarize([r["translation_cm"] for r in rows], [r["rotation_deg"] for r in rows])
    summary["mean_seconds"] = float(np.mean([r["seconds"] for r in rows]))
    if refined is not None:
        summary.update(_refine_summary(rows))
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        fields = ["name", "translation_cm", "rotation_deg", "inliers", "correspondences", "seconds",
                  "est_x", "est_y", "est_z", "gt_x", "gt_y", "gt_z"]
        if refined is not None:
            fields += REFINE_FIELDS
        import io

        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(fields)
        for r in rows:
            w.writerow([r["name"], f"{r['translation_cm']:.4f}", f"{r['rotation_deg']:.4f}", r["inliers"],
                        r["correspondences"], f"{r['seconds']:.4f}", *[f"{x:.5f}" for x in r["est_centre"]],
                        *[f"{x:.5f}" for x in r["gt_centre"]]]
                       + (_refine_cells(r) if refined is not None else []))
        write_text_atomic(out / "poses.csv", buf.getvalue())
        write_json_atomic(out / "summary.json", summary, sort_keys=False)
        plot_errors(rows, out / "errors.png", title)
    return summary


# poses.csv columns added with evaluate.refine: the SCR pose's error, what refinement did, and both
# poses in full (COLMAP world-to-camera: quaternion wxyz, translation; before_*: the SCR pose)
REFINE_FIELDS = ["translation_cm_before", "rotation_deg_before", "refine_accepted", "refine_inliers", "refine_passes",
                 "refine_seconds", "refine_reason", "est_before_x", "est_before_y", "est_before_z",
                 "qw", "qx", "qy", "qz", "tx", "ty", "tz",
                 "before_qw", "before_qx", "before_qy", "before_qz", "before_tx", "before_ty", "before_tz"]


def _refined_row(row: dict, e, gt, outcome) -> dict:
    """The frame's refined figures; the SCR pose's become ``*_before`` (no outcome: unrefined)."""
    before = {"translation_cm_before": row["translation_cm"], "rotation_deg_before": row["rotation_deg"],
              "est_before_centre": row["est_centre"], "pose_before": (np.asarray(e.R, float), np.asarray(e.t, float))}
    if outcome is None:
        return {**before, "refine_accepted": False, "refine_inliers": 0, "refine_passes": 0, "refine_seconds": 0.0,
                "refine_reason": "not refined", "pose": before["pose_before"]}
    (R, t), meta = outcome
    R, t = np.asarray(R, float), np.asarray(t, float).reshape(3)
    out = {**before, "refine_accepted": bool(meta.accepted), "refine_inliers": int(meta.inliers),
           "refine_passes": int(meta.passes), "refine_seconds": float(meta.seconds), "refine_reason": str(meta.reason),
           "pose": (R, t)}
    if meta.accepted and e.ok:
        out["translation_cm"], out["rotation_deg"] = pose_error(R, t, gt.R, gt.t)
        out["est_centre"] = camera_centre(R, t)
    return out


def _refine_cells(r: dict) -> list:
    """The REFINE_FIELDS cells of a row."""
    def pose_cells(pose):
        R, t = pose
        return [f"{x:.8f}" for x in matrix_to_quat_wxyz(R)] + [f"{x:.6f}" for x in np.asarray(t).reshape(3)]

    cells = [f"{r['translation_cm_before']:.4f}", f"{r['rotation_deg_before']:.4f}", int(r["refine_accepted"]),
             r["refine_inliers"], r["refine_passes"], f"{r['refine_seconds']:.4f}", r["refine_reason"],
             *[f"{x:.5f}" for x in r["est_before_centre"]], *pose_cells(r["pose"]), *pose_cells(r["pose_before"])]
    return cells


def _refine_summary(rows: list[dict]) -> dict:
    """Medians before (the SCR poses) and the refinement's figures, for summary.json."""
    before = summarize([r["translation_cm_before"] for r in rows], [r["rotation_deg_before"] for r in rows])
    secs = np.array([r["refine_seconds"] for r in rows], float)
    worse = [r["translation_cm"] - r["translation_cm_before"] for r in rows
             if np.isfinite(r["translation_cm"]) and np.isfinite(r["translation_cm_before"])]
    return {"median_translation_cm_before": before["median_translation_cm"],
            "median_rotation_deg_before": before["median_rotation_deg"],
            "refine": {"accepted": int(sum(bool(r["refine_accepted"]) for r in rows)), "frames": len(rows),
                       "mean_seconds": float(secs.mean()), "median_seconds": float(np.sort(secs)[len(secs) // 2]),
                       "max_seconds": float(secs.max()),
                       "worse_by_more_than_1cm": int(sum(d > 1.0 for d in worse)),
                       "before": before}}


def plot_errors(rows, path: Path, title: str = "") -> None:
    """Error CDFs (translation, rotation) and estimated vs true camera centres (top view); with
    refinement also the SCR poses' (dashed CDFs, grey crosses)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 4))
    ax_t, ax_r, ax_p = fig.subplots(1, 3)
    refined = bool(rows) and "translation_cm_before" in rows[0]
    for ax, key, unit in ((ax_t, "translation_cm", "cm"), (ax_r, "rotation_deg", "deg")):
        v = np.sort([r[key] for r in rows])
        ax.plot(v, np.arange(1, len(v) + 1) / len(v), label="refined" if refined else None)
        if refined:
            b = np.sort([r[key + "_before"] for r in rows])
            ax.plot(b, np.arange(1, len(b) + 1) / len(b), "--", color="0.5", label="SCR (before)")
            ax.legend(loc="lower right", fontsize=8)
        ax.set_xlabel(f"{key.split('_')[0]} error ({unit})")
        ax.set_ylabel("fraction of frames")
        ax.grid(True, alpha=0.3)
        finite = v[np.isfinite(v)]
        if refined:
            finite = np.concatenate([finite, b[np.isfinite(b)]])
        if len(finite):
            ax.set_xlim(0, max(float(np.percentile(finite, 95)) * 1.2, 1e-3))
    est = np.array([r["est_centre"] for r in rows])
    gt = np.array([r["gt_centre"] for r in rows])
    ax_p.plot(gt[:, 0], gt[:, 1], "g.-", label="ground truth", markersize=3)
    if refined:
        before = np.array([r["est_before_centre"] for r in rows])
        ax_p.plot(before[:, 0], before[:, 1], "x", color="0.5", label="SCR (before)", markersize=3)
    ax_p.plot(est[:, 0], est[:, 1], "r.", label="estimated", markersize=3)
    ax_p.set_aspect("equal", adjustable="datalim")
    ax_p.legend()
    ax_p.set_title("camera centres (x, y)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
