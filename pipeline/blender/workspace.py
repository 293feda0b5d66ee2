"""Blender adapter: the workspace's ``scene.blend`` (capture cameras and points, novel cameras with
their EXR paths, the Gaussian object; for the demo also the room itself), so an artist can open
what a batch job did."""
from __future__ import annotations

from pathlib import Path

from ..workspace.workspace import Workspace


RESULTS_PROP = "poi_results"  # scene property: JSON of the workspace's localisation results
WORKSPACE_PROP = "poi_workspace"  # scene property: the workspace folder last loaded


def read_results(ws: Workspace) -> dict:
    """The localisation results of a workspace (bpy- and numpy-free): ``summary`` (eval/summary.json),
    ``rows`` (eval/poses.csv: name, translation_cm, rotation_deg, inliers), ``mode`` (scr.mode)."""
    import csv
    import json

    out = {"summary": {}, "rows": [], "mode": ""}
    try:
        out["summary"] = json.loads((ws.eval_dir / "summary.json").read_text())
    except (OSError, ValueError):
        pass
    try:
        with open(ws.eval_dir / "poses.csv", newline="") as f:
            for r in csv.DictReader(f):
                out["rows"].append({"name": r["name"], "translation_cm": float(r["translation_cm"]),
                                    "rotation_deg": float(r["rotation_deg"]), "inliers": int(float(r["inliers"]))})
    except (OSError, ValueError, KeyError):
        pass
    try:
        out["mode"] = json.loads((ws.root / "config.json").read_text())["scr"]["mode"]
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return out


def load_workspace(ws, scene=None) -> dict:
    """Load a run.py workspace into ``scene`` (default: the context scene), in any supported Blender:
    the capture cameras and points (collection "PoI Capture"), the novel cameras with their EXRs
    (``poi_exr_path``) and PoI fractions, the Gaussian object and the localisation results (JSON in
    ``scene["poi_results"]``; each query camera gets ``poi_error_cm`` / ``poi_error_deg``).
    The workspace's novel set replaces the scene's. Returns counts, warnings and the results."""
    import json

    import bpy

    from ..core.capture import read_capture_json
    from ..core.errors import InputError
    from .capture import import_colmap_model
    from .pipeline_job import IMAGE_DIR_PROP, QUERY_KIND_PROP

    ws = ws if isinstance(ws, Workspace) else Workspace(ws)
    scene = scene or bpy.context.scene
    if not (ws.colmap_dir.is_dir() or (ws.novel_dir / "views.json").is_file() or ws.gaussians_ply.is_file()):
        raise InputError(ws.root, "is not a PoI workspace (no capture/colmap, novel/views.json or gaussians)")
    summary = {"cameras": 0, "novel": 0, "exrs": 0, "gaussians": "", "warnings": []}
    cameras = []
    if ws.colmap_dir.is_dir():
        try:
            info = json.loads((ws.colmap_dir / "poi_images.json").read_text())
        except (OSError, ValueError):
            info = {}
        image_dir = info.get("image_dir") or None
        if image_dir and not Path(image_dir).is_dir():
            summary["warnings"].append(f"photo folder {image_dir} not found: cameras without backgrounds")
            image_dir = None
        result = import_colmap_model(ws.colmap_dir, scene, image_dir=image_dir, collection_name="PoI Capture",
                                     background_images=image_dir is not None)
        summary["warnings"] += result.warnings
        cameras = result.cameras
        for obj in cameras:
            obj[QUERY_KIND_PROP] = info.get("kinds", {}).get(obj.get("colmap_image_name", ""), "mapping")
        if image_dir:
            scene[IMAGE_DIR_PROP] = str(image_dir)
        summary["cameras"] = len(cameras)
    novel_json = ws.novel_dir / "views.json"
    if novel_json.is_file():
        from .novel_views import add_novel_views, clear_novel_cameras

        try:
            fractions = json.loads((ws.novel_dir / "poi_summary.json").read_text())
        except (OSError, ValueError):
            fractions = {}
        clear_novel_cameras(scene)
        views = read_capture_json(novel_json).views
        for obj, v in zip(add_novel_views(scene, views), views):
            exr = ws.exr_dir / f"{v.name}.exr"
            if exr.is_file():
                obj["poi_exr_path"] = str(exr)
                summary["exrs"] += 1
            if v.name in fractions:
                obj["poi_fraction"] = float(fractions[v.name])
            mask = ws.novel_dir / "masks" / f"{v.name}.png"
            if mask.is_file():  # the PoI mask picture of the train stage, as the Train button shows it
                bg = obj.data.background_images.new()
                bg.image = bpy.data.images.load(str(mask), check_existing=True)
                obj.data.show_background_images = True
        summary["novel"] = len(views)
    if ws.gaussians_ply.is_file():
        from .gaussians import import_gaussians

        summary["gaussians"] = import_gaussians(ws.gaussians_ply, name="PoI Gaussians").name
    results = read_results(ws)
    by_name = {r["name"]: r for r in results["rows"]}
    for obj in cameras:
        r = by_name.get(str(obj.get("colmap_image_name", "")))
        if r is not None:
            obj["poi_error_cm"], obj["poi_error_deg"] = r["translation_cm"], r["rotation_deg"]
    scene[RESULTS_PROP] = json.dumps(results)
    scene[WORKSPACE_PROP] = str(ws.root)
    if scene.camera is None and cameras:
        scene.camera = cameras[0]
    summary["results"] = results
    return summary


def build_workspace_scene(ws: Workspace, source: str = ""):
    """Fill a new, empty Blender file with the workspace's results (for the demo also the room);
    returns the scene."""
    import bpy

    if source == "demo":
        from .demo_room import open_room

        scene = open_room()
    else:
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scene = bpy.context.scene
    load_workspace(ws, scene)
    return scene


def save_workspace_blend(ws: Workspace, source: str | None = None) -> Path:
    import json

    import bpy

    if source is None:
        try:
            source = json.loads((ws.root / "config.json").read_text())["scene"]["source"]
        except (OSError, KeyError, ValueError):
            source = ""
    build_workspace_scene(ws, source)
    bpy.ops.wm.save_as_mainfile(filepath=str(ws.blend_path), compress=True)  # Blender writes via a temp file
    return ws.blend_path
