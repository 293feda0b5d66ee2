"""Stage ``render``: each novel view as a layered EXR (beauty, alpha, depth[, refined]).

Writes ``novel/exr/<view>.exr``. Each EXR records in its header (``poiRenderKey``) the key of what
made it: the view's camera and pose, the Gaussian model's output key and the render settings
(backend, refiner). A rerun renders exactly the views whose key changed (a moved camera, a new
model, another backend or refiner), keeps the others, and removes the EXRs of views that are no
longer in ``novel/views.json``; an interrupted run resumes with the views it finished.
Background job (torch).
"""
from __future__ import annotations

import numpy as np

from ..core.capture import View
from ..core.color import srgb_to_linear
from ..core.errors import InputError
from ..runner.workspace import fingerprint
from .base import Stage, StageContext, load_capture, load_novel_views, remove_orphans, run_in_job

RENDER_KEY_ATTR = "poiRenderKey"


def view_render_key(view: View, model_key: str | None, render_cfg: dict) -> str:
    """What makes a view's render: its camera and pose, the model, the render settings."""
    cam = view.camera
    return fingerprint("render", [cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy],
                       np.round(np.asarray(view.R, float), 9).tolist(), np.round(np.asarray(view.t, float), 9).tolist(),
                       model_key, render_cfg)


def existing_key(path) -> str | None:
    """The render key recorded in an EXR's header (None: missing, unreadable, or written before
    keys). Read without the OpenEXR module: this runs in Blender's process too."""
    from ..io.exr_header import read_string_attribute

    if not path.is_file():
        return None
    try:
        return read_string_attribute(path, RENDER_KEY_ATTR)
    except InputError:
        return None


def _refiner(cfg: dict):
    name = cfg["render"]["refiner"]
    if not name or name == "none":
        return None
    from ..views.refine import get_refiner

    opts = dict(cfg["render"].get("refiner_options") or {})
    if cfg["render"].get("refiner_model"):
        opts["model"] = cfg["render"]["refiner_model"]
    return get_refiner(name, **opts)


def job(ctx: StageContext) -> dict:
    import torch

    from ..gaussians.model import read_ply
    from ..gaussians.render import render
    from ..io.exr import write_view_exr

    ws, cfg, reporter = ctx.ws, ctx.config, ctx.reporter
    torch.set_num_threads(2)
    capture = load_capture(ws)
    views = load_novel_views(ws)
    model_key = ws.stage_entry("gaussians").get("output_key")
    keys = {v.name: view_render_key(v, model_key, cfg["render"]) for v in views}
    ws.exr_dir.mkdir(parents=True, exist_ok=True)
    removed = remove_orphans(ws.exr_dir, keys, ".exr")
    todo = [v for v in views if existing_key(ws.exr_dir / f"{v.name}.exr") != keys[v.name]]
    if removed:
        reporter.log(f"removed {len(removed)} EXRs of views no longer in novel/views.json")
    reporter.log(f"{len(todo)} of {len(views)} views to render ({len(views) - len(todo)} current)")
    model = read_ply(ws.gaussians_ply) if todo else None
    refiner = _refiner(cfg) if todo else None
    mapping = capture.views_of_kind("mapping")
    for i, v in enumerate(todo):
        if reporter.should_stop():
            return {"status": "cancelled"}
        with torch.no_grad():
            r = render(model, v.camera, v.R, v.t, backend=cfg["render"]["backend"])
        rgb = r["rgb"].clamp(0, 1).cpu().numpy().astype(np.float32)
        alpha = r["alpha"].cpu().numpy().astype(np.float32)
        depth = r["depth"].cpu().numpy().astype(np.float32)
        refined = None
        if refiner is not None:
            from ..gaussians.train import load_image
            from ..views.refine import nearest_reference_view

            ref = None
            if refiner.uses_references and mapping:
                mv = mapping[nearest_reference_view(v, mapping)]
                ref = [load_image(capture.image_path(mv), (v.camera.width, v.camera.height), camera=mv.camera,
                                  camera_id=mv.camera_id)]
            refined = srgb_to_linear(refiner.refine([rgb], ref)[0])
        write_view_exr(ws.exr_dir / f"{v.name}.exr", rgb=srgb_to_linear(rgb), alpha=alpha, depth=depth,
                       refined=refined, camera=v.camera, R=v.R, t=v.t, stage="render",
                       attributes={RENDER_KEY_ATTR: keys[v.name]})
        reporter.progress(i + 1, len(todo), coverage=float(alpha.mean()))
    reporter.progress(len(todo), max(1, len(todo)))
    return {"views": len(views), "rendered": len(todo), "kept": len(views) - len(todo), "removed": len(removed),
            "refiner": cfg["render"]["refiner"], "keys": keys}


def check(ctx: StageContext, entry: dict) -> str | None:
    """Every view the stage rendered still has its EXR, made with the recorded key."""
    for name, key in sorted((entry.get("content") or {}).items()):
        if existing_key(ctx.ws.exr_dir / f"{name}.exr") != key:
            return f"novel/exr/{name}.exr is missing or was replaced"
    return None


def run(ctx: StageContext) -> dict:
    r = run_in_job(ctx, "render")
    keys = r.pop("keys", {})
    return {"outputs": ["novel/exr"], "content": keys, **r}


STAGE = Stage("render", run, sections=("render",), depends=("sample", "gaussians"),
              description="render novel views into layered EXRs", job=job, check=check)
