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
from ..core.errors import InputError, StageError
from ..views.reference import ReferenceDepths, reference_choice, references_for
from ..workspace.workspace import fingerprint
from .base import Stage, StageContext, load_capture, load_novel_views, remove_orphans, run_in_job

RENDER_KEY_ATTR = "poiRenderKey"


def view_render_key(view: View, model_key: str | None, render_cfg: dict, references=None) -> str:
    """What makes a view's render: its camera and pose, the model, the render settings (and the
    names of its reference views where they depend on more than the view itself)."""
    cam = view.camera
    parts = ["render", [cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy],
             np.round(np.asarray(view.R, float), 9).tolist(), np.round(np.asarray(view.t, float), 9).tolist(),
             model_key, render_cfg]
    if references is not None:
        parts.append(list(references))
    return fingerprint(*parts)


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


def refine_view(refiner, request):
    """``refiner.refine_view(request)``; a user backend written to the older image-only interface
    (an object with ``refine(images, references)``) is refined through that."""
    from ..views.refiner_base import RefineResult

    if hasattr(refiner, "refine_view"):
        result = refiner.refine_view(request)
    elif hasattr(refiner, "refine"):
        refs = [request.references[0].image] if getattr(refiner, "uses_references", False) and request.references else None
        result = RefineResult(refiner.refine([request.image], refs)[0])
    else:
        raise StageError(f"refiner {type(refiner).__name__} has neither refine_view(request) nor "
                         "refine(images, references): see docs/refine.md")
    image = np.asarray(result.image, np.float32)
    if image.shape != request.image.shape:
        raise StageError(f"refiner {getattr(refiner, 'name', type(refiner).__name__)!r} returned a "
                         f"{image.shape} image for the {request.image.shape} render of {request.name}")
    return result


def job(ctx: StageContext) -> dict:
    import torch

    from ..gaussians.model import read_ply
    from ..gaussians.render import render
    from ..io.exr import verify_view_exr, write_view_exr
    from ..io.exr_header import structure_problem
    from ..views.refiner_base import RefineRequest

    ws, cfg, reporter = ctx.ws, ctx.config, ctx.reporter
    torch.set_num_threads(2)
    capture = load_capture(ws)
    views = load_novel_views(ws)
    model_key = ws.stage_entry("gaussians").get("output_key")
    mapping = capture.views_of_kind("mapping")
    pool = cfg["render"].get("reference_pool") or "shared"
    refiner, chosen = None, {}
    if pool == "shared":  # a view's references depend on the other views: they enter its key
        refiner = _refiner(cfg)
        chosen = reference_choice(refiner, views, mapping, pool)
    keys = {v.name: view_render_key(v, model_key, cfg["render"],
                                    [mapping[i].name for i in chosen[v.name]] if v.name in chosen else None)
            for v in views}
    ws.exr_dir.mkdir(parents=True, exist_ok=True)
    removed = remove_orphans(ws.exr_dir, keys, ".exr")
    todo, damaged = [], []
    for v in views:
        path = ws.exr_dir / f"{v.name}.exr"
        if existing_key(path) != keys[v.name]:
            todo.append(v)
            continue
        # the key alone does not make it current: the file must read to the end with every layer
        problem = structure_problem(path, stage="render") or verify_view_exr(path, stage="render")
        if problem is not None:
            todo.append(v)
            damaged.append(f"{path.name} ({problem})")
    if removed:
        reporter.log(f"removed {len(removed)} EXRs of views no longer in novel/views.json")
    if damaged:
        reporter.log(f"re-rendering {len(damaged)} damaged EXR(s): {', '.join(damaged[:3])}"
                     + (" ..." if len(damaged) > 3 else ""))
    reporter.log(f"{len(todo)} of {len(views)} views to render ({len(views) - len(todo)} current)")
    model = read_ply(ws.gaussians_ply) if todo else None
    if refiner is None and todo:
        refiner = _refiner(cfg)
        chosen = reference_choice(refiner, todo, mapping, pool)
    geometry = bool(getattr(refiner, "needs_geometry", False))
    backend = cfg["render"]["backend"]
    depths = ReferenceDepths(ws, capture, model, model_key, backend,
                             int(cfg["render"].get("reference_depth_scale", 1) or 1)) if geometry else None
    warped = []
    for i, v in enumerate(todo):
        if reporter.should_stop():
            return {"status": "cancelled"}
        with torch.no_grad():
            r = render(model, v.camera, v.R, v.t, backend=backend, return_median_depth=geometry)
        rgb = r["rgb"].clamp(0, 1).cpu().numpy().astype(np.float32)
        alpha = r["alpha"].cpu().numpy().astype(np.float32)
        depth = r["depth"].cpu().numpy().astype(np.float32)
        refined, extra, attributes = None, {}, {RENDER_KEY_ATTR: keys[v.name]}
        if refiner is not None:
            request = RefineRequest(image=rgb, camera=v.camera, R=v.R, t=v.t, alpha=alpha, depth=depth,
                                    median_depth=r["median_depth"].cpu().numpy().astype(np.float32) if geometry else None,
                                    references=references_for(refiner, v, mapping, capture, depths,
                                                              chosen.get(v.name)), name=v.name)
            result = refine_view(refiner, request)
            refined = srgb_to_linear(result.image)
            extra = dict(result.layers or {})
            attributes.update({str(k): str(val) for k, val in (result.attributes or {}).items()})
            if "WarpWeight" in extra:
                warped.append(float((np.asarray(extra["WarpWeight"]) > 0).mean()))
        write_view_exr(ws.exr_dir / f"{v.name}.exr", rgb=srgb_to_linear(rgb), alpha=alpha, depth=depth,
                       refined=refined, camera=v.camera, R=v.R, t=v.t, stage="render", attributes=attributes,
                       refiner_layers=extra)
        reporter.progress(i + 1, len(todo), coverage=float(alpha.mean()))
    reporter.progress(len(todo), max(1, len(todo)))
    out = {"views": len(views), "rendered": len(todo), "kept": len(views) - len(todo), "removed": len(removed),
           "refiner": cfg["render"]["refiner"], "keys": keys}
    if depths is not None:
        out["reference_depths_rendered"] = depths.rendered
    if warped:
        out["warped_fraction"] = round(float(np.mean(warped)), 4)
    return out


def check(ctx: StageContext, entry: dict) -> str | None:
    """Every view the stage rendered still has its EXR, made with the recorded key, and whole
    (every layer its header lists, all its pixel data; checked without the OpenEXR module)."""
    from ..io.exr_header import structure_problem

    for name, key in sorted((entry.get("content") or {}).items()):
        path = ctx.ws.exr_dir / f"{name}.exr"
        if existing_key(path) != key:
            return f"novel/exr/{name}.exr is missing or was replaced"
        problem = structure_problem(path, stage="render")
        if problem is not None:
            return f"novel/exr/{name}.exr is damaged: {problem}"
    return None


def run(ctx: StageContext) -> dict:
    r = run_in_job(ctx, "render")
    keys = r.pop("keys", {})
    return {"outputs": ["novel/exr"], "content": keys, **r}


STAGE = Stage("render", run, sections=("render",), depends=("sample", "gaussians"),
              description="render novel views into layered EXRs", job=job, check=check)
