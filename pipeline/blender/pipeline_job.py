"""Blender adapter for the add-on's Run button: the scene becomes a workspace, the pipeline's stages
run as one background job, and the results come back onto the novel cameras.

One code path: the job runs :func:`pipeline.stages.run_pipeline_job`, the same stage functions as
``pipeline/run.py``. What the artist made in the scene (imported capture, novel cameras placed,
moved or sampled, an imported Gaussian model) replaces the ``capture`` and ``sample`` stages.
"""
from __future__ import annotations

import os
from pathlib import Path

from ..core.capture import write_capture_json
from ..core.errors import InputError
from ..stages.base import record_scene_stage
from ..workspace.workspace import Workspace, refuse_if_busy

IMAGE_DIR_PROP = "poi_image_dir"
QUERY_KIND_PROP = "poi_view_kind"
RUN_STAGES = ("gaussians", "render", "train", "evaluate")


def export_scene_to_workspace(scene, workspace, *, image_dir: str = "") -> dict:
    """Write the scene's capture and novel cameras into ``workspace`` as finished stages.

    Mapping cameras are the imported COLMAP cameras (``poi_view_kind = "query"`` makes one a
    query); novel cameras are those of the novel set. Images are looked up in ``image_dir`` (or
    the scene's ``poi_image_dir``). Nothing is written when the scene has no mapping camera or no
    image folder.
    """
    from .capture import capture_from_scene
    from .novel_views import mapping_camera_objects, novel_capture

    ws = Workspace(workspace)
    refuse_if_busy(ws.root)  # never rewrite the capture under a run of this workspace
    image_dir = image_dir or str(scene.get(IMAGE_DIR_PROP, ""))
    cameras = mapping_camera_objects(scene)
    if not cameras:
        raise InputError(f"scene {scene.name!r}", "has no capture cameras: import a COLMAP model first")
    if not image_dir or not os.path.isdir(image_dir):
        raise InputError(image_dir or f"scene {scene.name!r}", "image folder not found: set the capture's image folder")
    capture, warnings = capture_from_scene(scene, cameras=cameras)
    kinds = {str(o.get("colmap_image_name", o.name)): str(o.get(QUERY_KIND_PROP, "mapping")) for o in cameras}
    for v in capture.views:
        v.kind = "query" if kinds.get(v.name) == "query" else "mapping"
        v.image_path = str(Path(image_dir) / v.name)
    missing = [v.image_path for v in capture.views if not os.path.isfile(v.image_path)]
    if missing:
        raise InputError(missing[0], f"image not found ({len(missing)} of {len(capture.views)} missing)")
    write_capture_json(ws.capture_dir / "capture.json", capture)
    record_scene_stage(ws, "capture", ["capture/capture.json"],
                       {"mapping": len(capture.views_of_kind("mapping")), "query": len(capture.views_of_kind("query")),
                        "from": f"scene {scene.name!r}"})
    novel = novel_capture(scene)
    novel.views = [v for v in novel.views]
    novel.points = novel.points[:0]
    write_capture_json(ws.novel_dir / "views.json", novel)
    record_scene_stage(ws, "sample", ["novel/views.json"], {"novel": len(novel.views), "from": "scene"})
    return {"mapping": len(capture.views_of_kind("mapping")), "query": len(capture.views_of_kind("query")),
            "novel": len(novel.views), "warnings": warnings}


def gaussian_source(scene) -> str:
    """The .ply of the scene's Gaussian object, when there is one (imported with its path)."""
    for obj in scene.objects:
        path = obj.get("poi_source_ply") or obj.get("poi_gaussians_path")
        if path and os.path.isfile(str(path)):
            return str(path)
    return ""


def pipeline_config(scene, overrides: dict | None = None) -> dict:
    from ..core.config import build_config

    cfg = build_config(extra=overrides or {})
    ply = gaussian_source(scene)
    if ply:
        cfg["gaussians"]["ply"] = ply
    return cfg


def start_pipeline_job(scene, slot, workspace, cfg: dict, *, stages=RUN_STAGES, python_preference: str = "",
                       block=None):
    """Launch the stages as one background job tracked in ``slot`` (see :mod:`pipeline.blender.jobs`)."""
    import time

    from ..stages.base import run_request
    from .jobs import start_scene_job

    ws = Workspace(workspace)
    # The job takes the workspace's lock; refused here already when another run holds it (unless it
    # runs the same, which the job then attaches to).
    refuse_if_busy(ws.root, run_request(stages, cfg))
    workdir = ws.root / "jobs" / f"pipeline-{time.strftime('%Y%m%d-%H%M%S')}"
    return start_scene_job(scene, slot, "pipeline", {"workspace": str(ws.root), "config": cfg, "stages": list(stages)},
                           workdir, python_preference, block=block)


def load_pipeline_results(scene, slot, status) -> str:
    """Result loader: put each novel view's EXR path, PoI fraction and mask picture on its camera."""
    from .novel_views import novel_camera_objects

    result = status.result or {}
    exr_dir = Path(result.get("exr_dir", ""))
    if not exr_dir.is_dir():
        return "no novel-view EXRs"
    import json

    try:
        fractions = json.loads((exr_dir.parent / "poi_summary.json").read_text())
    except (OSError, ValueError):
        fractions = {}
    loaded = 0
    for obj in novel_camera_objects(scene):
        exr = exr_dir / f"{obj.name}.exr"
        if not exr.is_file():
            continue
        obj["poi_exr_path"] = str(exr)
        png = exr_dir.parent / "masks" / f"{obj.name}.png"
        if png.is_file():
            import bpy

            img = bpy.data.images.load(str(png), check_existing=True)
            img.reload()
            cam = obj.data
            bg = cam.background_images[0] if len(cam.background_images) else cam.background_images.new()
            bg.image = img
            cam.show_background_images = True
        if obj.name in fractions:
            obj["poi_fraction"] = float(fractions[obj.name])
        loaded += 1
    ev = result.get("evaluation") or {}
    text = f"PoI results on {loaded} novel cameras"
    if ev:
        text += f"; median {ev.get('median_translation_cm', float('nan')):.1f} cm / {ev.get('median_rotation_deg', float('nan')):.2f} deg"
    return text


def register() -> None:
    from .jobs import register_result_loader

    register_result_loader("pipeline", load_pipeline_results)
