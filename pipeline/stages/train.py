"""Stage ``train``: scene coordinate regression on the mapping views plus the novel views, with
the PoI filter (``scr.mode``: base, poa, por, poi).

Writes ``scr/head.pt`` and, for the novel views, the PoI layers (POI mask, reprojection error,
scene coordinates) into each EXR, a mask picture per view in ``novel/masks/`` and
``novel/poi_summary.json``. Background job (torch); checkpoints every tenth of the run.
"""
from __future__ import annotations

import numpy as np

from ..core.atomic import write_json_atomic
from ..core.camera import resize_nearest
from ..core.capture import Capture
from ..core.color import linear_to_srgb
from ..core.config import DEFAULTS
from ..core.depth import registered_depths
from ..core.errors import InputError, StageError
from ..scr.precision import precision_name
from ..workspace.workspace import Workspace
from .base import Stage, StageContext, load_capture, load_novel_views, remove_orphans, run_in_job

# scr-section keys the stage reads itself: export_layers (write the PoI layers into the EXRs),
# use_refined (train on the Refined layer when an EXR has one; False: on the raw Gaussian render,
# the ablation's 3dgs+poi) and warped_only (the warp's unwarped pixels count as invalid).
PIPELINE_ONLY_SCR_KEYS = ("export_layers", "use_refined", "warped_only")


def scr_config(cfg: dict, capture: Capture | None = None) -> dict:
    """SCR training settings (pipeline-only keys removed). Unless ``scr.buffer.image_height`` is
    set, SCR works at ACE's 480 px height or at the mapping images' own height when they are
    smaller (upsampling adds no detail and changes the features' scale)."""
    s = dict(cfg["scr"])
    for key in PIPELINE_ONLY_SCR_KEYS:
        s.pop(key, None)
    buffer = dict(s.get("buffer") or {})
    if "image_height" not in buffer and capture is not None:
        heights = [v.camera.height for v in capture.views_of_kind("mapping")]
        if heights:
            buffer["image_height"] = int(min(480, max(heights)))
        s["buffer"] = buffer
    return s


def novel_view_images(ws: Workspace, use_refined: bool = True, warped_only: bool = False):
    """Novel views as SCR inputs: the refined render when present (and ``use_refined``), else the
    Gaussian render (sRGB), with the render's accumulated opacity as validity. ``warped_only``: the
    pixels that the warp refiner left as the render (``WarpWeight`` 0) are invalid too (a view
    without the layer, refined otherwise or not at all, keeps its opacity alone)."""
    from ..io.exr import read_view_exr
    from ..scr.buffer import ViewImage

    out = []
    for v in load_novel_views(ws):
        path = ws.exr_dir / f"{v.name}.exr"
        if not path.is_file():
            raise StageError(f"{path}: missing; run the 'render' stage first")
        exr = read_view_exr(path)
        beauty = exr.layer("Beauty")
        rgb = exr.training_rgb(use_refined)
        alpha = np.asarray(beauty[..., 3], np.float32) if beauty.shape[2] == 4 else None
        warped = exr.warped if warped_only else None
        if warped is not None:
            alpha = warped.astype(np.float32) if alpha is None else alpha * warped
        img = (linear_to_srgb(np.asarray(rgb, np.float32)) * 255.0 + 0.5).astype(np.uint8)
        out.append(ViewImage(v, img, alpha))
    return out


def _export_layers(ws: Workspace, result, work_height: int, use_refined: bool = True) -> None:
    """The PoI layers of every novel view into its EXR, a mask picture each, and the kept fractions."""
    from ..io.exr import CELL_SIZE, add_layers, image_size, read_header, read_view_exr
    from .report_writer import write_mask_picture

    fractions = {}
    for e in result.novel_exports:
        exr = ws.exr_dir / f"{e['name']}.exr"
        # Invalid predictions (behind the camera) have an infinite error: store ACE's 1000 px cap.
        error = np.where(np.isinf(e["error"]), 1000.0, e["error"])
        coords = np.where(np.isfinite(e["coords"]), e["coords"], np.nan)
        mask = e["mask"]
        W, H = image_size(read_header(exr))
        if mask.shape != (H // CELL_SIZE, W // CELL_SIZE) and mask.shape != (H, W):
            # SCR worked at another size than the render: per-pixel layers, errors in the EXR's own pixels
            error = resize_nearest(error, W, H) * (H / float(work_height))
            mask, coords = resize_nearest(mask, W, H), resize_nearest(coords, W, H)
        add_layers(exr, stage="train", poi=mask, reproj_error=error, scene_coords=coords)
        view = read_view_exr(exr)
        poi = np.asarray(view.layer("POI"), np.float32)
        fractions[e["name"]] = float((poi >= 0.5).mean())
        write_mask_picture(ws.novel_dir / "masks" / f"{e['name']}.png",
                           linear_to_srgb(np.asarray(view.training_rgb(use_refined), np.float32)), poi)
    remove_orphans(ws.novel_dir / "masks", fractions, ".png")
    write_json_atomic(ws.novel_dir / "poi_summary.json", fractions)


def job(ctx: StageContext) -> dict:
    from ..core.atomic import torch_save_atomic
    from ..scr.head import head_state
    from ..scr.base_fork import BaseFork
    from ..scr.train import train_scr

    ws, cfg = ctx.ws, ctx.config
    capture = load_capture(ws)
    mapping = capture.views_of_kind("mapping")
    sc = scr_config(cfg, capture)
    # checkpoints every tenth of the run (at least 50 iterations apart), so a killed job resumes
    sc.setdefault("checkpoint_every", max(50, int(sc.get("iterations", DEFAULTS["scr"]["iterations"])) // 10))
    use_refined = bool(cfg["scr"].get("use_refined", True))
    warped_only = bool(cfg["scr"].get("warped_only", False))
    novel = novel_view_images(ws, use_refined, warped_only) if sc.get("mode", "poi") != "base" else []
    depths = registered_depths(capture, mapping) if float(sc.get("depth_weight") or 0) > 0 else None
    hooks = [BaseFork.from_spec(ctx.scr_fork)] if ctx.scr_fork else []  # hand base this run's state at the gate
    result = train_scr(sc, mapping, novel, workdir=ws.scr_dir, reporter=ctx.reporter, image_root=capture.image_dir,
                       depths=depths, hooks=hooks, prune=True)
    if result.status == "cancelled":
        return {"status": "cancelled"}
    torch_save_atomic(head_state(result.head), ws.scr_dir / "head.pt")
    if cfg["scr"].get("export_layers", True):
        _export_layers(ws, result, int(sc["buffer"].get("image_height", 480)), use_refined)
    return {"iterations": result.iterations, "poi_kept": result.poi_kept, "novel_total": result.novel_total,
            "poi_fraction": result.poi_fraction, "gate_opened_at": result.gate_opened_at,
            "seconds": result.seconds, "mode": sc.get("mode"),
            "precision": precision_name(sc.get("device", "cpu"), sc.get("autocast")),
            "final_loss": result.history[-1]["loss"] if result.history else None}


def run(ctx: StageContext) -> dict:
    r = run_in_job(ctx, "train")
    return {"outputs": ["scr/head.pt"], **r}


def dependencies(config: dict) -> tuple:
    """Mode 'base' trains on the mapping views alone: it does not read the rendered novel views."""
    return ("capture",) if (config.get("scr") or {}).get("mode") == "base" else ("capture", "render")


def check(ctx: StageContext, entry: dict) -> str | None:
    """The PoI layers the stage wrote into the novel views' EXRs are still there and whole: the
    render stage re-makes a damaged EXR without them (its render key, and so the render stage's
    results, unchanged). Read without the OpenEXR module (this runs in Blender's process too)."""
    import json

    from ..io.exr_header import read_string_attribute, structure_problem

    if (entry.get("summary") or {}).get("mode") == "base" or not ctx.config["scr"].get("export_layers", True):
        return None
    try:
        names = sorted(json.loads((ctx.ws.novel_dir / "poi_summary.json").read_text()))
    except (OSError, ValueError, TypeError):
        return None  # no layers written (or the file is gone: the render stage says so for its EXRs)
    for name in names:
        path = ctx.ws.exr_dir / f"{name}.exr"
        if not path.is_file():
            continue  # a view no longer sampled: the render stage removed it
        try:
            stages = json.loads(read_string_attribute(path, "poiLayerStages") or "{}")  # exr.ATTR_STAGES
        except (InputError, ValueError):
            stages = {}
        if "train" not in (stages.values() if isinstance(stages, dict) else ()):
            return f"novel/exr/{name}.exr has lost the PoI layers it added (the view was rendered again)"
        problem = structure_problem(path, stage="train")
        if problem is not None:
            return f"novel/exr/{name}.exr is damaged: {problem}"
    return None


STAGE = Stage("train", run, sections=("scr",), depends=("capture", "render"), depends_for=dependencies,
              description="train scene coordinate regression with the PoI filter", job=job, check=check)
