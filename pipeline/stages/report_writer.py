"""The run's report: a Markdown page with the localisation table (the run's mode and any mode
compared beside it, :mod:`pipeline.runner.compare`), a sentence stating the measured difference, stage timings in
pipeline order, PoI statistics and pictures (both modes' error CDFs and estimated trajectories in
one plot, a contact sheet of novel views with their PoI masks over the renders)."""
from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np

from ..core.atomic import save_image_atomic, write_text_atomic
from ..workspace.workspace import Workspace


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


def overlay_rejected(img: np.ndarray, poi: np.ndarray) -> np.ndarray:
    """The image (float RGB in 0..1) with rejected pixels (poi < 0.5) tinted red."""
    over = np.array(img, dtype=np.float32, copy=True)
    rejected = np.asarray(poi) < 0.5
    over[rejected] = 0.45 * over[rejected] + 0.55 * np.array([1.0, 0.0, 0.0], np.float32)
    return over


def write_mask_picture(path: Path, img: np.ndarray, poi: np.ndarray) -> Path:
    """A PNG of the PoI overlay for one view (what the add-on shows on the novel camera)."""
    out = (np.clip(overlay_rejected(img, poi), 0, 1) * 255 + 0.5).astype(np.uint8)
    return save_image_atomic(path, out)


def poi_contact_sheet(ws: Workspace, out_path: Path, max_views: int = 12, tile_width: int = 160) -> Path | None:
    """Novel views (the image SCR trained on: the Refined layer when the EXR has one) side by side
    with their PoI masks: rejected pixels tinted red, never-evaluated (low opacity) pixels darkened. Returns the PNG path, or None when no EXR has a PoI layer."""
    import cv2

    from ..io.exr import read_view_exr
    from ..core.color import linear_to_srgb

    files = sorted(ws.exr_dir.glob("*.exr"))[:max_views]
    tiles = []
    for f in files:
        view = read_view_exr(f)
        layers = view.layers
        if "POI" not in layers:
            continue
        rgb = view.training_rgb()  # the picture SCR trained on
        img = linear_to_srgb(np.asarray(rgb, np.float32))
        poi = np.asarray(layers["POI"], np.float32)
        if poi.ndim == 3:
            poi = poi[..., 0]
        over = overlay_rejected(img, poi)
        rejected = poi < 0.5
        pair = np.concatenate([img, over], axis=1)
        scale = tile_width * 2 / pair.shape[1]
        pair = cv2.resize(pair, (tile_width * 2, max(1, int(round(pair.shape[0] * scale)))), interpolation=cv2.INTER_AREA)
        label = f"{f.stem}: kept {100 * float((~rejected).mean()):.0f}%"
        pair = (np.clip(pair, 0, 1) * 255).astype(np.uint8)
        (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.35, 1)
        cv2.rectangle(pair, (0, 0), (tw + 8, th + 8), (0, 0, 0), -1)  # a dark band: readable on any render
        cv2.putText(pair, label, (4, th + 3), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(pair)
    if not tiles:
        return None
    h = max(t.shape[0] for t in tiles)
    tiles = [np.pad(t, ((0, h - t.shape[0]), (0, 0), (0, 0))) for t in tiles]
    cols = 2
    rows = [np.concatenate(tiles[i:i + cols] + [np.zeros_like(tiles[0])] * (cols - len(tiles[i:i + cols])), axis=1)
            for i in range(0, len(tiles), cols)]
    sheet = np.concatenate(rows, axis=0)
    return save_image_atomic(out_path, sheet)


COMPARE_DIR = "compare"
SHARED_STAGES = ("capture", "gaussians", "sample", "render")
# scr keys that differ between the workspace's run and a compared mode's by design
MODE_KEYS = ("mode", "export_layers", "por_count")
# pipeline order (pipeline.stages.STAGE_NAMES; not imported: the stages import this module)
STAGE_ORDER = ("capture", "gaussians", "sample", "render", "train", "evaluate", "report")


def _fmt(v, digits=2):
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def _scr_without_mode(scr: dict) -> dict:
    return {k: v for k, v in (scr or {}).items() if k not in MODE_KEYS}


def current_comparisons(ws: Workspace, cfg: dict) -> dict[str, Path]:
    """``{mode: its sub-workspace}`` for every mode compared beside the run (``compare/<mode>/``)
    whose evaluation is done and used the workspace's current capture and novel views and the same
    settings apart from the mode."""
    out: dict[str, Path] = {}
    folder = ws.root / COMPARE_DIR
    if not folder.is_dir():
        return out
    for sub_root in sorted(p for p in folder.iterdir() if p.is_dir()):
        sub = Workspace(sub_root)
        try:
            sub_cfg = json.loads((sub_root / "config.json").read_text())
            m = sub.read_manifest()["stages"]
        except Exception:  # noqa: BLE001 (an unreadable comparison is not shown)
            continue
        if any(m.get(s, {}).get("status") != "done" for s in ("train", "evaluate")):
            continue
        same_upstream = all(m.get(s, {}).get("output_key") == ws.stage_entry(s).get("output_key") for s in SHARED_STAGES)
        same_settings = (_scr_without_mode(sub_cfg.get("scr")) == _scr_without_mode(cfg.get("scr"))
                         and sub_cfg.get("evaluate") == cfg.get("evaluate"))
        mode = (sub_cfg.get("scr") or {}).get("mode")
        if same_upstream and same_settings and mode and (sub.eval_dir / "poses.csv").is_file():
            out[str(mode)] = sub_root
    return out


def read_poses(path: Path, before: bool = False) -> list[dict]:
    """``eval/poses.csv`` as rows with float errors and ``est``/``gt`` centres; ``before``: the SCR
    poses' errors and centres of a refined evaluation (its ``*_before`` columns)."""
    rows = []
    b = "_before" if before else ""
    e = "est_before_" if before else "est_"
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            rows.append({"name": r["name"], "translation_cm": float(r["translation_cm" + b]),
                         "rotation_deg": float(r["rotation_deg" + b]),
                         "est": np.array([float(r[e + "x"]), float(r[e + "y"]), float(r[e + "z"])]),
                         "gt": np.array([float(r["gt_x"]), float(r["gt_y"]), float(r["gt_z"])])})
    return rows


def before_refinement(run: dict) -> dict | None:
    """The run's SCR poses before test-time refinement as a run of their own (a table row and plot
    curves), or None when the evaluation did not refine."""
    refine = (run.get("summary") or {}).get("refine")
    if not refine or not run.get("poses_path"):
        return None
    return {"label": run["label"] + ", before refinement", "summary": refine["before"],
            "poses": read_poses(run["poses_path"], before=True)}


def refinement_sentence(run: dict) -> str:
    """What the refinement did, in one sentence (empty when the evaluation did not refine)."""
    s = run.get("summary") or {}
    r = s.get("refine")
    if not r:
        return ""
    return (f"Test-time refinement (`evaluate.refine`) was accepted for {r['accepted']} of {r['frames']} queries: "
            f"median {_fmt(s.get('median_translation_cm_before'))} -> {_fmt(s.get('median_translation_cm'))} cm, "
            f"{_fmt(s.get('median_rotation_deg_before'))} -> {_fmt(s.get('median_rotation_deg'))}°; "
            f"{r.get('worse_by_more_than_1cm', 0)} made worse by more than 1 cm; {_fmt(r.get('mean_seconds'))} s per "
            f"query (at most {_fmt(r.get('max_seconds'))} s).")


def localisation_table(summary: dict) -> list[str]:
    """One run's localisation figures as a Markdown table."""
    if not summary:
        return ["(no evaluation yet)"]
    return modes_table([{"label": "-", "summary": summary}], with_mode=False)


def modes_table(runs: list[dict], with_mode: bool = True) -> list[str]:
    """One table of every run (``label``, ``summary``, optional ``train``): queries, medians,
    recalls, novel pixels kept, SCR training time."""
    recalls = [k for k in runs[0]["summary"] if k.startswith("recall_")]
    names = [k[len("recall_"):].replace("cm_", "cm/").replace("deg", "°") for k in recalls]
    head = (["mode"] if with_mode else []) + ["queries", "median t (cm)", "median R (deg)"] + names
    extra = with_mode and any(r.get("train") for r in runs)
    if extra:
        head += ["novel cells kept", "SCR training (s)"]
    refined = any((r["summary"] or {}).get("refine") for r in runs)
    if refined:
        head += ["refined (accepted, s/query)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in runs:
        s = r["summary"]
        cells = ([r["label"]] if with_mode else []) + [str(s.get("frames", "-")), _fmt(s.get("median_translation_cm")),
                                                       _fmt(s.get("median_rotation_deg"))]
        cells += [f"{100 * float(s[k]):.1f} %" for k in recalls]
        if extra:
            t = r.get("train") or {}
            kept = "-" if not t.get("novel_total") else f"{100 * float(t.get('poi_fraction') or 0):.1f} %"
            cells += [kept, _fmt(t.get("seconds"), 0)]
        if refined:
            f = s.get("refine")
            cells += [f"{f['accepted']} of {f['frames']}, {_fmt(f.get('mean_seconds'))} s" if f else "-"]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def comparison_sentence(main: dict, other: dict) -> str:
    """One sentence stating the measured difference between the run's mode and another."""
    a, b = main["summary"], other["summary"]
    ta, tb = a.get("median_translation_cm"), b.get("median_translation_cm")
    ra, rb = a.get("median_rotation_deg"), b.get("median_rotation_deg")
    if ta is None or tb is None:
        return ""
    if not (np.isfinite(ta) and np.isfinite(tb)):
        diff = "a median that is not finite for one of them"
    elif abs(ta - tb) < 0.005:
        diff = "the same median translation error"
    else:
        diff = f"{abs(ta - tb):.2f} cm {'lower' if ta < tb else 'higher'} median translation error"
    rec = "recall_10cm_5deg"
    recall = ""
    if rec in a and rec in b:
        recall = (f"; {100 * a[rec]:.1f} % of the queries within 10 cm / 5° against {100 * b[rec]:.1f} %")
    return (f"On the same capture and novel views, **{main['label']}** localises the {a.get('frames')} queries at "
            f"{_fmt(ta)} cm / {_fmt(ra)}° (median) against {_fmt(tb)} cm / {_fmt(rb)}° for **{other['label']}**: "
            f"{diff}{recall}.")


def comparison_plot(runs: list[dict], out_path: Path, mapping_centres: np.ndarray | None = None,
                    title: str = "") -> Path:
    """Both modes in one figure: translation and rotation error CDFs, and the top view of the
    query cameras (true centres, each mode's estimates joined to them, the mapping path)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    from ..core.atomic import atomic_path

    colours = ["tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple"]
    fig = Figure(figsize=(14, 4.6))
    ax_t, ax_r, ax_p = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1, 1, 1.25]})
    limits = {"translation_cm": 0.0, "rotation_deg": 0.0}
    for i, r in enumerate(runs):
        c = colours[i % len(colours)]
        for ax, key in ((ax_t, "translation_cm"), (ax_r, "rotation_deg")):
            v = np.sort([p[key] for p in r["poses"]])
            frac = np.arange(1, len(v) + 1) / len(v)
            finite = np.isfinite(v)
            unit = "cm" if key == "translation_cm" else "°"
            ax.step(np.concatenate([[0.0], v[finite]]), np.concatenate([[0.0], frac[finite]]), where="post", color=c,
                    lw=2, label=f"{r['label']} (median {_fmt(r['summary'].get('median_' + key))} {unit})")
            if finite.any():
                limits[key] = max(limits[key], float(np.max(v[finite])))
    for ax, key, unit, thr in ((ax_t, "translation_cm", "cm", 10.0), (ax_r, "rotation_deg", "deg", 5.0)):
        ax.axvline(thr, color="grey", ls="--", lw=1)
        ax.set_xlim(0, max(min(limits[key] * 1.05, 4 * thr), thr * 1.2))
        ax.set_ylim(0, 1.02)
        ax.set_xlabel(f"{key.split('_')[0]} error ({unit})")
        ax.set_ylabel("fraction of queries")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    ax_t.set_title("translation error, CDF")
    ax_r.set_title("rotation error, CDF")
    if mapping_centres is not None and len(mapping_centres):
        ax_p.plot(mapping_centres[:, 0], mapping_centres[:, 1], ".", color="0.65", ms=4, label="mapping cameras")
    gt = np.array([p["gt"] for p in runs[0]["poses"]])
    ax_p.plot(gt[:, 0], gt[:, 1], "ko", ms=6, mfc="none", mew=1.5, label="queries (true)")
    for i, r in enumerate(runs):
        c = colours[i % len(colours)]
        est = np.array([p["est"] for p in r["poses"]])
        g = np.array([p["gt"] for p in r["poses"]])
        ok = np.all(np.isfinite(est), axis=1)
        for e, t in zip(est[ok], g[ok]):
            ax_p.plot([t[0], e[0]], [t[1], e[1]], "-", color=c, lw=1, alpha=0.7)
        ax_p.plot(est[ok, 0], est[ok, 1], "x", color=c, ms=7, mew=2, label=f"{r['label']} estimates")
    ax_p.set_aspect("equal", adjustable="datalim")
    ax_p.set_xlabel("x (m)")
    ax_p.set_ylabel("y (m)")
    ax_p.set_title("camera centres, top view")
    ax_p.grid(True, alpha=0.3)
    ax_p.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    with atomic_path(out_path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    return out_path


def _stage_rows(stages: dict) -> list[str]:
    rows = []
    for name in [n for n in STAGE_ORDER if n in stages] + [n for n in stages if n not in STAGE_ORDER]:
        e = stages[name]
        if name == "report":  # this page is being written: its own entry says 'running'
            rows.append("| report | (this page) | - | - |")
            continue
        mem = e.get("peak_rss_mb", {})
        rows.append(f"| {name} | {e.get('status')} | {_fmt(e.get('seconds'), 1)} | {mem.get('self', '-')} / "
                    f"{mem.get('children', '-')} |")
    return rows


def _mode_label(mode: str | None) -> str:
    from ..core.config import SCHEMA

    return f"{mode} (default)" if mode == SCHEMA["scr.mode"].default else str(mode)


def write_report(ws: Workspace, cfg: dict) -> Path:
    from ..core.capture import read_capture_json

    manifest = ws.read_manifest()
    summary = _read_json(ws.eval_dir / "summary.json")
    stages = manifest.get("stages", {})
    train = stages.get("train", {}).get("summary", {})
    lines = ["# PoI report", "", f"Workspace: `{ws.root}`  ", f"Scene source: {cfg['scene']['source']} "
             f"{cfg['scene'].get('path') or ''}", "", "## Localisation of the query images", ""]
    runs = []
    before = None
    if summary and (ws.eval_dir / "poses.csv").is_file():
        runs.append({"label": _mode_label(cfg["scr"].get("mode")),  # the final poses: refined when refinement ran (its column says)
                     "summary": summary, "train": train, "poses": read_poses(ws.eval_dir / "poses.csv"),
                     "poses_path": ws.eval_dir / "poses.csv"})
        before = before_refinement(runs[0])
        for mode, sub_root in current_comparisons(ws, cfg).items():
            sub = Workspace(sub_root)
            sub_summary = _read_json(sub.eval_dir / "summary.json")
            runs.append({"label": _mode_label(mode),
                         "summary": sub_summary,
                         "train": sub.stage_entry("train").get("summary", {}),
                         "poses": read_poses(sub.eval_dir / "poses.csv"), "workspace": sub_root})
    if runs:
        lines += modes_table(runs[:1] + ([before] if before else []) + runs[1:])
        if before:
            lines += ["", refinement_sentence(runs[0])]
        for other in runs[1:]:
            lines += ["", comparison_sentence(runs[0], other)]
        if len(runs) > 1:
            lines += ["", "Every mode trained on the same mapping views (the modes that use novel views on the same "
                      f"novel views) with seed {cfg['scr'].get('seed')} and was evaluated on the same queries; the "
                      "compared runs are in " + ", ".join(f"`{os.path.relpath(r['workspace'], ws.root)}/`"
                                                          for r in runs[1:]) + "."]
    else:
        lines += localisation_table(summary)
    lines += ["", "## Stages", "", "| stage | status | seconds | peak memory (MiB, self / children) |", "|---|---|---|---|"]
    lines += _stage_rows(stages)
    if train:
        lines += ["", "## PoI filter", "",
                  f"Mode `{train.get('mode')}`: {train.get('poi_kept')} of {train.get('novel_total')} novel pixels "
                  f"(feature cells) kept ({100 * float(train.get('poi_fraction') or 0):.1f} %), "
                  f"{train.get('iterations')} iterations."]
    sampled = stages.get("sample", {}).get("summary", {})
    if sampled.get("strategy"):
        lines += ["", f"Novel views: {sampled.get('novel')}, placed by `{sampled['strategy']}`"
                      + (f" (novel.strategy = auto: {sampled['strategy_reason']})." if sampled.get("strategy_reason")
                         else ".")]
    g = stages.get("gaussians", {}).get("summary", {})
    if g.get("heldout"):
        lines += ["", f"Gaussian model: {g.get('gaussians')} Gaussians; held-out PSNR "
                      f"{_fmt(g['heldout'].get('psnr'))} dB on {g['heldout'].get('views')} query views."]
    pictures = []
    if runs:
        centres = None
        try:
            cap = read_capture_json(ws.capture_dir / "capture.json")
            centres = np.array([v.centre for v in cap.views_of_kind("mapping")])
        except (OSError, ValueError, KeyError):
            pass
        shown = runs[:1] + ([before] if before else []) + runs[1:]
        plot = comparison_plot(shown, ws.report_dir / "localisation.png", centres,
                               title=" vs ".join(r["label"] for r in runs) if len(runs) > 1 else runs[0]["label"])
        pictures.append(("Localisation: error CDFs and estimated camera centres"
                         + (" of both modes" if len(runs) > 1 else "")
                         + (", before and after refinement" if before else ""), plot))
    sheet = poi_contact_sheet(ws, ws.report_dir / "poi_masks.png")
    if sheet is not None:
        pictures.append(("Novel views as SCR trained on them (left; warp-refined where a refiner ran) and their PoI masks (right: rejected pixels in red)",
                         sheet))
    if pictures:
        lines += ["", "## Pictures", ""]
        for title, p in pictures:
            lines += [f"### {title}", "", f"![{title}]({os.path.relpath(p, ws.report_dir)})", ""]
    lines += ["", "## Files", "", f"- novel-view EXRs: `{ws.exr_dir}`", f"- per-frame poses and errors: `{ws.eval_dir / 'poses.csv'}`",
              f"- Blender scene: `{ws.blend_path}`", f"- manifest: `{ws.manifest_path}`", ""]
    return write_text_atomic(ws.report_dir / "report.md", "\n".join(lines))


def write_batch_table(out_dir: Path, rows: list[dict]) -> Path:
    """One table (CSV + Markdown) of every scene's localisation summary."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    full = []
    for r in rows:
        s = _read_json(Path(r["workspace"]) / "eval" / "summary.json")
        full.append({**r, "median_translation_cm": s.get("median_translation_cm"),
                     "median_rotation_deg": s.get("median_rotation_deg"),
                     **{k: v for k, v in s.items() if k.startswith("recall_")}})
    keys = sorted({k for r in full for k in r}, key=lambda k: (k not in ("scene", "status"), k))
    csv_path = out_dir / "results.csv"
    with open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(full)
    md = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    md += ["| " + " | ".join(_fmt(r.get(k)) for k in keys) + " |" for r in full]
    (out_dir / "results.md").write_text("\n".join(md) + "\n")
    return csv_path
