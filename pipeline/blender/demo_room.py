"""A photo-textured indoor room, rendered by Blender (Cycles) into a capture with exact poses.

This is the embedded demo scene and the test scene for every stage: it gives images, metric depth
and camera poses that are exact by construction. The room is built in code (``build_room``) so the
committed template ``blend_templates/demo_room.blend`` can be checked against it.

Its walls, floor, ceiling and objects show photographs: flat views cut from the eight CC0 HDRIs
(Poly Haven) that every Blender ships in ``datafiles/studiolights/world`` (:mod:`.photo_textures`),
found in the running Blender at run time. Materials are emission-only: renders are noise-free at a
few samples (the samples only anti-alias) and view-independent, which is what 3DGS and SCR expect
of a static scene -- except one deliberately view-dependent ("glossy-looking") panel and a few thin
rods, which the Gaussian model gets wrong so that the PoI filter has something to reject. The
capture path leaves gaps in the mapping trajectory where the queries are (``gap_views``).

Blender adapter: needs ``bpy`` (the bpy module or a real Blender); imported lazily.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import numpy as np

from ..core.camera import blender_matrix_from_pose, blender_params_from_pinhole
from ..core.capture import Capture, View, read_capture_json, write_capture_json  # noqa: F401 (re-exported)
from ..core.color import linear_to_srgb
from ..core.demo_capture import DEMO_ROOM_BLEND, SyntheticCaptureConfig, camera_path
from ..core.depth import depth_path, sparse_points_from_depth
from .photo_textures import PhotoCrop, PhotoMosaic, PhotoSource, fill_image, tiles_of

ROOM_COLLECTION = "PoI Demo Room"
ROOM_SIZE = (4.0, 3.0, 2.5)  # x, y, z extent in metres; floor at z = 0, centred on x = y = 0
# The view-dependent ("glossy-looking") panel on the west wall, a few centimetres proud of it:
# (centre, size) in metres.
GLOSS_PANEL = ((-ROOM_SIZE[0] / 2 + 0.05, 0.1, 1.35), (0.03, 0.9, 0.7))
TEMPLATE_MIN_VERSION = (5, 0, 0)  # the Blender version that saved demo_room.blend


# ------------------------------------------------------------------------------------- scene build

# Every surface's photograph: flat views cut from Blender's own studio-light HDRIs
# (photo_textures.py; CC0, Poly Haven). The walls, floor and ceiling are mosaics of 60-degree views
# at the HDRIs' native detail (176 px tiles; on a wall 220 px per metre across, 141 up, about what
# the capture's 320 px views resolve at 1.5 m, ~140 px/m). One upsampled view per wall, as before,
# held ~70 px/m of real detail, and SCR's errors followed it: 7-14 cm on the blurrier walls, 3-5 cm
# on the sharper ones, metres on the floor. Each wall: one HDRI's six headings at the horizon and
# four looking down (pitch -52: far enough apart there too); no two tiles show the same part of a
# photograph (tests/test_synthetic_scene.py). East and west are the exceptions: looking down, the
# forest and sunset HDRIs show gravel and cobblestones, and the queries facing those walls were the
# ones SCR placed 7-13 cm off in every setting (north / south: 1-6 cm). Their lower rows are the
# forest's canopy and the courtyard's roof trusses (pitch +50) instead: seed 0, SCR at 480 px and
# 6000 iterations, the east queries went from 21.3 / 10.4 cm to 2.7 / 2.0 cm (docs/results.md, "The demo room").
_T, _F = 176, 60.0  # mosaic tile (px) and its field of view (deg)
_SIX, _FOUR, _THREE = [k / 6 for k in range(6)], [k / 4 for k in range(4)], [k / 3 for k in range(3)]


def _band(hdri, pitch, us):
    return tiles_of(hdri, pitch, us, _F, _T)


def _wall(hdri, below=None):
    """Six headings of ``hdri`` at the horizon over four of ``below`` = (HDRI, pitch); default: the
    same HDRI looking down (pitch -52)."""
    b_hdri, b_pitch = below or (hdri, -52.0)
    return PhotoMosaic(_band(hdri, 0.0, _SIX) + _band(b_hdri, b_pitch, _FOUR), 5, 2, _T)


PHOTO_CROPS = {
    "PoI Photo Floor": PhotoMosaic(_band("sunset.exr", 0.0, (0.0, 1 / 6, 5 / 6)) + _band("sunrise.exr", -52.0, _THREE)
                                   + _band("night.exr", -52.0, _THREE), 3, 3, _T),
    "PoI Photo Ceiling": PhotoMosaic(_band("studio.exr", 50.0, (0.125, 0.375, 0.625, 0.875)), 2, 2, _T),
    "PoI Photo Wall North": _wall("interior.exr"),
    "PoI Photo Wall South": _wall("courtyard.exr"),
    "PoI Photo Wall East": _wall("forest.exr", below=("forest.exr", 50.0)),
    "PoI Photo Wall West": _wall("city.exr", below=("courtyard.exr", 50.0)),
    "PoI Photo Box A": PhotoCrop("sunrise.exr", 0.30, -10.0, 100.0, 384, 256),
    "PoI Photo Box B": PhotoCrop("studio.exr", 0.0, 0.0, 100.0, 384, 256),
    "PoI Photo Pillar": PhotoCrop("studio.exr", 0.5, -10.0, 60.0, 384, 256),
    "PoI Photo Shelf": PhotoCrop("studio.exr", 0.25, 10.0, 90.0, 384, 256),
    "PoI Photo Rods": PhotoCrop("sunrise.exr", 0.70, 0.0, 60.0, 256, 256),
    "PoI Photo Gloss": PhotoCrop("night.exr", 0.50, 0.0, 80.0, 256, 192),
}
# The view-dependent ("glossy-looking") panel: emission brightens towards white at grazing angles
# (Layer Weight facing), which a low-degree Gaussian model cannot reproduce from every side.
GLOSS_BLEND = 0.35


def photo_source(datafiles=None) -> PhotoSource:
    """The HDRIs of the running Blender (an InputError naming the folders when they are absent)."""
    return PhotoSource(datafiles)


def _photo_image(bpy, name: str, source: PhotoSource):
    crop = PHOTO_CROPS[name]
    img = bpy.data.images.get(name)
    if img is None:
        img = bpy.data.images.new(name, crop.width, crop.height, alpha=False, float_buffer=False)
    fill_image(img, source.texture(crop))
    return img


def fill_photo_textures(source: PhotoSource | None = None) -> int:
    """Cut the room's photographs into its image datablocks (the committed template holds the
    images' names and sizes, not their pixels: those come from the installed Blender at run time)."""
    import bpy

    names = [n for n in PHOTO_CROPS if bpy.data.images.get(n) is not None]
    if names:
        source = source or photo_source()
        for n in names:
            _photo_image(bpy, n, source)
    return len(names)


def _photo_material(bpy, name: str, image, gloss: bool = False):
    """An emission material showing ``image`` through the mesh's UVs (noise-free, view-independent
    unless ``gloss``)."""
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    emit = nt.nodes.new("ShaderNodeEmission")
    emit.inputs["Strength"].default_value = 1.0
    coord = nt.nodes.new("ShaderNodeTexCoord")
    tex = nt.nodes.new("ShaderNodeTexImage")
    tex.image = image
    tex.interpolation = "Linear"
    tex.extension = "EXTEND"
    nt.links.new(coord.outputs["UV"], tex.inputs["Vector"])
    colour = tex.outputs["Color"]
    if gloss:
        weight = nt.nodes.new("ShaderNodeLayerWeight")
        weight.inputs["Blend"].default_value = GLOSS_BLEND
        mix = nt.nodes.new("ShaderNodeMixRGB")
        mix.blend_type = "MIX"
        mix.inputs["Color2"].default_value = (0.95, 0.95, 1.0, 1.0)
        nt.links.new(weight.outputs["Facing"], mix.inputs["Fac"])
        nt.links.new(colour, mix.inputs["Color1"])
        colour = mix.outputs["Color"]
    nt.links.new(colour, emit.inputs["Color"])
    nt.links.new(emit.outputs["Emission"], out.inputs["Surface"])
    return mat


def _mesh_object(bpy, collection, name, verts, faces, uvs, material, location=(0.0, 0.0, 0.0)):
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([tuple(v) for v in verts], [], [tuple(f) for f in faces])
    mesh.update()
    layer = mesh.uv_layers.new(name="UVMap")
    flat = [c for face_uvs in uvs for uv in face_uvs for c in uv]
    layer.data.foreach_set("uv", flat)
    mesh.materials.append(material)
    obj = bpy.data.objects.new(name, mesh)
    obj.location = location
    collection.objects.link(obj)
    return obj


def _box(bpy, collection, name, size, location, material):
    """A box whose six faces each show their own part of the photograph (a 3 x 2 atlas)."""
    hx, hy, hz = (s / 2.0 for s in size)
    verts = [(-hx, -hy, -hz), (hx, -hy, -hz), (hx, hy, -hz), (-hx, hy, -hz),
             (-hx, -hy, hz), (hx, -hy, hz), (hx, hy, hz), (-hx, hy, hz)]
    faces = [(0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7), (4, 5, 6, 7), (3, 2, 1, 0)]
    uvs = []
    for k in range(6):
        u0, v0 = (k % 3) / 3.0, (k // 3) / 2.0
        uvs.append([(u0, v0), (u0 + 1 / 3.0, v0), (u0 + 1 / 3.0, v0 + 0.5), (u0, v0 + 0.5)])
    return _mesh_object(bpy, collection, name, verts, faces, uvs, material, location)


def _plane(bpy, collection, name, corners, material):
    """A quad (corners: bottom-left, bottom-right, top-right, top-left as seen from inside the room)
    showing the whole photograph."""
    return _mesh_object(bpy, collection, name, corners, [(0, 1, 2, 3)], [[(0, 0), (1, 0), (1, 1), (0, 1)]], material)


def build_room(scene=None, source: PhotoSource | None = None):
    """Build the demo room into ``scene`` (default: the current scene) and return its collection.

    Walls, floor and ceiling each carry a photograph (cut from the HDRIs of the running Blender);
    boxes, a pillar and a shelf add parallax; thin rods and a view-dependent ("glossy-looking")
    panel are what a Gaussian model renders wrongly, for the PoI filter to reject. Deterministic:
    the same call builds the same scene.
    """
    import bpy

    scene = scene or bpy.context.scene
    source = source or photo_source()
    coll = bpy.data.collections.get(ROOM_COLLECTION)
    if coll is None:
        coll = bpy.data.collections.new(ROOM_COLLECTION)
        scene.collection.children.link(coll)
    sx, sy, sz = ROOM_SIZE[0] / 2, ROOM_SIZE[1] / 2, ROOM_SIZE[2]

    def mat(key, gloss=False):
        return _photo_material(bpy, f"PoI {key}", _photo_image(bpy, f"PoI Photo {key}", source), gloss=gloss)

    m = {k: mat(k) for k in ("Floor", "Ceiling", "Wall North", "Wall South", "Wall East", "Wall West", "Box A",
                             "Box B", "Pillar", "Shelf", "Rods")}
    m["Gloss"] = mat("Gloss", gloss=True)
    _plane(bpy, coll, "Floor", [(-sx, -sy, 0), (sx, -sy, 0), (sx, sy, 0), (-sx, sy, 0)], m["Floor"])
    _plane(bpy, coll, "Ceiling", [(-sx, -sy, sz), (-sx, sy, sz), (sx, sy, sz), (sx, -sy, sz)], m["Ceiling"])
    _plane(bpy, coll, "Wall North", [(-sx, sy, 0), (sx, sy, 0), (sx, sy, sz), (-sx, sy, sz)], m["Wall North"])
    _plane(bpy, coll, "Wall South", [(sx, -sy, 0), (-sx, -sy, 0), (-sx, -sy, sz), (sx, -sy, sz)], m["Wall South"])
    _plane(bpy, coll, "Wall East", [(sx, sy, 0), (sx, -sy, 0), (sx, -sy, sz), (sx, sy, sz)], m["Wall East"])
    _plane(bpy, coll, "Wall West", [(-sx, -sy, 0), (-sx, sy, 0), (-sx, sy, sz), (-sx, -sy, sz)], m["Wall West"])
    _box(bpy, coll, "Box A", (0.6, 0.5, 0.7), (1.3, 0.9, 0.35), m["Box A"])
    _box(bpy, coll, "Box B", (0.5, 0.8, 0.45), (-1.4, -0.8, 0.225), m["Box B"])
    _box(bpy, coll, "Pillar", (0.25, 0.25, 2.5), (-1.2, 1.0, 1.25), m["Pillar"])
    _box(bpy, coll, "Shelf", (1.0, 0.3, 0.15), (0.4, -1.3, 1.3), m["Shelf"])
    # Thin things (2 cm poles and a 1.5 cm rail in front of the east wall): too thin for a model
    # trained at 160 px, so the novel views smear them over the wall behind.
    for i, y in enumerate((-0.95, -0.7, -0.45)):
        _box(bpy, coll, f"Rod {i + 1}", (0.02, 0.02, 2.0), (1.7, y, 1.0), m["Rods"])
    _box(bpy, coll, "Rail", (0.015, 0.7, 0.015), (1.7, -0.7, 1.6), m["Rods"])
    # The glossy-looking panel on the west wall, a few centimetres proud of it.
    _box(bpy, coll, "Gloss Panel", GLOSS_PANEL[1], GLOSS_PANEL[0], m["Gloss"])
    world = bpy.data.worlds.new("PoI Demo World")
    world.use_nodes = True
    bg = world.node_tree.nodes.get("Background")
    if bg is not None:
        bg.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    scene.world = world
    return coll


# ------------------------------------------------------------------------------------- rendering

def _setup_camera_object(bpy, scene, view: View):
    p = blender_params_from_pinhole(view.camera)
    cam_data = bpy.data.cameras.new(view.name)
    cam_data.lens = p.lens
    cam_data.sensor_width = p.sensor_width
    cam_data.sensor_fit = p.sensor_fit
    cam_data.shift_x = p.shift_x
    cam_data.shift_y = p.shift_y
    cam_data.clip_start = 0.01
    cam_data.clip_end = 100.0
    obj = bpy.data.objects.new(view.name, cam_data)
    scene.collection.objects.link(obj)
    M = blender_matrix_from_pose(view.R, view.t)
    from mathutils import Matrix

    obj.matrix_world = Matrix(M.tolist())
    scene.render.resolution_x = p.resolution_x
    scene.render.resolution_y = p.resolution_y
    scene.render.resolution_percentage = 100
    scene.render.pixel_aspect_x = p.pixel_aspect_x
    scene.render.pixel_aspect_y = p.pixel_aspect_y
    scene.camera = obj
    return obj


def _configure_render(bpy, scene, samples: int):
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_denoising = False
    if hasattr(scene.cycles, "use_adaptive_sampling"):
        scene.cycles.use_adaptive_sampling = False
    scene.cycles.max_bounces = 0  # emission only: no light transport needed
    scene.render.film_transparent = False
    settings = scene.render.image_settings
    if hasattr(settings, "media_type"):  # Blender 5.0: media type before file format
        settings.media_type = "IMAGE"
    settings.file_format = "OPEN_EXR"
    settings.color_mode = "RGBA"
    settings.color_depth = "32"
    scene.render.use_persistent_data = True


def _read_render_exr(path: str) -> np.ndarray:
    """The linear RGB of a render saved as a float EXR, read by Blender itself (``(H, W, 3)``,
    top row first). Blender's reader, not the OpenEXR module: inside a Blender binary the pip
    OpenEXR library clashes with Blender's own copy (Blender 3.4 crashes on it)."""
    import bpy

    img = bpy.data.images.load(path, check_existing=False)
    try:
        w, h = img.size
        buf = np.empty(w * h * 4, dtype=np.float32)
        img.pixels.foreach_get(buf)
    finally:
        bpy.data.images.remove(img)
    return np.ascontiguousarray(buf.reshape(h, w, 4)[::-1, :, :3])


def scene_bvh(bpy, collection):
    """One BVH tree over every mesh of ``collection`` in world coordinates."""
    import bmesh
    from mathutils.bvhtree import BVHTree

    bm = bmesh.new()
    mesh = bpy.data.meshes.new("_poi_tmp")
    for obj in [o for o in collection.all_objects if o.type == "MESH"]:
        tmp = bmesh.new()
        tmp.from_mesh(obj.data)
        tmp.transform(obj.matrix_world)
        tmp.to_mesh(mesh)
        tmp.free()
        bm.from_mesh(mesh)
    bpy.data.meshes.remove(mesh)
    tree = BVHTree.FromBMesh(bm)
    bm.free()
    return tree


def ray_cast_depth(tree, view: View) -> np.ndarray:
    """Metric camera-z depth at every pixel centre (inf where no surface), exact by ray casting.

    (Blender 5.0's multilayer render output of the bpy module carries only the Combined pass, so
    depth comes from the geometry itself; that is also exact at pixel centres, unlike an
    anti-aliased Z pass.)
    """
    from mathutils import Vector

    cam = view.camera
    H, W = cam.height, cam.width
    origin = Vector(view.centre.tolist())
    xs = (np.arange(W) + 0.5 - cam.cx) / cam.fx
    ys = (np.arange(H) + 0.5 - cam.cy) / cam.fy
    Rt = view.R.T
    depth = np.full((H, W), np.inf, dtype=np.float32)
    ray_cast = tree.ray_cast
    for i in range(H):
        dirs = np.stack([xs, np.full(W, ys[i]), np.ones(W)], axis=1) @ Rt.T  # world directions, z_cam = 1
        for j in range(W):
            d = dirs[j]
            n = float(np.sqrt(d @ d))
            hit = ray_cast(origin, Vector((d[0] / n, d[1] / n, d[2] / n)))
            if hit[0] is not None:
                depth[i, j] = hit[3] / n  # distance along the ray -> camera z
    return depth


def open_room(blend_path: str | os.PathLike | None = None):
    """Load the demo room: the committed template when present, else built in code."""
    import bpy

    path = Path(blend_path) if blend_path is not None else DEMO_ROOM_BLEND
    if blend_path is None and tuple(bpy.app.version) < TEMPLATE_MIN_VERSION:
        # The committed template is saved by Blender 5.0, whose file format older Blenders cannot
        # read; build_room makes the same room there (test_blend_templates pins the equality).
        print(f"[demo] Blender {bpy.app.version_string} cannot read the 5.0 template; building the room in code",
              flush=True)
        path = Path("")
    if path.is_file():
        bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False)
        fill_photo_textures()  # the template names its images; their pixels come from this Blender
    else:
        if blend_path is not None:
            from ..core.errors import InputError

            raise InputError(path, "demo room .blend not found")
        bpy.ops.wm.read_factory_settings(use_empty=True)
        build_room(bpy.context.scene)
    for name in PHOTO_CROPS:  # a .blend saved from this scene (the workspace's scene.blend) keeps the photos
        img = bpy.data.images.get(name)
        if img is not None and img.packed_file is None:
            img.pack()
    return bpy.context.scene


def describe_room() -> dict:
    """A structural description of the loaded room (objects, mesh sizes, materials, texture nodes),
    used to check that the committed template matches what :func:`build_room` builds."""
    import bpy

    bpy.context.view_layer.update()  # object matrices are stale until the depsgraph runs
    coll = bpy.data.collections[ROOM_COLLECTION]
    objs = {}
    for o in sorted(coll.all_objects, key=lambda o: o.name):
        bb = np.array([o.matrix_world @ __import__("mathutils").Vector(c) for c in o.bound_box])
        objs[o.name] = {
            "type": o.type,
            "bounds": np.round(np.concatenate([bb.min(0), bb.max(0)]), 4).tolist(),
            "materials": [m.name for m in o.data.materials] if o.type == "MESH" else [],
        }
    mats = {}
    for m in sorted({m for o in coll.all_objects if o.type == "MESH" for m in o.data.materials}, key=lambda m: m.name):
        mats[m.name] = sorted((n.bl_idname, round(float(n.inputs["Scale"].default_value), 4) if "Scale" in n.inputs else None,
                               n.image.name if getattr(n, "image", None) is not None else None)
                              for n in m.node_tree.nodes)
    images = {n: list(bpy.data.images[n].size) for n in sorted(PHOTO_CROPS) if n in bpy.data.images}
    return {"objects": objs, "materials": mats, "images": images}


@contextlib.contextmanager
def quiet_stdout():
    """Silence the process's C-level stdout (Blender's per-tile render log) for a block."""
    import sys

    sys.stdout.flush()
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # not a real file: nothing to silence
        yield
        return
    saved = os.dup(fd)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


def render_synthetic_capture(out_dir: str | os.PathLike, cfg: SyntheticCaptureConfig | None = None,
                             *, progress=None, blend_path: str | os.PathLike | None = None) -> Capture:
    """Render the demo room from the camera path into ``out_dir``.

    Writes ``images/<name>.png`` (sRGB 8-bit), ``depth/<name>.npy`` (float32 metres, camera z) and
    ``capture.json`` (poses and intrinsics, COLMAP convention). Returns the Capture with mapping and
    query views, and sparse points back-projected from the mapping depth maps (with colours and the
    number of mapping views that see each point). ``cfg``: the schema's defaults when None.
    """
    import bpy
    import cv2

    cfg = cfg if cfg is not None else SyntheticCaptureConfig()
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(parents=True, exist_ok=True)
    open_room(blend_path)
    scene = bpy.context.scene
    _configure_render(bpy, scene, cfg.samples)
    mapping, query = camera_path(cfg)
    views = mapping + query
    tmp = tempfile.mkdtemp(prefix="poi_render_")
    iterator = views
    if progress is None:
        try:
            from tqdm import tqdm

            iterator = tqdm(views, desc="render synthetic capture", unit="view", disable=None)
        except ImportError:
            pass
    tree = scene_bvh(bpy, bpy.data.collections[ROOM_COLLECTION])
    depths = {}
    images = {}
    for v in iterator:
        obj = _setup_camera_object(bpy, scene, v)
        scene.render.filepath = os.path.join(tmp, v.name + ".exr")
        with quiet_stdout():  # Blender prints a status line per render tile to stdout
            bpy.ops.render.render(write_still=True)
        rgb_lin = _read_render_exr(scene.render.filepath)
        depth = ray_cast_depth(tree, v)
        os.remove(scene.render.filepath)
        srgb = (linear_to_srgb(rgb_lin) * 255.0 + 0.5).astype(np.uint8)
        cv2.imwrite(str(out / "images" / f"{v.name}.png"), cv2.cvtColor(srgb, cv2.COLOR_RGB2BGR))
        np.save(depth_path(out, v.name), depth.astype(np.float32))
        images[v.name] = srgb
        depths[v.name] = depth
        bpy.data.objects.remove(obj)
        if progress is not None:
            progress(v.name)
    os.rmdir(tmp)
    pts, cols, counts = sparse_points_from_depth(mapping, [images[v.name] for v in mapping],
                                                 [depths[v.name] for v in mapping], cfg.sparse_points, cfg.seed)
    capture = Capture(views=views, points=pts, colors=cols, point_ids=np.arange(1, len(pts) + 1),
                      observation_counts=counts, point_errors=np.zeros(len(pts)),
                      source=str(out), image_dir=str(out))
    write_capture_json(out / "capture.json", capture)
    return capture
