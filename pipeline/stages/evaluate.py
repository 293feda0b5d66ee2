"""Stage ``evaluate``: localise every query view with the trained head (PnP-RANSAC) and compare
with its reference pose; with ``evaluate.refine = "render"`` each SCR pose is then refined against
a view made at it (:mod:`pipeline.scr.pose_refine`).

Writes ``eval/poses.csv`` (per query), ``eval/summary.json`` (medians and recalls) and
``eval/errors.png`` (error CDF and trajectory); with refinement both before and after. Background
job (torch).
"""
from __future__ import annotations

from ..core.config import SCHEMA
from ..core.errors import StageError
from .base import Stage, StageContext, load_capture, run_in_job
from .train import scr_config

PHOTO_CACHE = 16  # mapping photos kept in memory for the refinement's warp (the nearest repeat query to query)


def refine_method(cfg: dict) -> str:
    return (cfg.get("evaluate") or {}).get("refine") or SCHEMA["evaluate.refine"].default


def pose_refiner(ws, cfg: dict, capture, sc=None):
    """``refine(view, rgb, estimate) -> ((R, t), RefineMeta)`` for ``evaluate.refine = "render"``
    (None for "none"): the Gaussian model's render at the SCR pose, warped from the nearest mapping
    photos (their registered depth, else the model's, cached in ``novel/refdepth``)."""
    if refine_method(cfg) == "none":
        return None
    from types import SimpleNamespace

    from ..gaussians.model import read_ply
    from ..io.images import load_image
    from ..scr.pose_refine import GaussianReference, RefineSettings, XFeatMatcher, refine_pose
    from ..views.refiner_base import ReferenceView
    from ..views.warp import select_references
    from ..views.reference import ReferenceDepths

    settings = RefineSettings.from_config(cfg["evaluate"])
    if not ws.gaussians_ply.is_file():
        raise StageError(f"{ws.gaussians_ply}: evaluate.refine = \"render\" needs the Gaussian model; run the "
                         "'gaussians' stage first (or set evaluate.refine = \"none\")")
    model = read_ply(ws.gaussians_ply)
    references = None
    mapping = capture.views_of_kind("mapping")
    if settings.reference == "warp" and mapping:
        depths = ReferenceDepths(ws, capture, model, ws.stage_entry("gaussians").get("output_key"), "cpu",
                                 int(cfg["render"].get("reference_depth_scale") or 1),  # the render stage's cache
                                 keep=4 * PHOTO_CACHE)
        photos: dict = {}

        def photo(mv):
            if mv.name not in photos:
                if len(photos) >= PHOTO_CACHE:
                    photos.pop(next(iter(photos)))
                photos[mv.name] = load_image(capture.image_path(mv), None, camera=mv.camera, camera_id=mv.camera_id)
            return photos[mv.name]

        def references(R, t, k):
            chosen = select_references(SimpleNamespace(R=R, t=t), mapping, k)
            return [ReferenceView(mapping[i].name, i, photo(mapping[i]), mapping[i].camera, mapping[i].R,
                                  mapping[i].t, depths.get(mapping[i])) for i in chosen]

    weights = sc.encoder_weights if sc is not None and sc.encoder == "xfeat" else None
    matcher = XFeatMatcher(keypoints=settings.keypoints, min_similarity=settings.min_similarity,
                           weights_path=weights)
    reference = GaussianReference(model, references)

    def refine(view, rgb, estimate):
        return refine_pose(rgb, view.camera, estimate, reference, settings, matcher, name=view.name)

    return refine


def job(ctx: StageContext) -> dict:
    import torch

    from ..io.datasets import load_rgb
    from ..scr.encoder import load_encoder
    from ..scr.evaluate import evaluate
    from ..scr.head import load_head
    from ..scr.localize import localize
    from ..scr.train import SCRConfig

    ws, cfg, reporter = ctx.ws, ctx.config, ctx.reporter
    capture = load_capture(ws)
    queries = capture.views_of_kind("query")
    if not queries:
        raise StageError(f"{ws.capture_dir / 'capture.json'}: no query views to evaluate")
    head_path = ws.scr_dir / "head.pt"
    if not head_path.is_file():
        raise StageError(f"{head_path}: no trained head; run the 'train' stage first")
    sc = SCRConfig.from_dict(scr_config(cfg, capture))
    torch.set_num_threads(max(1, sc.threads))
    head = load_head(head_path)
    encoder = load_encoder(sc.encoder, sc.encoder_weights)
    refine = pose_refiner(ws, cfg, capture, sc)
    estimates, refined = [], ({} if refine is not None else None)
    for i, q in enumerate(queries):
        if reporter.should_stop():
            return {"status": "cancelled"}
        estimates += localize(head, encoder, [q], image_root=capture.image_dir, image_height=sc.buffer.image_height,
                              solver=cfg["evaluate"]["ransac"], autocast=sc.autocast)
        metrics = {"inliers": estimates[-1].inliers}
        if refine is not None:
            rgb = load_rgb(capture.image_path(q), q.camera, q.camera_id)
            refined[q.name] = refine(q, rgb, estimates[-1])
            meta = refined[q.name][1]
            metrics.update(refine_inliers=meta.inliers, refined=meta.accepted)
        reporter.progress(i + 1, len(queries), **metrics)
    summary = evaluate(estimates, {v.name: v for v in queries}, out_dir=ws.eval_dir,
                       title=f"{cfg['scene']['source']} ({sc.mode})", refined=refined)
    if refined is not None:
        r = summary["refine"]
        reporter.log(f"refinement ({refine_method(cfg)}): accepted for {r['accepted']} of {r['frames']} queries, "
                     f"median "
                     f"{summary['median_translation_cm_before']:.2f} -> {summary['median_translation_cm']:.2f} cm, "
                     f"{r['mean_seconds']:.2f} s per query")
    return summary


def run(ctx: StageContext) -> dict:
    r = run_in_job(ctx, "evaluate")
    return {"outputs": ["eval/summary.json"], **r}


def dependencies(cfg: dict) -> tuple:
    """The refinement reads the Gaussian model too."""
    return ("capture", "train") + (("gaussians",) if refine_method(cfg) != "none" else ())


STAGE = Stage("evaluate", run, sections=("evaluate",), depends=("capture", "train"),
              description="localise the query images", job=job, depends_for=dependencies)
