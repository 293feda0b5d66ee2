"""Stage ``sample``: novel camera poses around the anchors (``novel.anchors``).

Writes ``novel/views.json`` and a COLMAP model of the novel cameras in ``novel/colmap/``.
Background job (the coverage check renders the Gaussian model).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.capture import Capture, View, read_capture_json, write_capture_json
from ..core.errors import InputError
from .base import Stage, StageContext, load_capture, run_in_job
from .capture import write_colmap


def sampling_settings(cfg: dict):
    """The sampler's settings from the config's ``novel`` section (the schema's keys and defaults)."""
    from ..views.sampling import SamplingSettings

    return SamplingSettings.from_config(cfg["novel"])


def _anchor_path(cfg: dict) -> Path | None:
    which = str(cfg["novel"].get("anchors", "mapping") or "mapping")
    return None if which in ("mapping", "query") else Path(which).expanduser()


def novel_anchors(capture: Capture, cfg: dict) -> list[View]:
    """The poses novel views are sampled around (``novel.anchors``: 'mapping', 'query', or a
    views.json / COLMAP model folder of user poses)."""
    path = _anchor_path(cfg)
    if path is None:
        which = str(cfg["novel"].get("anchors") or "mapping")
        views = capture.views_of_kind(which)
        if not views:
            raise InputError(capture.source or "capture", f"novel.anchors = {which!r} but the capture has no {which} views")
        return views
    if path.is_file():
        views = read_capture_json(path).views
    elif path.is_dir():
        from ..io.colmap import read_model

        views = read_model(path)[0].views
    else:
        raise InputError(path, "novel.anchors: no such views.json or COLMAP model folder "
                               "(or use 'mapping' / 'query')")
    if not views:
        raise InputError(path, "novel.anchors: the file holds no camera poses")
    return views


def job(ctx: StageContext) -> dict:
    from ..gaussians.model import read_ply
    from ..views.sampling import resolve_strategy, sample_novel_views

    ws, reporter = ctx.ws, ctx.reporter
    capture = load_capture(ws)
    model = read_ply(ws.gaussians_ply) if ws.gaussians_ply.is_file() else None
    reporter.progress(0, 1)
    anchors = novel_anchors(capture, ctx.config)
    settings, why = resolve_strategy(sampling_settings(ctx.config), anchors, model is not None)
    if why:
        reporter.log(f"novel.strategy = auto: {settings.strategy} ({why})")
    views = sample_novel_views(capture, settings, anchors=anchors, model=model, progress=False)
    novel = Capture(views=views, source=str(ws.novel_dir / "views.json"))
    write_capture_json(ws.novel_dir / "views.json", novel)
    try:
        write_colmap(views, np.zeros((0, 3)), np.zeros((0, 3)), ws.novel_colmap_dir, capture)
    except ImportError:
        pass
    reporter.progress(1, 1, novel=len(views))
    return {"novel": len(views), "strategy": settings.strategy, **({"strategy_reason": why} if why else {})}


def inputs(ctx: StageContext) -> list[Path]:
    path = _anchor_path(ctx.config)
    if path is None:
        return []
    return [p for p in path.iterdir() if p.is_file()] if path.is_dir() else [path]


def run(ctx: StageContext) -> dict:
    r = run_in_job(ctx, "sample")
    return {"outputs": ["novel/views.json"], **r}


STAGE = Stage("sample", run, sections=("novel",), depends=("capture", "gaussians"),
              description="sample novel cameras", job=job, inputs=inputs)
