"""Stage ``capture``: bring the scene's capture into the workspace.

Writes ``capture/capture.json`` (cameras, poses, kinds, image paths, sparse points) and a COLMAP
model of it in ``capture/colmap/``. Sources (``scene.source``): ``demo`` renders the embedded demo
room with Blender (in this process: it needs bpy; the renderer is the Blender adapter the entry
points install, :mod:`pipeline.stages.adapters`), ``colmap`` reads a COLMAP model folder (and its
photos), ``7scenes`` a 7-Scenes style folder. Runs in process.
"""
from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..core.atomic import write_json_atomic
from ..core.capture import Capture, write_capture_json
from ..core.demo_capture import DEMO_ROOM_BLEND, SyntheticCaptureConfig
from ..core.errors import InputError, StageError
from .adapters import ADAPTERS
from .base import Stage, StageContext


def query_split(scene: dict) -> tuple[int, int]:
    """``(query_every, query_block)``: every ``query_every``-th run of ``query_block`` consecutive
    frames is held out as queries. ``query_block`` is optional (1: single frames, interleaved with
    mapping frames; larger: gaps in the mapping trajectory that novel views must bridge)."""
    every = int(scene.get("query_every") or 0)
    block = scene.get("query_block", 1)
    if not isinstance(block, int) or isinstance(block, bool) or block < 1:
        raise InputError("config", f"scene.query_block must be a whole number >= 1, not {block!r}")
    return every, block


def colmap_image_names(capture: Capture, views) -> tuple[list[str], str | None]:
    """COLMAP image names (paths relative to one image folder, as COLMAP expects) and that folder."""
    paths = [capture.image_path(v) for v in views]
    if not views or any(p is None for p in paths):
        return [v.name for v in views], None
    absolute = [os.path.abspath(str(p)) for p in paths]
    root = os.path.commonpath([os.path.dirname(p) for p in absolute])
    return [os.path.relpath(p, root) for p in absolute], root


def write_colmap(views, points, colors, out_dir: Path, capture: Capture | None = None) -> None:
    """COLMAP model of ``views`` for other tools (the same writer as the add-on's export); image
    names are relative to the images' common folder, recorded in ``poi_images.json`` beside it."""
    from ..io import colmap

    names, root = colmap_image_names(capture, views) if capture is not None else ([v.name for v in views], None)
    renamed = [replace(v, name=n) for v, n in zip(views, names)]
    cap = Capture(views=renamed, points=np.asarray(points).reshape(-1, 3),
                  colors=np.asarray(colors, dtype=np.uint8).reshape(-1, 3),
                  point_ids=np.arange(1, len(points) + 1),
                  observation_counts=np.zeros(len(points), np.int32), point_errors=np.zeros(len(points)))
    if capture is not None:
        cap.world_from_colmap = capture.world_from_colmap
    colmap.write_model(cap, out_dir)
    write_json_atomic(Path(out_dir) / "poi_images.json",
                      {"image_dir": root, "names": {n: v.name for n, v in zip(names, views)},
                       "kinds": {n: v.kind for n, v in zip(names, views)}})


def demo_capture_config(d: dict):
    """The demo room's ``SyntheticCaptureConfig`` from the config's ``[demo]`` section (the schema's
    keys and defaults)."""
    return SyntheticCaptureConfig.from_config(d)


def _from_demo(ctx: StageContext) -> Capture:
    if ADAPTERS.demo_render is None:
        raise StageError("[capture] scene.source 'demo' renders the demo room with Blender, and this process "
                         "has no Blender adapters installed (pipeline.blender.adapters.install(); the command "
                         "line, the job process and the Ray task install them)")
    return ADAPTERS.demo_render(ctx.ws.capture_dir, demo_capture_config(ctx.section("demo")))


def _from_colmap(ctx: StageContext) -> Capture:
    from ..io import colmap
    from ..io.datasets import check_view_images

    scene = ctx.section("scene")
    if not scene.get("path"):
        raise InputError("config", "scene.path: the COLMAP model folder is not set")
    images = scene.get("images") or None
    if images is not None and not Path(images).expanduser().is_dir():
        raise InputError(Path(images).expanduser(), "image folder not found (scene.images)")
    capture, warnings = colmap.read_model(scene["path"], image_dir=images)
    for w in warnings:
        ctx.log(f"[capture] warning: {w}")
    every, block = query_split(scene)
    if every > 1:  # hold out every n-th image (or run of images) as a query (its model pose is the reference)
        for i, v in enumerate(sorted(capture.views, key=lambda v: v.name)):
            if (i // block) % every == every - 1:
                v.kind = "query"
    for v in capture.views:  # absolute image paths: the workspace does not copy the photos
        p = capture.image_path(v)
        v.image_path = os.path.abspath(p) if p is not None else None
    check_view_images(capture, capture.views)  # missing, cut short, or of another size: named before any work
    return capture


def _from_7scenes(ctx: StageContext) -> Capture:
    from ..io.datasets import check_view_images, load_7scenes, points_from_7scenes_depth

    scene = ctx.section("scene")
    if not scene.get("path"):
        raise InputError("config", "scene.path: the 7-Scenes folder is not set")
    capture = load_7scenes(scene["path"])
    views = sorted(capture.views, key=lambda v: v.name)
    if int(scene.get("max_frames") or 0) > 0:
        step = max(1, len(views) // int(scene["max_frames"]))
        views = views[::step][: int(scene["max_frames"])]
    every, block = query_split(scene)
    for i, v in enumerate(views):
        v.kind = "query" if every > 1 and (i // block) % every == every // 2 else "mapping"
        p = capture.image_path(v)
        v.image_path = os.path.abspath(p) if p is not None else None
    keep = int(scene.get("max_mapping", 0) or 0)
    mapping_views = [v for v in views if v.kind == "mapping"]
    if 0 < keep < len(mapping_views):  # the sparse setting: a few mapping frames, evenly spread
        chosen = {mapping_views[int(round(i))].name for i in np.linspace(0, len(mapping_views) - 1, keep)}
        views = [v for v in views if v.kind == "query" or v.name in chosen]
    capture.views = views
    check_view_images(capture, views, depth_maps=True)
    mapping_views = [v for v in views if v.kind == "mapping"]
    n = points_from_7scenes_depth(capture, mapping_views[::4] if len(mapping_views) > 40 else mapping_views,
                                  int(scene.get("depth_points", 20000)), seed=0)
    ctx.log(f"[capture] {n} start points from the mapping frames' depth maps" if n else
            "[capture] no depth maps: the 3DGS model starts from random points")
    return capture


SOURCES = {"demo": _from_demo, "colmap": _from_colmap, "7scenes": _from_7scenes}


def inputs(ctx: StageContext) -> list[Path]:
    """The files the capture is read from: the COLMAP model's files and photos, the 7-Scenes
    folder's files, the demo room's template."""
    scene = ctx.section("scene")
    source = scene.get("source")
    files: list[Path] = []
    if source == "demo":
        files.append(DEMO_ROOM_BLEND)
        try:  # the photographs of its walls: the HDRIs of the Blender that renders it
            if ADAPTERS.demo_files is not None:
                files += ADAPTERS.demo_files()
        except ImportError:  # no bpy here: the capture stage cannot run anyway
            pass
    elif source in ("colmap", "7scenes") and scene.get("path"):
        folder = Path(scene["path"]).expanduser()
        files += [p for p in folder.iterdir() if p.is_file()] if folder.is_dir() else [folder]
        images = scene.get("images") or None
        if images is None and source == "colmap":
            from ..io.colmap import _default_image_dir

            images = _default_image_dir(folder.resolve())  # where read_model looks for the photos
        if images is not None and Path(images).expanduser().is_dir():
            files += [p for p in Path(images).expanduser().rglob("*") if p.is_file()]
    return files


def run(ctx: StageContext) -> dict:
    source = ctx.section("scene").get("source")
    if source not in SOURCES:
        raise InputError("config", f"scene.source must be {', '.join(SOURCES)}, not {source!r}")
    capture = SOURCES[source](ctx)
    ws = ctx.ws
    write_capture_json(ws.capture_dir / "capture.json", capture)
    try:
        write_colmap(capture.views, capture.points, capture.colors, ws.colmap_dir, capture)
        colmap_written = True
    except ImportError:  # pycolmap missing: the workspace's own capture.json is enough downstream
        colmap_written = False
    return {"outputs": ["capture/capture.json"], "mapping": len(capture.views_of_kind("mapping")),
            "query": len(capture.views_of_kind("query")), "points": int(len(capture.points)),
            "colmap": colmap_written}


STAGE = Stage("capture", run, sections=("scene", "demo"), description="bring the capture in", inputs=inputs)
