"""The run's report: a Markdown page with the localisation table, stage timings, PoI statistics and
pictures (error plots from the evaluation, a contact sheet of novel views with their PoI masks)."""
from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np

from ..core.atomic import save_image_atomic, write_text_atomic
from .workspace import Workspace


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
    """Novel views side by side with their PoI masks: rejected pixels tinted red, never-evaluated
    (low opacity) pixels darkened. Returns the PNG path, or None when no EXR has a PoI layer."""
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
        rgb = view.layer("Beauty")[..., :3]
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
        cv2.putText(pair, label, (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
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


def _fmt(v, digits=2):
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def localisation_table(summary: dict) -> list[str]:
    if not summary:
        return ["(no evaluation yet)"]
    rec = {k[len("recall_"):]: v for k, v in summary.items() if k.startswith("recall_")}
    head = "| queries | median t (cm) | median R (deg) | " + " | ".join(rec.keys()) + " |"
    sep = "|" + "---|" * (3 + len(rec))
    row = (f"| {summary.get('frames', '-')} | {_fmt(summary.get('median_translation_cm'))} | "
           f"{_fmt(summary.get('median_rotation_deg'))} | " + " | ".join(f"{100 * float(v):.1f} %" for v in rec.values()) + " |")
    return [head, sep, row]


def write_report(ws: Workspace, cfg: dict) -> Path:
    manifest = ws.read_manifest()
    summary = _read_json(ws.eval_dir / "summary.json")
    stages = manifest.get("stages", {})
    lines = ["# PoI report", "", f"Workspace: `{ws.root}`  ", f"Scene source: {cfg['scene']['source']} "
             f"{cfg['scene'].get('path') or ''}", "", "## Localisation of the query images", ""]
    lines += localisation_table(summary)
    lines += ["", "## Stages", "", "| stage | status | seconds | peak memory (MiB, self / children) |", "|---|---|---|---|"]
    for name, e in stages.items():
        mem = e.get("peak_rss_mb", {})
        lines.append(f"| {name} | {e.get('status')} | {_fmt(e.get('seconds'), 1)} | {mem.get('self', '-')} / {mem.get('children', '-')} |")
    train = stages.get("train", {}).get("summary", {})
    if train:
        lines += ["", "## PoI filter", "",
                  f"Mode `{train.get('mode')}`: {train.get('poi_kept')} of {train.get('novel_total')} novel pixels "
                  f"(feature cells) kept ({100 * float(train.get('poi_fraction') or 0):.1f} %), "
                  f"{train.get('iterations')} iterations."]
    g = stages.get("gaussians", {}).get("summary", {})
    if g.get("heldout"):
        lines += ["", f"Gaussian model: {g.get('gaussians')} Gaussians; held-out PSNR "
                      f"{_fmt(g['heldout'].get('psnr'))} dB on {g['heldout'].get('views')} query views."]
    pictures = []
    sheet = poi_contact_sheet(ws, ws.report_dir / "poi_masks.png")
    if sheet is not None:
        pictures.append(("Novel views and their PoI masks (rejected pixels in red)", sheet))
    for png in sorted(ws.eval_dir.glob("*.png")):
        pictures.append((png.stem.replace("_", " "), png))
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
