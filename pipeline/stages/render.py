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
from ..runner.workspace import fingerprint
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


class ReferenceDepths:
    """Depth maps of the mapping views for refiners that need geometry: the capture's registered
    depth where it has one (the demo room's exact depth), else the Gaussian model's median depth
    rendered once at the view's pose and kept in ``novel/refdepth/<view>.npz`` with the model's key."""

    def __init__(self, ws, capture, model, model_key, backend: str, scale: int = 1, keep: int | None = None):
        self.folder = ws.novel_dir / "refdepth"
        self.scale = max(1, int(scale))
        self.capture, self.model, self.backend = capture, model, backend
        self.model_key = str(model_key) + ("" if self.scale == 1 else f"/{self.scale}")
        self._memo: dict[str, np.ndarray] = {}
        self.keep = keep  # at most this many depth maps in memory (the oldest go first); None: all
        self.rendered = 0

    def get(self, view) -> np.ndarray:
        if view.name in self._memo:
            return self._memo[view.name]
        from ..core.depth import depth_path

        registered = depth_path(self.capture.image_dir, view.name)
        if registered.is_file():
            depth = np.load(registered).astype(np.float32)
        else:
            depth = self._cached(view)
        if self.keep is not None and len(self._memo) >= self.keep:
            self._memo.pop(next(iter(self._memo)))
        self._memo[view.name] = depth
        return depth

    def _cached(self, view) -> np.ndarray:
        import torch

        from ..core.atomic import atomic_path
        from ..gaussians.render import render

        path = self.folder / f"{view.name}.npz"
        if path.is_file():
            try:
                with np.load(path) as f:
                    if str(f["model_key"]) == self.model_key:
                        return f["depth"].astype(np.float32)
            except (OSError, ValueError, KeyError):
                pass  # unreadable or another model's: render again
        cam = view.camera
        if self.scale > 1:  # the same field of view at 1/scale of the pixels
            cam = cam.scaled(max(1, round(cam.width / self.scale)), max(1, round(cam.height / self.scale)))
        with torch.no_grad():
            r = render(self.model, cam, view.R, view.t, backend=self.backend, return_median_depth=True)
        depth = r["median_depth"].cpu().numpy().astype(np.float32)
        with atomic_path(path, suffix=".npz") as tmp:
            np.savez(tmp, depth=depth, model_key=np.array(self.model_key))
        self.rendered += 1
        return depth


def reference_choice(refiner, views, mapping, pool: str = "nearest") -> dict[str, list[int]]:
    """For each novel view (by name) the indices into ``mapping`` of the references the refiner
    asked for (``reference_count``), nearest first. ``pool = "nearest"``: the k nearest of all
    mapping views; ``"shared"``: the k nearest among the pool of views that are some novel view's
    nearest, so that a geometry refiner renders at most one reference depth per novel view (each
    view's own nearest is always among its references)."""
    from ..views.refine import k_nearest_reference_views

    if not getattr(refiner, "uses_references", False) or not views:
        return {}
    if not mapping:
        raise StageError(f"[render] the refiner {getattr(refiner, 'name', '')!r} takes its references from the "
                         "mapping views, and the capture has none")
    k = int(getattr(refiner, "reference_count", 1) or 1)
    if pool == "nearest":
        return {v.name: k_nearest_reference_views(v, mapping, k) for v in views}
    if pool != "shared":
        raise StageError(f"[render] render.reference_pool: expected nearest or shared, got {pool!r}")
    members = sorted({k_nearest_reference_views(v, mapping, 1)[0] for v in views})
    sub = [mapping[i] for i in members]
    return {v.name: [members[j] for j in k_nearest_reference_views(v, sub, k)] for v in views}


def references_for(refiner, view, mapping, capture, depths: ReferenceDepths | None, chosen=None):
    """The reference views the refiner asked for (``chosen``: indices into ``mapping`` from
    :func:`reference_choice`; default the ``reference_count`` nearest mapping views): photos at
    their own size with depth for geometry refiners, else resized to the novel view."""
    from ..gaussians.train import load_image
    from ..views.refiner_base import ReferenceView

    if not getattr(refiner, "uses_references", False):
        return []
    if chosen is None:
        chosen = reference_choice(refiner, [view], mapping)[view.name]
    geometry = bool(getattr(refiner, "needs_geometry", False))
    refs = []
    for i in chosen:
        mv = mapping[i]
        size = None if geometry else (view.camera.width, view.camera.height)
        image = load_image(capture.image_path(mv), size, camera=mv.camera, camera_id=mv.camera_id)
        refs.append(ReferenceView(mv.name, i, image, mv.camera, mv.R, mv.t,
                                  depths.get(mv) if geometry and depths is not None else None))
    return refs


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
