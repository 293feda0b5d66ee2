"""The pipeline's stages, in order. ``pipeline/run.py`` and the add-on call these same functions.

capture   -> capture/capture.json (+ COLMAP model, images)     in-process (the demo renders with bpy)
gaussians -> gaussians/model.ply (+ exposure.pt)               background job (torch)
sample    -> novel/views.json + novel/colmap/                  background job (torch: coverage renders)
render    -> novel/exr/<view>.exr (beauty, alpha, depth[, refined])   background job (torch)
train     -> scr/head.pt, PoI layers added to each EXR         background job (torch)
evaluate  -> eval/poses.csv, summary.json, errors.png      background job (torch)
report    -> report/report.md, scene.blend                     background job (report), in-process (bpy: .blend)

Torch work runs in a separate process through :mod:`pipeline.runner.job` (job kind ``stage``), never in
Blender's process; headless callers block on it and print its progress. A stage whose job was
interrupted resumes that job (and its checkpoints) when it runs again with the same settings.
"""
from __future__ import annotations

import csv
import json
import shutil
import sys
from pathlib import Path

import numpy as np

from ..core.camera import resize_nearest
from ..core.capture import Capture, View, read_capture_json, write_capture_json
from ..core.config import DEFAULTS
from ..core.errors import InputError, StageError
from ..runner.workspace import Stage, Workspace, fingerprint, run_stage, write_json_atomic

# ------------------------------------------------------------------------------------- helpers


def _log(msg: str) -> None:
    print(msg, flush=True)


def load_capture(ws: Workspace) -> Capture:
    path = ws.capture_dir / "capture.json"
    if not path.is_file():
        raise StageError(f"{path}: no capture yet; run the 'capture' stage first")
    return read_capture_json(path)


def load_novel_views(ws: Workspace) -> list[View]:
    path = ws.novel_dir / "views.json"
    if not path.is_file():
        raise StageError(f"{path}: no novel views yet; run the 'sample' stage first")
    return read_capture_json(path).views


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    x = np.clip(np.asarray(x, dtype=np.float32), 0.0, 1.0)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(np.asarray(x, dtype=np.float32), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


def colmap_image_names(capture: Capture, views) -> tuple[list[str], str | None]:
    """COLMAP image names (paths relative to one image folder, as COLMAP expects) and that folder."""
    import os

    paths = [capture.image_path(v) for v in views]
    if not views or any(p is None for p in paths):
        return [v.name for v in views], None
    absolute = [os.path.abspath(str(p)) for p in paths]
    root = os.path.commonpath([os.path.dirname(p) for p in absolute])
    return [os.path.relpath(p, root) for p in absolute], root


def _write_colmap(views, points, colors, out_dir: Path, capture: Capture | None = None) -> None:
    """COLMAP model of ``views`` for other tools (the same writer as the add-on's export); image
    names are relative to the images' common folder, recorded in ``poi_images.json`` beside it."""
    from dataclasses import replace

    from ..io import colmap as colmap_io

    names, root = colmap_image_names(capture, views) if capture is not None else ([v.name for v in views], None)
    renamed = [replace(v, name=n) for v, n in zip(views, names)]
    cap = Capture(views=renamed, points=np.asarray(points).reshape(-1, 3),
                  colors=np.asarray(colors, dtype=np.uint8).reshape(-1, 3),
                  point_ids=np.arange(1, len(points) + 1),
                  observation_counts=np.zeros(len(points), np.int32), point_errors=np.zeros(len(points)))
    if capture is not None:
        cap.world_from_colmap = capture.world_from_colmap
    colmap_io.write_model(cap, out_dir)
    write_json_atomic(Path(out_dir) / "poi_images.json",
                      {"image_dir": root, "names": {n: v.name for n, v in zip(names, views)},
                       "kinds": {n: v.kind for n, v in zip(names, views)}})


# ------------------------------------------------------------------------------------- capture

def _query_split(scene: dict) -> tuple[int, int]:
    """``(query_every, query_block)``: every ``query_every``-th run of ``query_block`` consecutive
    frames is held out as queries. ``query_block`` is optional (1: single frames, interleaved with
    mapping frames; larger: gaps in the mapping trajectory that novel views must bridge)."""
    every = int(scene["query_every"] or 0)
    block = scene.get("query_block", 1)
    if not isinstance(block, int) or isinstance(block, bool) or block < 1:
        raise InputError("config", f"scene.query_block must be a whole number >= 1, not {block!r}")
    return every, block


def stage_capture(ws: Workspace, cfg: dict) -> dict:
    """Bring the scene's capture into the workspace (capture.json + a COLMAP model)."""
    scene = cfg["scene"]
    source = scene["source"]
    if source == "demo":
        from ..blender.demo_room import SyntheticCaptureConfig, render_synthetic_capture

        d = cfg["demo"]
        sc = SyntheticCaptureConfig(n_mapping=int(d["n_mapping"]), n_query=int(d["n_query"]), width=int(d["width"]),
                                    height=int(d["height"]), samples=int(d["samples"]), seed=int(d["seed"]),
                                    sparse_points=int(d["sparse_points"]))
        capture = render_synthetic_capture(ws.capture_dir, sc)
    elif source == "colmap":
        from ..io import colmap as colmap_io

        if not scene["path"]:
            raise InputError("config", "scene.path: the COLMAP model folder is not set")
        capture, warnings = colmap_io.read_model(scene["path"], image_dir=scene["images"] or None)
        for w in warnings:
            _log(f"[capture] warning: {w}")
        every, block = _query_split(scene)
        if every > 1:  # hold out every n-th image (or run of images) as a query (its model pose is the reference)
            for i, v in enumerate(sorted(capture.views, key=lambda v: v.name)):
                if (i // block) % every == every - 1:
                    v.kind = "query"
        for v in capture.views:  # absolute image paths: the workspace does not copy the photos
            p = capture.image_path(v)
            v.image_path = str(p) if p is not None else None
    elif source == "7scenes":
        from ..io.datasets import load_7scenes

        if not scene["path"]:
            raise InputError("config", "scene.path: the 7-Scenes folder is not set")
        capture = load_7scenes(scene["path"])
        views = sorted(capture.views, key=lambda v: v.name)
        if int(scene["max_frames"] or 0) > 0:
            step = max(1, len(views) // int(scene["max_frames"]))
            views = views[::step][: int(scene["max_frames"])]
        every, block = _query_split(scene)
        for i, v in enumerate(views):
            v.kind = "query" if every > 1 and (i // block) % every == every // 2 else "mapping"
            p = capture.image_path(v)
            v.image_path = str(p) if p is not None else None
        keep = int(scene.get("max_mapping", 0) or 0)
        mapping_views = [v for v in views if v.kind == "mapping"]
        if 0 < keep < len(mapping_views):  # the sparse setting: a few mapping frames, evenly spread
            chosen = {mapping_views[int(round(i))].name for i in np.linspace(0, len(mapping_views) - 1, keep)}
            views = [v for v in views if v.kind == "query" or v.name in chosen]
        capture.views = views
        from ..io.datasets import points_from_7scenes_depth

        mapping_views = [v for v in views if v.kind == "mapping"]
        n = points_from_7scenes_depth(capture, mapping_views[::4] if len(mapping_views) > 40 else mapping_views,
                                      int(scene.get("depth_points", 20000)), seed=0)
        _log(f"[capture] {n} start points from the mapping frames' depth maps" if n else
             "[capture] no depth maps: the 3DGS model starts from random points")
    else:
        raise InputError("config", f"scene.source must be demo, colmap or 7scenes, not {source!r}")
    write_capture_json(ws.capture_dir / "capture.json", capture)
    try:
        _write_colmap(capture.views, capture.points, capture.colors, ws.colmap_dir, capture)
        colmap_written = True
    except ImportError:  # pycolmap missing: the workspace's own capture.json is enough downstream
        colmap_written = False
    return {"outputs": ["capture/capture.json"], "mapping": len(capture.views_of_kind("mapping")),
            "query": len(capture.views_of_kind("query")), "points": int(len(capture.points)),
            "colmap": colmap_written}


# ------------------------------------------------------------------------------------- job plumbing

def _job_python(cfg: dict) -> str | None:
    from ..runner.job import find_job_python

    return find_job_python(cfg.get("job", {}).get("python", "") or "")


def run_stage_in_job(ws: Workspace, cfg: dict, name: str) -> dict:
    """Run stage ``name``'s torch part as a background job and wait for it, printing progress.

    The job folder is ``jobs/<name>``. A job of the same settings that was cancelled or failed is
    resumed (it continues from its checkpoints); one with other settings is replaced.
    """
    from ..runner.job import JOB_FILE, follow_job, read_json, read_status, resume_job, start_job

    workdir = ws.root / "jobs" / name
    params = {"stage": name, "workspace": str(ws.root), "config": cfg}
    key = fingerprint(params)
    existing = read_json(workdir / JOB_FILE) if (workdir / JOB_FILE).exists() else None
    python = _job_python(cfg)
    status = read_status(workdir) if existing is not None else None
    # The stage runs because it is not current (or --force): a finished job is run again; one of
    # the same settings that was interrupted resumes; a running one is attached to.
    if status is not None and existing.get("params", {}).get("key") == key and status.state != "finished":
        if status.active:
            _log(f"[{name}] attaching to the running job (pid {status.pid})")
        else:
            _log(f"[{name}] resuming the {status.state} job from its checkpoint")
            resume_job(workdir, python)
    else:
        if workdir.exists():
            shutil.rmtree(workdir)
        start_job("stage", {**params, "key": key}, workdir, python)
    if _PARENT["reporter"] is None:
        status = follow_job(workdir)
    else:  # inside a 'pipeline' job: forward progress and cancel requests to the stage's job
        status = _follow_nested(workdir, name, _PARENT["reporter"])
    if status.state == "cancelled":
        raise StageError(f"[{name}] cancelled; run again to resume from the checkpoint ({workdir})")
    if status.state != "finished":
        raise StageError(f"[{name}] job failed: {status.error or 'see ' + str(workdir / 'log.txt')}")
    return dict(status.result or {})


_PARENT = {"reporter": None, "index": 0, "count": 1}


def _follow_nested(workdir: Path, name: str, parent) -> "JobStatus":  # noqa: F821
    from ..runner.job import request_cancel, wait_job

    state = {"cancelled": False}

    def on_event(event):
        if event.get("type", "progress") == "progress" and event.get("total"):
            frac = float(event.get("step", 0)) / float(event["total"])
            metrics = {k: v for k, v in event.items() if isinstance(v, (int, float))
                       and k not in ("time", "step", "total", "elapsed", "eta")}
            parent.progress(_PARENT["index"] * 1000 + int(1000 * frac), _PARENT["count"] * 1000, stage=name, **metrics)
        elif event.get("message"):
            parent.log(f"[{name}] {event['message']}")
        if parent.should_stop() and not state["cancelled"]:
            state["cancelled"] = True
            request_cancel(workdir)

    return wait_job(workdir, on_event=on_event)


def run_pipeline_job(params: dict, reporter) -> dict:
    """Job entry (kind ``pipeline``): run several stages of a workspace (the add-on's Run button).

    Progress is the stage index plus the running stage's own fraction; a cancel request is passed
    on to the running stage's job, which checkpoints.
    """
    names = [n for n in STAGE_NAMES if n in (params.get("stages") or STAGE_NAMES)]
    _PARENT["reporter"] = reporter
    _PARENT["count"] = len(names)
    ws = Workspace(params["workspace"])
    done = []
    try:
        for i, name in enumerate(names):
            _PARENT["index"] = i
            if reporter.should_stop():
                return {"status": "cancelled", "stages": done}
            reporter.progress(i * 1000, len(names) * 1000, stage=name)
            try:
                run_stage(ws, get_stage(name), params["config"], force=bool(params.get("force")), log=reporter.log)
            except StageError as exc:
                if reporter.should_stop():
                    return {"status": "cancelled", "stages": done}
                raise
            done.append(name)
    finally:
        _PARENT["reporter"] = None
    reporter.progress(len(names) * 1000, len(names) * 1000)
    summary = {}
    if (ws.eval_dir / "summary.json").is_file():
        summary = json.loads((ws.eval_dir / "summary.json").read_text())
    return {"stages": done, "workspace": str(ws.root), "evaluation": summary,
            "exr_dir": str(ws.exr_dir), "train": ws.stage_entry("train").get("summary", {})}


def run_stage_job(params: dict, reporter) -> dict:
    """Job entry (kind ``stage``): run one stage's torch part in this process."""
    ws = Workspace(params["workspace"])
    name = params["stage"]
    fn = _JOB_PARTS.get(name)
    if fn is None:
        raise StageError(f"no background part for stage {name!r}")
    result = dict(fn(ws, params["config"], reporter) or {})
    from ..runner.workspace import own_peak_rss_mb

    result["job_peak_rss_mb"] = own_peak_rss_mb()
    return result


# ------------------------------------------------------------------------------------- gaussians

def _gaussians_job(ws: Workspace, cfg: dict, reporter) -> dict:
    from ..gaussians.train import TrainConfig, evaluate_views, load_image, train_gaussians
    from ..gaussians.model import read_ply, write_ply

    g = cfg["gaussians"]
    ws.gaussians_dir.mkdir(parents=True, exist_ok=True)
    if g.get("ply"):
        model = read_ply(g["ply"])
        write_ply(ws.gaussians_ply, model)
        return {"imported": str(g["ply"]), "gaussians": int(model.num_gaussians)}
    capture = load_capture(ws)
    it = int(g["iterations"])
    # INRIA's schedule compressed to the run, but densifying no more often than every 50 steps
    # (a 300-step run would otherwise densify every step and grow 80x) and capped in count.
    tc = TrainConfig.for_iterations(it, sh_degree=int(g["sh_degree"]), backend=g["backend"], seed=int(g["seed"]),
                                    max_side=int(g["image_width"]), num_threads=2,
                                    checkpoint_every=max(100, it // 10), max_gaussians=int(g["max_gaussians"]),
                                    densify_every=max(50, round(100 * it / 30_000)),
                                    densify_from=max(50, round(500 * it / 30_000)),
                                    lambda_depth=float(g.get("depth_weight", 0.0)))
    # The checkpoint is keyed by the settings and the training views: a run with other settings
    # starts afresh instead of resuming someone else's model.
    key = fingerprint(g, sorted(v.name for v in capture.views_of_kind("mapping")))[:16]
    for old in ws.gaussians_dir.glob("checkpoint*.pt"):
        if old.name != f"checkpoint-{key}.pt":
            old.unlink()
    depths = None
    if tc.lambda_depth > 0:
        depths = registered_depths(capture, capture.views_of_kind("mapping")) or None
        reporter.log(f"depth supervision: {len(depths)} of {len(capture.views_of_kind('mapping'))} mapping views "
                     "have registered depth maps" if depths else
                     "gaussians.depth_weight is set but the capture has no registered depth maps (only the demo "
                     "room's exact depth qualifies; 7-Scenes depth is not registered to colour): trained without")
    model, exposure, stats = train_gaussians(capture, tc, progress=reporter.progress, should_stop=reporter.should_stop,
                                             log=reporter.log, checkpoint_path=ws.gaussians_dir / f"checkpoint-{key}.pt",
                                             depths=depths)
    if stats.get("status") == "cancelled":
        return {"status": "cancelled"}
    write_ply(ws.gaussians_ply, model)
    if exposure is not None:
        from ..gaussians.exposure import save_exposure_model

        save_exposure_model(exposure, ws.gaussians_dir / "exposure.pt")
    result = {"gaussians": int(model.num_gaussians), "seconds": stats.get("seconds")}
    queries = capture.views_of_kind("query")
    if queries:  # held-out quality: the queries were never trained on
        images = [load_image(capture.image_path(v)) for v in queries]
        result["heldout"] = evaluate_views(model, None, queries, images, tc)
    return result


def registered_depths(capture: Capture, views) -> dict:
    """Depth maps registered to the images, by view name: the demo room's exact depth
    (:func:`synthetic_scene.depth_path`, metric camera z). Other captures have none."""
    from ..blender.demo_room import depth_path

    out = {}
    for v in views:
        path = depth_path(capture.image_dir, v.name)
        if path.is_file():
            try:
                out[v.name] = np.load(path)
            except (OSError, ValueError) as exc:
                raise InputError(path, f"not a readable depth map ({exc})") from None
    return out


def stage_gaussians(ws: Workspace, cfg: dict) -> dict:
    r = run_stage_in_job(ws, cfg, "gaussians")
    return {"outputs": ["gaussians/model.ply"], **r}


# ------------------------------------------------------------------------------------- sample

def _sampling_settings(cfg: dict):
    from ..views.sampling import SamplingSettings

    n = cfg["novel"]
    return SamplingSettings(strategy=n["strategy"], count=int(n["count"]), seed=int(n["seed"]),
                            max_translation=float(n["max_translation"]), max_rotation_deg=float(n["max_rotation_deg"]),
                            min_coverage=float(n["min_opacity"]))


def novel_anchors(capture: Capture, cfg: dict) -> list[View]:
    """The poses novel views are sampled around (``novel.anchors``, see config.py)."""
    which = str(cfg["novel"].get("anchors", "mapping") or "mapping")
    if which in ("mapping", "query"):
        views = capture.views_of_kind(which)
        if not views:
            raise InputError(capture.source or "capture", f"novel.anchors = {which!r} but the capture has no {which} views")
        return views
    path = Path(which).expanduser()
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


def _sample_job(ws: Workspace, cfg: dict, reporter) -> dict:
    from ..gaussians.model import read_ply
    from ..views.sampling import sample_novel_views

    capture = load_capture(ws)
    model = read_ply(ws.gaussians_ply) if ws.gaussians_ply.is_file() else None
    reporter.progress(0, 1)
    views = sample_novel_views(capture, _sampling_settings(cfg), anchors=novel_anchors(capture, cfg), model=model,
                               progress=False)
    novel = Capture(views=views, source=str(ws.novel_dir / "views.json"))
    write_capture_json(ws.novel_dir / "views.json", novel)
    try:
        _write_colmap(views, np.zeros((0, 3)), np.zeros((0, 3)), ws.novel_colmap_dir, capture)
    except ImportError:
        pass
    reporter.progress(1, 1, novel=len(views))
    return {"novel": len(views)}


def stage_sample(ws: Workspace, cfg: dict) -> dict:
    r = run_stage_in_job(ws, cfg, "sample")
    return {"outputs": ["novel/views.json"], **r}


# ------------------------------------------------------------------------------------- render

def _render_job(ws: Workspace, cfg: dict, reporter) -> dict:
    import torch

    from ..io.exr import write_view_exr
    from ..gaussians.render import render
    from ..gaussians.model import read_ply

    torch.set_num_threads(2)
    capture = load_capture(ws)
    views = load_novel_views(ws)
    model = read_ply(ws.gaussians_ply)
    refiner_name = cfg["render"]["refiner"]
    refiner = None
    if refiner_name and refiner_name != "none":
        from ..views.refine import get_refiner

        opts = dict(cfg["render"].get("refiner_options") or {})
        if cfg["render"]["refiner_model"]:
            opts["model"] = cfg["render"]["refiner_model"]
        refiner = get_refiner(refiner_name, **opts)
    ws.exr_dir.mkdir(parents=True, exist_ok=True)
    mapping = capture.views_of_kind("mapping")
    for i, v in enumerate(views):
        out = ws.exr_dir / f"{v.name}.exr"
        if out.is_file():  # resume: views already written stay
            reporter.progress(i + 1, len(views))
            continue
        if reporter.should_stop():
            return {"status": "cancelled"}
        with torch.no_grad():
            r = render(model, v.camera, v.R, v.t, backend=cfg["render"]["backend"])
        rgb = r["rgb"].clamp(0, 1).cpu().numpy().astype(np.float32)
        alpha = r["alpha"].cpu().numpy().astype(np.float32)
        depth = r["depth"].cpu().numpy().astype(np.float32)
        refined = None
        if refiner is not None:
            from ..views.refine import nearest_reference_view
            from ..gaussians.train import load_image

            ref = None
            if refiner.uses_references and mapping:
                mv = mapping[nearest_reference_view(v, mapping)]
                ref = [load_image(capture.image_path(mv), (v.camera.width, v.camera.height))]
            refined = srgb_to_linear(refiner.refine([rgb], ref)[0])
        write_view_exr(out, rgb=srgb_to_linear(rgb), alpha=alpha, depth=depth, refined=refined,
                       camera=v.camera, R=v.R, t=v.t, stage="render")
        reporter.progress(i + 1, len(views), coverage=float(alpha.mean()))
    return {"views": len(views), "refiner": refiner_name}


def stage_render(ws: Workspace, cfg: dict) -> dict:
    r = run_stage_in_job(ws, cfg, "render")
    return {"outputs": ["novel/exr"], **r}


# ------------------------------------------------------------------------------------- train SCR

# scr-section keys the stage reads itself: export_layers (write the PoI layers into the EXRs) and
# use_refined (train on the Refined layer when an EXR has one; False: on the raw Gaussian render,
# the ablation's 3dgs+poi).
PIPELINE_ONLY_SCR_KEYS = ("export_layers", "use_refined")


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


def novel_view_images(ws: Workspace, use_refined: bool = True):
    """Novel views as SCR inputs: the refined render when present (and ``use_refined``), else the
    Gaussian render (sRGB)."""
    from ..io.exr import read_view_exr
    from ..scr.buffer import ViewImage

    out = []
    for v in load_novel_views(ws):
        path = ws.exr_dir / f"{v.name}.exr"
        if not path.is_file():
            raise StageError(f"{path}: missing; run the 'render' stage first")
        exr = read_view_exr(path)
        layers = exr.layers
        beauty = layers["Beauty"]
        rgb = layers.get("Refined") if use_refined else None
        if rgb is None:
            rgb = beauty[..., :3]
        alpha = beauty[..., 3] if beauty.shape[2] == 4 else None
        img = (linear_to_srgb(np.asarray(rgb, np.float32)) * 255.0 + 0.5).astype(np.uint8)
        out.append(ViewImage(v, img, None if alpha is None else np.asarray(alpha, np.float32)))
    return out


def _train_job(ws: Workspace, cfg: dict, reporter) -> dict:
    import torch

    from ..io.exr import add_layers
    from ..scr.head import head_state
    from ..scr.train import train_scr

    capture = load_capture(ws)
    mapping = capture.views_of_kind("mapping")
    sc = scr_config(cfg, capture)
    # checkpoints every tenth of the run (at least 50 iterations apart), so a killed job resumes
    sc.setdefault("checkpoint_every", max(50, int(sc.get("iterations", DEFAULTS["scr"]["iterations"])) // 10))
    use_refined = bool(cfg["scr"].get("use_refined", True))
    novel = novel_view_images(ws, use_refined) if sc.get("mode", "poi") != "base" else []
    result = train_scr(sc, mapping, novel, workdir=ws.scr_dir, reporter=reporter, image_root=capture.image_dir)
    if result.status == "cancelled":
        return {"status": "cancelled"}
    ws.scr_dir.mkdir(parents=True, exist_ok=True)
    tmp = ws.scr_dir / ".head.pt.tmp"
    torch.save(head_state(result.head), tmp)
    tmp.replace(ws.scr_dir / "head.pt")
    if cfg["scr"].get("export_layers", True):
        from ..io.exr import CELL_SIZE, image_size, read_header, read_view_exr
        from ..runner.report import write_mask_picture

        fractions = {}
        work_height = int(sc["buffer"].get("image_height", 480))
        for e in result.novel_exports:
            exr = ws.exr_dir / f"{e['name']}.exr"
            # Invalid predictions (behind the camera) have an infinite error: store ACE's 1000 px cap.
            error = np.where(np.isinf(e["error"]), 1000.0, e["error"])
            coords = np.where(np.isfinite(e["coords"]), e["coords"], np.nan)
            mask = e["mask"]
            W, H = image_size(read_header(exr))
            if mask.shape != (H // CELL_SIZE, W // CELL_SIZE) and mask.shape != (H, W):
                # SCR worked at another size than the render: per-pixel layers, errors in the
                # EXR's own pixels
                error = resize_nearest(error, W, H) * (H / float(work_height))
                mask, coords = resize_nearest(mask, W, H), resize_nearest(coords, W, H)
            add_layers(exr, stage="train", poi=mask, reproj_error=error, scene_coords=coords)
            layers = read_view_exr(exr).layers
            beauty = layers["Beauty"][..., :3]
            poi = np.asarray(layers["POI"], np.float32)
            fractions[e["name"]] = float((poi >= 0.5).mean())
            write_mask_picture(ws.novel_dir / "masks" / f"{e['name']}.png", linear_to_srgb(beauty), poi)
        write_json_atomic(ws.novel_dir / "poi_summary.json", fractions)
    return {"iterations": result.iterations, "poi_kept": result.poi_kept, "novel_total": result.novel_total,
            "poi_fraction": result.poi_fraction, "gate_opened_at": result.gate_opened_at,
            "seconds": result.seconds, "mode": sc.get("mode"),
            "final_loss": result.history[-1]["loss"] if result.history else None}


def stage_train(ws: Workspace, cfg: dict) -> dict:
    r = run_stage_in_job(ws, cfg, "train")
    return {"outputs": ["scr/head.pt"], **r}


# ------------------------------------------------------------------------------------- evaluate

def _evaluate_job(ws: Workspace, cfg: dict, reporter) -> dict:
    """Localise every query view with the trained head; metrics, per-frame CSV and plots."""
    import torch

    from ..scr.encoder import load_encoder
    from ..scr.evaluate import evaluate
    from ..scr.localize import localize
    from ..scr.head import head_from_state
    from ..scr.train import SCRConfig

    capture = load_capture(ws)
    queries = capture.views_of_kind("query")
    if not queries:
        raise StageError(f"{ws.capture_dir / 'capture.json'}: no query views to evaluate")
    head_path = ws.scr_dir / "head.pt"
    if not head_path.is_file():
        raise StageError(f"{head_path}: no trained head; run the 'train' stage first")
    sc = SCRConfig.from_dict(scr_config(cfg, capture))
    torch.set_num_threads(max(1, sc.threads))
    head = head_from_state(torch.load(head_path, map_location="cpu", weights_only=False)).float().eval()
    encoder = load_encoder(sc.encoder, sc.encoder_weights)
    estimates = []
    for i, q in enumerate(queries):
        if reporter.should_stop():
            return {"status": "cancelled"}
        estimates += localize(head, encoder, [q], image_root=capture.image_dir, image_height=sc.buffer.image_height,
                              solver=cfg["evaluate"]["ransac"], autocast=sc.autocast)
        reporter.progress(i + 1, len(queries), inliers=estimates[-1].inliers)
    return evaluate(estimates, {v.name: v for v in queries}, out_dir=ws.eval_dir,
                    title=f"{cfg['scene']['source']} ({sc.mode})")


def stage_evaluate(ws: Workspace, cfg: dict) -> dict:
    r = run_stage_in_job(ws, cfg, "evaluate")
    return {"outputs": ["eval/summary.json"], **r}


# ------------------------------------------------------------------------------------- report

def _report_job(ws: Workspace, cfg: dict, reporter) -> dict:
    from ..runner.report import write_report

    reporter.progress(0, 1)
    path = write_report(ws, cfg)
    reporter.progress(1, 1)
    return {"report": str(path)}


def stage_report(ws: Workspace, cfg: dict) -> dict:
    """Write report/report.md and the scene's .blend (capture, novel cameras, Gaussian object).

    The report reads the EXRs with the OpenEXR module, which must not load into a Blender binary
    (it clashes with Blender's own OpenEXR library): it is written by the job's Python; only the
    .blend is built in this process."""
    path = Path(run_stage_in_job(ws, cfg, "report")["report"])
    blend = None
    try:
        import bpy  # noqa: F401
    except ImportError as exc:  # no bpy in this Python
        _log(f"[report] no .blend written ({exc})")
    else:
        from ..blender.workspace import save_workspace_blend

        blend = save_workspace_blend(ws, cfg["scene"]["source"])
    outputs = [str(path.relative_to(ws.root))]
    if blend is not None:
        outputs.append(str(Path(blend).relative_to(ws.root)))
    return {"outputs": outputs, "report": str(path), "blend": str(blend) if blend else None}


# ------------------------------------------------------------------------------------- registry

_JOB_PARTS = {
    "gaussians": _gaussians_job,
    "sample": _sample_job,
    "render": _render_job,
    "train": _train_job,
    "evaluate": _evaluate_job,
    "report": _report_job,
}

STAGES = [
    Stage("capture", stage_capture, sections=("scene", "demo", "capture"), description="bring the capture in"),
    Stage("gaussians", stage_gaussians, sections=("gaussians",), depends=("capture",),
          description="train (or import) the Gaussian model"),
    Stage("sample", stage_sample, sections=("novel",), depends=("capture", "gaussians"),
          description="sample novel cameras"),
    Stage("render", stage_render, sections=("render",), depends=("sample", "gaussians"),
          description="render novel views into layered EXRs"),
    Stage("train", stage_train, sections=("scr",), depends=("capture", "render"),
          description="train scene coordinate regression with the PoI filter"),
    Stage("evaluate", stage_evaluate, sections=("evaluate",), depends=("train",),
          description="localise the query images"),
    Stage("report", stage_report, sections=(), depends=("evaluate",), description="write the report and .blend"),
]
STAGE_NAMES = [s.name for s in STAGES]


def get_stage(name: str) -> Stage:
    for s in STAGES:
        if s.name == name:
            return s
    raise StageError(f"unknown stage {name!r}; stages: {', '.join(STAGE_NAMES)}")


def run_pipeline(workspace, cfg: dict, stages=None, *, force: bool = False, log=_log) -> list:
    """Run ``stages`` (default: all, in order) in ``workspace``; finished stages are skipped."""
    ws = Workspace(workspace)
    write_json_atomic(ws.root / "config.json", cfg)
    names = list(stages) if stages else STAGE_NAMES
    outcomes = []
    for name in STAGE_NAMES:
        if name in names:
            outcomes.append(run_stage(ws, get_stage(name), cfg, force=force, log=log))
    return outcomes
