"""Blender adapter: the workspace's ``scene.blend`` (capture cameras and points, novel cameras with
their EXR paths, the Gaussian object; for the demo also the room itself), so an artist can open
what a batch job did."""
from __future__ import annotations

from pathlib import Path

from ..runner.workspace import Workspace


def build_workspace_scene(ws: Workspace, source: str = ""):
    """Fill the current Blender file with the workspace's results; returns the scene."""
    import json

    import bpy

    from .capture import import_colmap_model
    from .pipeline_job import IMAGE_DIR_PROP
    from ..core.capture import read_capture_json

    if source == "demo":
        from .demo_room import open_room

        scene = open_room()
    else:
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scene = bpy.context.scene
    if ws.colmap_dir.is_dir():
        info = json.loads((ws.colmap_dir / "poi_images.json").read_text())
        result = import_colmap_model(ws.colmap_dir, scene, image_dir=info.get("image_dir"), collection_name="PoI Capture")
        for obj in result.cameras:
            obj["poi_view_kind"] = info["kinds"].get(obj.get("colmap_image_name", ""), "mapping")
        if info.get("image_dir"):
            scene[IMAGE_DIR_PROP] = info["image_dir"]
    novel_json = ws.novel_dir / "views.json"
    if novel_json.is_file():
        from .novel_views import add_novel_views

        views = read_capture_json(novel_json).views
        for obj, v in zip(add_novel_views(scene, views), views):
            exr = ws.exr_dir / f"{v.name}.exr"
            if exr.is_file():
                obj["poi_exr_path"] = str(exr)
    if ws.gaussians_ply.is_file():
        from .gaussians import import_gaussians

        import_gaussians(ws.gaussians_ply, name="PoI Gaussians")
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
