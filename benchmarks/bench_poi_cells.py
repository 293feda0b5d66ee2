"""Which novel cells a PoI run kept, judged cell by cell by a head that never saw them.

Reads finished SCR runs of one workspace (their ``scr`` folders: the feature buffer and the final
checkpoint, whose filter state says which novel entries are still in the PoI set) and a judge, the
head of a run trained without novel pixels (``base``). For every novel entry (one 8x8 cell of a
novel view) the judge's reprojection error under the novel camera says how consistent the cell's
content is with the scene the mapping photos show; the table gives its percentiles over the cells
each run kept and rejected, and the share above a harmful level (the sparse setting's novel pixels
sit near 38 px under poa training, docs/results.md). Runs of one seed share their buffer (checked).
Figures only, never assertions::

    .venv/bin/python benchmarks/bench_poi_cells.py --judge ws/ablation/base_s0/scr/head.pt \\
        --run first=ws/ablation/poi_s0/scr --run majority=ws_maj/ablation/poi_s0/scr
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.core.atomic import write_json_atomic  # noqa: E402
from pipeline.core.errors import InputError  # noqa: E402
from pipeline.scr.head import load_head  # noqa: E402
from pipeline.scr.loss import MAX_REPROJECTION, reprojection  # noqa: E402

PERCENTILES = (25, 50, 75, 90)


def _one(folder: Path, prefix: str) -> Path:
    found = sorted(folder.glob(f"{prefix}-*.pt"))
    if len(found) != 1:
        sys.exit(f"{folder}: expected one {prefix}-*.pt, found {len(found)}")
    return found[0]


def judge_errors(head, buffer: dict, chunk: int = 65536) -> np.ndarray:
    """The judge's reprojection error (px) of every buffer entry; an invalid prediction (behind the
    camera, too near or far) counts as ``MAX_REPROJECTION``, the loss's own limit."""
    out = []
    with torch.no_grad():
        for s in range(0, len(buffer["features"]), chunk):
            sl = slice(s, s + chunk)
            fr = buffer["frame"][sl]
            coords = head(buffer["features"][sl].float())
            _, err, valid = reprojection(coords, buffer["pixels"][sl], buffer["frame_K"][fr],
                                         buffer["frame_R"][fr], buffer["frame_t"][fr])
            out.append(torch.where(valid, err, torch.full_like(err, MAX_REPROJECTION)).numpy())
    return np.concatenate(out)


def summary(errors: np.ndarray, harmful: float) -> dict:
    if not len(errors):
        return {"cells": 0}
    return {"cells": int(len(errors)), **{f"p{p}": float(np.percentile(errors, p)) for p in PERCENTILES},
            "above_harmful": float(np.mean(errors > harmful))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--judge", required=True, help="head.pt of a run trained without novel pixels (base)")
    ap.add_argument("--run", action="append", required=True, metavar="LABEL=SCR_FOLDER",
                    help="a finished run's scr folder (buffer-*.pt, checkpoint-*.pt); repeatable")
    ap.add_argument("--harmful", type=float, default=38.0, help="judge error (px) counted as harmful")
    ap.add_argument("--json", default=None, help="also write the figures to this file")
    ap.add_argument("--figure", default=None, help="also draw the cells of a few novel views into this image (.jpg keeps it small)")
    ap.add_argument("--exr-dir", default=None, help="the novel views' EXRs (the figure's pictures)")
    a = ap.parse_args(argv)
    try:
        head = load_head(a.judge)
    except InputError as exc:
        sys.exit(f"--judge: {exc}")
    runs, buffer, errors = {}, None, None
    for spec in a.run:
        label, _, folder = spec.partition("=")
        if not label or not folder or not Path(folder).is_dir():
            sys.exit(f"--run {spec}: expected LABEL=SCR_FOLDER with an existing folder")
        folder = Path(folder)
        buf = torch.load(_one(folder, "buffer"), map_location="cpu", weights_only=True)
        if buffer is None:
            buffer, errors = buf, judge_errors(head, buf)
        elif not (torch.equal(buf["pixels"], buffer["pixels"]) and torch.equal(buf["frame"], buffer["frame"])):
            sys.exit(f"{folder}: its buffer is not the first run's (another seed or other novel views)")
        ck = torch.load(_one(folder, "checkpoint"), map_location="cpu", weights_only=True)
        runs[label] = ck["filter"]["active"].numpy()
    novel = buffer["is_novel"].numpy()
    rows = {"judge": str(a.judge), "harmful_px": a.harmful, "mapping": summary(errors[~novel], a.harmful),
            "novel": summary(errors[novel], a.harmful), "runs": {}}
    for label, active in runs.items():
        kept = active & novel
        rows["runs"][label] = {"kept_share": float(kept.sum() / novel.sum()),
                               "kept": summary(errors[kept], a.harmful),
                               "rejected": summary(errors[novel & ~active], a.harmful)}
    labels = list(runs)
    for i, la in enumerate(labels):
        for lb in labels[i + 1:]:
            only_b = novel & runs[lb] & ~runs[la]
            only_a = novel & runs[la] & ~runs[lb]
            rows["runs"][f"{lb} not {la}"] = {"kept_share": float(only_b.sum() / novel.sum()),
                                              "kept": summary(errors[only_b], a.harmful)}
            rows["runs"][f"{la} not {lb}"] = {"kept_share": float(only_a.sum() / novel.sum()),
                                              "kept": summary(errors[only_a], a.harmful)}

    def line(name, s, share=""):
        if not s.get("cells"):
            return f"| {name} | {share} | 0 | | | | | |"
        return (f"| {name} | {share} | {s['cells']} | " + " | ".join(f"{s[f'p{p}']:.1f}" for p in PERCENTILES)
                + f" | {100 * s['above_harmful']:.1f} % |")

    print(f"judge: {a.judge}; errors in working-resolution px; harmful above {a.harmful:g} px")
    print("| cells | share of novel | count | p25 | p50 | p75 | p90 | above harmful |")
    print("|---|---|---|---|---|---|---|---|")
    print(line("mapping entries", rows["mapping"]))
    print(line("all novel", rows["novel"], "100 %"))
    for label, r in rows["runs"].items():
        share = f"{100 * r['kept_share']:.1f} %"
        print(line(f"{label}: kept", r["kept"], share))
        if "rejected" in r:
            print(line(f"{label}: rejected", r["rejected"], f"{100 - 100 * r['kept_share']:.1f} %"))
    if a.json:
        write_json_atomic(a.json, rows, indent=1, sort_keys=False)
    if a.figure:
        draw(a.figure, buffer, errors, runs, a.harmful, a.exr_dir)
    return 0


def draw(path, buffer: dict, errors: np.ndarray, runs: dict, harmful: float, exr_dir=None, n_views: int = 4):
    """Per novel view (the ``n_views`` with the most cells): its picture, the judge's error per
    cell and, per run, the cells it kept (green) and rejected (red)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.colors import LogNorm
    from matplotlib.figure import Figure

    novel = buffer["is_novel"].numpy()
    view = buffer["frame_view"].numpy()[buffer["frame"].numpy()]
    cells = buffer["cell"].numpy()
    counts = np.bincount(view[novel], minlength=len(buffer["view_names"]))
    views = sorted(v for v in np.argsort(counts)[::-1][:n_views] if counts[v])
    cols = 2 + len(runs)
    fig = Figure(figsize=(3.2 * cols, 2.5 * len(views)))
    for r, v in enumerate(views):
        h, w = buffer["novel_grids"][int(v)]
        sel = novel & (view == v)
        rr, cc = cells[sel, 0], cells[sel, 1]
        err = np.full((h, w), np.nan)
        err[rr, cc] = errors[sel]
        name = buffer["view_names"][v]
        ax = fig.add_subplot(len(views), cols, r * cols + 1)
        exr = Path(exr_dir) / f"{name}.exr" if exr_dir else None
        if exr is not None and exr.is_file():
            from pipeline.io.exr import read_view_exr

            rgb = read_view_exr(exr).training_rgb()
            ax.imshow(np.clip(rgb, 0, 1) ** (1 / 2.2))
        ax.set_title(name, fontsize=8), ax.axis("off")
        ax = fig.add_subplot(len(views), cols, r * cols + 2)
        im = ax.imshow(err, cmap="magma", norm=LogNorm(1, 1000))
        ax.set_title(f"judge error (px), {int(np.mean(errors[sel] > harmful) * 100)} % > {harmful:g}", fontsize=8)
        ax.axis("off")
        fig.colorbar(im, ax=ax, fraction=0.035)
        for k, (label, active) in enumerate(runs.items()):
            m = np.full((h, w, 3), 0.85)
            m[rr, cc] = np.where(active[sel, None], [0.1, 0.7, 0.2], [0.85, 0.1, 0.1])
            ax = fig.add_subplot(len(views), cols, r * cols + 3 + k)
            ax.imshow(m), ax.axis("off")
            ax.set_title(f"{label}: kept {int(100 * active[sel].mean())} % (green)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=80)  # a .jpg path keeps the file small (the cell maps compress poorly as PNG)


if __name__ == "__main__":
    raise SystemExit(main())
