"""Blender adapter: a COLMAP model <-> cameras and a point cloud in a Blender scene.

One camera object per image (``matrix_world`` from ``camera.blender_matrix_from_pose``, camera
data from ``camera.blender_params_from_pinhole``), one vertex-only mesh for the sparse points
with attributes ``Color`` (colour), ``observations`` (number of images seeing the point),
``reprojection_error`` and ``colmap_point_id``. Identity lives in custom properties
(``colmap_image_id``, ``colmap_camera_id``), never in names.

Each camera keeps its own render size (``poi_resolution``, ``poi_pixel_aspect``);
:func:`apply_camera_resolution` puts it into the scene's render settings, and the handler
installed by :func:`install_resolution_handler` does so whenever the active camera changes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import bpy
import numpy as np

from ..io import colmap as colmap_io
from ..core.camera import (
    DEFAULT_SENSOR_WIDTH,
    BlenderCameraParams,
    PinholeCamera,
    alignment_from_up,
    blender_matrix_from_pose,
    blender_params_from_pinhole,
    pinhole_from_blender_params,
    pose_from_blender_matrix,
)
from ..core.capture import Capture, View
from ..core.errors import InputError

SCENE_ALIGNMENT_PROP = "poi_world_from_colmap"
SCENE_IMAGE_DIR_PROP = "poi_image_dir"  # the same key as pipeline_job.IMAGE_DIR_PROP
ROLE_PROP = "poi_role"
UP_AXIS_CHOICES = ("NONE", "CAMERAS", "GRAVITY")


@dataclass
class ImportResult:
    collection: object
    cameras: list
    points: object | None
    warnings: list[str] = field(default_factory=list)
    world_from_colmap: np.ndarray = field(default_factory=lambda: np.eye(4))


@dataclass
class ExportResult:
    folder: Path
    num_images: int
    num_points: int
    warnings: list[str] = field(default_factory=list)


# ---------------------------------------------------------------- import


def import_colmap_model(
    path,
    scene=None,
    *,
    image_dir=None,
    up_axis: str = "NONE",
    gravity=None,
    centre: bool = False,
    undistort: bool = False,
    undistort_dir=None,
    background_images: bool = False,
    point_cloud: bool = True,
    collection_name: str | None = None,
    sensor_width: float = DEFAULT_SENSOR_WIDTH,
    set_active_camera: bool = True,
) -> ImportResult:
    """Read, validate and build a COLMAP model in ``scene`` (default: the context scene).

    ``up_axis``: ``"NONE"`` keeps the COLMAP world; ``"CAMERAS"`` turns the cameras' mean up
    direction onto +Z; ``"GRAVITY"`` turns ``-gravity`` (a vector in COLMAP world coordinates)
    onto +Z. ``centre`` also moves the mean camera centre to the origin. The transform is stored
    in ``scene["poi_world_from_colmap"]`` and undone by :func:`export_colmap_model`.
    With ``undistort``, pycolmap writes undistorted images and a pinhole model to
    ``undistort_dir`` (default: ``undistorted`` beside the model folder) and that model is built.
    Nothing is added to the scene unless the whole model validated.
    """
    scene = scene or bpy.context.scene
    if up_axis not in UP_AXIS_CHOICES:
        raise ValueError(f"up_axis must be one of {UP_AXIS_CHOICES}, not {up_axis!r}")
    capture, warnings = colmap_io.read_model(path, image_dir=image_dir)
    distorted = any(v.camera_model not in colmap_io.PINHOLE_MODELS for v in capture.views)
    if undistort and distorted:
        if not capture.image_dir:
            raise InputError(path, "cannot undistort: no image folder found (set the image folder)")
        out = Path(undistort_dir) if undistort_dir else colmap_io.find_model(path).folder.parent / "undistorted"
        model = colmap_io.undistort_model(path, capture.image_dir, out)
        capture, warnings = colmap_io.read_model(model, image_dir=out / "images")
        warnings.insert(0, f"images undistorted with pycolmap into {out}")
    A = _alignment(capture, up_axis, gravity, centre, path)
    capture.world_from_colmap = A

    created = []
    try:
        result = _build(scene, capture, A, warnings, created, background_images=background_images,
                        point_cloud=point_cloud, collection_name=collection_name or _default_name(capture),
                        sensor_width=sensor_width)
    except Exception:
        _remove(created)
        raise
    scene[SCENE_ALIGNMENT_PROP] = A.ravel().tolist()
    if capture.image_dir and Path(capture.image_dir).is_dir():
        # the photo folder the import found: Train (pipeline_job.export_scene_to_workspace) reads it
        scene[SCENE_IMAGE_DIR_PROP] = str(Path(capture.image_dir).resolve())
    if set_active_camera and result.cameras:
        scene.camera = result.cameras[0]
        apply_camera_resolution(scene, result.cameras[0])
    return result


def _default_name(capture: Capture) -> str:
    folder = Path(capture.source)
    parts = [p for p in (folder.parent.name, folder.name) if p]
    return "COLMAP " + "/".join(parts[-2:]) if parts else "COLMAP"


def _alignment(capture: Capture, up_axis: str, gravity, centre: bool, path) -> np.ndarray:
    centre_point = capture.centres.mean(axis=0) if centre else None
    if up_axis == "NONE":
        A = np.eye(4)
        if centre_point is not None:
            A[:3, 3] = -centre_point
        return A
    if up_axis == "GRAVITY":
        g = np.asarray(gravity if gravity is not None else (), dtype=np.float64).reshape(-1)
        if g.shape != (3,) or not np.all(np.isfinite(g)) or np.linalg.norm(g) < 1e-12:
            raise InputError(path, "up axis from gravity needs a finite, non-zero gravity vector (x, y, z)")
        up = -g
    else:
        # OpenCV camera y points down: a camera's up in world coordinates is -R[1, :].
        ups = np.array([-v.R[1, :] for v in capture.views])
        up = ups.mean(axis=0)
        if np.linalg.norm(up) < 1e-9:
            raise InputError(path, "the cameras' up directions cancel out: use a gravity vector instead")
    return alignment_from_up(up, centre_point)


def _remove(created):
    for datablock in reversed(created):
        try:
            collection = getattr(bpy.data, datablock[0])
            collection.remove(datablock[1])
        except (ReferenceError, RuntimeError):
            pass


def _build(scene, capture, A, warnings, created, *, background_images, point_cloud, collection_name, sensor_width):
    root = bpy.data.collections.new(collection_name)
    created.append(("collections", root))
    root["colmap_model"] = capture.source
    scene.collection.children.link(root)
    cams_coll = bpy.data.collections.new(f"{collection_name} cameras")
    created.append(("collections", cams_coll))
    root.children.link(cams_coll)

    cameras = []
    for view in _progress(capture.views, "cameras"):
        data = bpy.data.cameras.new(view.name)
        created.append(("cameras", data))
        obj = bpy.data.objects.new(view.name, data)
        created.append(("objects", obj))
        cams_coll.objects.link(obj)
        set_camera_intrinsics(obj, view.camera, sensor_width=sensor_width)
        obj.matrix_world = _to_blender_matrix(blender_matrix_from_pose(view.R, view.t, A))
        obj[ROLE_PROP] = "colmap_camera"
        obj["colmap_image_id"] = int(view.image_id)
        obj["colmap_camera_id"] = int(view.camera_id)
        obj["colmap_image_name"] = view.name
        obj["colmap_model"] = view.camera_model
        obj["colmap_params"] = np.asarray(view.camera_params, dtype=np.float64)
        obj["poi_intrinsics"] = np.array([view.camera.fx, view.camera.fy, view.camera.cx, view.camera.cy])
        obj["poi_pose_R"] = view.R.ravel()
        obj["poi_pose_t"] = view.t.copy()
        cameras.append(obj)

    bpy.context.view_layer.update()
    for obj in cameras:
        obj["poi_matrix_imported"] = np.array(obj.matrix_world, dtype=np.float64).ravel()

    if background_images:
        missing = 0
        for obj, view in zip(cameras, capture.views):
            path = capture.image_path(view)
            if path is None or not path.is_file():
                missing += 1
                continue
            image = bpy.data.images.load(str(path), check_existing=True)
            bg = obj.data.background_images.new()
            bg.image = image
            obj.data.show_background_images = True
        if missing:
            warnings.append(f"{missing} photo(s) not found in {capture.image_dir}: no background image for them")

    points = None
    if point_cloud and len(capture.points):
        points = _build_points(capture, A, collection_name, root, created)
    return ImportResult(root, cameras, points, warnings, A)


def _progress(items, what):
    try:
        from tqdm import tqdm

        return tqdm(items, desc=f"COLMAP {what}", disable=len(items) < 500, leave=False)
    except ImportError:  # Blender's own Python may lack tqdm
        return items


def _to_blender_matrix(M):
    from mathutils import Matrix

    return Matrix(np.asarray(M, dtype=np.float64).tolist())


def _build_points(capture: Capture, A: np.ndarray, name: str, root, created):
    n = len(capture.points)
    mesh = bpy.data.meshes.new(f"{name} points")
    created.append(("meshes", mesh))
    pts = capture.points @ A[:3, :3].T + A[:3, 3]
    mesh.vertices.add(n)
    mesh.vertices.foreach_set("co", pts.astype(np.float32).ravel())
    color = mesh.color_attributes.new("Color", "BYTE_COLOR", "POINT")
    rgba = np.ones((n, 4), dtype=np.float32)
    rgba[:, :3] = capture.colors.astype(np.float32) / 255.0
    if hasattr(color.data[0], "color_srgb"):
        color.data.foreach_set("color_srgb", rgba.ravel())
    else:  # Blender < 3.5: `color` is linear
        rgba[:, :3] = _srgb_to_linear(rgba[:, :3])
        color.data.foreach_set("color", rgba.ravel())
    mesh.color_attributes.active_color = color
    counts = mesh.attributes.new("observations", "INT", "POINT")
    counts.data.foreach_set("value", capture.observation_counts.astype(np.int32))
    err = mesh.attributes.new("reprojection_error", "FLOAT", "POINT")
    err.data.foreach_set("value", capture.point_errors.astype(np.float32))
    if len(capture.point_ids) and capture.point_ids.max() < 2**31:
        ids = mesh.attributes.new("colmap_point_id", "INT", "POINT")
        ids.data.foreach_set("value", capture.point_ids.astype(np.int32))
    if capture.tracks is not None:
        lengths = np.array([len(t) for t in capture.tracks], dtype=np.int64)
        flat = np.fromiter((i for t in capture.tracks for i in t), dtype=np.int32, count=int(lengths.sum()))
        mesh["colmap_track_point_ids"] = capture.point_ids.astype(np.int32)
        mesh["colmap_track_offsets"] = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
        mesh["colmap_track_image_ids"] = flat
    mesh.update()
    obj = bpy.data.objects.new(f"{name} points", mesh)
    created.append(("objects", obj))
    obj[ROLE_PROP] = "colmap_points"
    root.objects.link(obj)
    return obj


def _srgb_to_linear(c):
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


# ---------------------------------------------------------------- camera intrinsics and resolution


def set_camera_intrinsics(cam_obj, pin: PinholeCamera, *, sensor_width: float = DEFAULT_SENSOR_WIDTH) -> BlenderCameraParams:
    """Give a camera object the intrinsics of ``pin``; its render size is stored on the object."""
    p = blender_params_from_pinhole(pin, sensor_width=sensor_width)
    data = cam_obj.data
    data.type = "PERSP"
    data.sensor_fit = p.sensor_fit
    data.sensor_width = p.sensor_width
    data.lens = p.lens
    data.shift_x = p.shift_x
    data.shift_y = p.shift_y
    cam_obj["poi_resolution"] = [p.resolution_x, p.resolution_y]
    cam_obj["poi_pixel_aspect"] = [p.pixel_aspect_x, p.pixel_aspect_y]
    return p


def apply_camera_resolution(scene, cam_obj) -> bool:
    """Put the camera's stored render size and pixel aspect into ``scene.render``.

    Returns True when something changed; cameras without stored size leave the scene as it is.
    """
    if cam_obj is None or "poi_resolution" not in cam_obj:
        return False
    w, h = (int(x) for x in cam_obj["poi_resolution"])
    pax, pay = (float(x) for x in cam_obj.get("poi_pixel_aspect", (1.0, 1.0)))
    r = scene.render
    current = (r.resolution_x, r.resolution_y, r.resolution_percentage, r.pixel_aspect_x, r.pixel_aspect_y)
    wanted = (w, h, 100, pax, pay)
    if current[:3] == wanted[:3] and all(math.isclose(a, b, rel_tol=1e-6) for a, b in zip(current[3:], wanted[3:])):
        return False
    r.resolution_x, r.resolution_y, r.resolution_percentage = w, h, 100
    r.pixel_aspect_x, r.pixel_aspect_y = pax, pay
    return True


def _on_scene_update(scene, depsgraph=None):
    apply_camera_resolution(scene, scene.camera)


try:
    _on_scene_update = bpy.app.handlers.persistent(_on_scene_update)
except AttributeError:  # pragma: no cover
    pass

_HANDLER_LISTS = ("depsgraph_update_post", "frame_change_post")


def install_resolution_handler() -> None:
    """Apply each camera's own resolution whenever it becomes the scene camera (camera switch,
    timeline markers bound to cameras, renders from the command line)."""
    for name in _HANDLER_LISTS:
        handlers = getattr(bpy.app.handlers, name)
        if not any(getattr(h, "__name__", "") == _on_scene_update.__name__ and getattr(h, "__module__", "") == __name__ for h in handlers):
            handlers.append(_on_scene_update)
    render_pre = bpy.app.handlers.render_pre
    if _on_scene_update not in render_pre:
        render_pre.append(_on_scene_update)


def remove_resolution_handler() -> None:
    for name in _HANDLER_LISTS + ("render_pre",):
        handlers = getattr(bpy.app.handlers, name)
        for h in list(handlers):
            if getattr(h, "__name__", "") == _on_scene_update.__name__ and getattr(h, "__module__", "") == __name__:
                handlers.remove(h)


def blender_params_of_camera(scene, cam_obj) -> BlenderCameraParams:
    """What Blender renders ``cam_obj`` with: its stored size, else the scene's render settings."""
    data = cam_obj.data
    r = scene.render
    if "poi_resolution" in cam_obj:
        w, h = (int(x) for x in cam_obj["poi_resolution"])
        pax, pay = (float(x) for x in cam_obj.get("poi_pixel_aspect", (1.0, 1.0)))
    else:
        w = int(round(r.resolution_x * r.resolution_percentage / 100.0))
        h = int(round(r.resolution_y * r.resolution_percentage / 100.0))
        pax, pay = r.pixel_aspect_x, r.pixel_aspect_y
    return BlenderCameraParams(
        lens=data.lens, sensor_width=data.sensor_width, sensor_fit=data.sensor_fit, shift_x=data.shift_x,
        shift_y=data.shift_y, resolution_x=w, resolution_y=h, pixel_aspect_x=pax, pixel_aspect_y=pay,
        sensor_height=data.sensor_height,
    )


def pinhole_of_camera(scene, cam_obj) -> PinholeCamera:
    """The pinhole intrinsics Blender renders ``cam_obj`` with."""
    return pinhole_from_blender_params(blender_params_of_camera(scene, cam_obj))


# ---------------------------------------------------------------- export


def scene_alignment(scene) -> np.ndarray:
    if SCENE_ALIGNMENT_PROP in scene:
        return np.array(scene[SCENE_ALIGNMENT_PROP], dtype=np.float64).reshape(4, 4)
    return np.eye(4)


def capture_from_scene(scene=None, *, cameras=None) -> tuple[Capture, list[str]]:
    """The scene's cameras (imported, moved or placed by hand) and COLMAP points as a Capture.

    Imported cameras that were not changed keep their exact (double precision) pose and
    intrinsics; changed or new ones export what Blender renders with.
    """
    scene = scene or bpy.context.scene
    A = scene_alignment(scene)
    warnings = []
    if cameras is None:
        cameras = sorted((o for o in scene.objects if o.type == "CAMERA"), key=lambda o: o.name)
    views = []
    for obj in cameras:
        if obj.data.type != "PERSP":
            warnings.append(f"camera {obj.name!r} is {obj.data.type}, not perspective: left out")
            continue
        params = blender_params_of_camera(scene, obj)
        pin = pinhole_from_blender_params(params)
        model, model_params, camera_id = "PINHOLE", (), None
        if "poi_intrinsics" in obj:
            stored = PinholeCamera(params.resolution_x, params.resolution_y, *np.array(obj["poi_intrinsics"], dtype=np.float64))
            if _same_blender_params(blender_params_from_pinhole(stored, sensor_width=params.sensor_width), params):
                pin = stored
                model = str(obj.get("colmap_model", "PINHOLE"))
                model_params = tuple(np.array(obj.get("colmap_params", ()), dtype=np.float64).tolist())
                camera_id = int(obj["colmap_camera_id"]) if "colmap_camera_id" in obj else None
        M = np.array(obj.matrix_world, dtype=np.float64)
        if "poi_matrix_imported" in obj and np.allclose(
            np.array(obj["poi_matrix_imported"]).reshape(4, 4), M, rtol=0, atol=1e-6 * max(1.0, np.abs(M[:3, 3]).max())
        ):
            R = np.array(obj["poi_pose_R"], dtype=np.float64).reshape(3, 3)
            t = np.array(obj["poi_pose_t"], dtype=np.float64)
        else:
            R, t = pose_from_blender_matrix(M, A)
        name = str(obj.get("colmap_image_name", f"{obj.name}.png"))
        image_id = int(obj["colmap_image_id"]) if "colmap_image_id" in obj else None
        views.append(View(name=name, camera=pin, R=R, t=t, image_path=name, image_id=image_id, camera_id=camera_id,
                          camera_model=model, camera_params=model_params))
    capture = Capture(views=views, world_from_colmap=A)
    points_objs = [o for o in scene.objects if o.type == "MESH" and o.get(ROLE_PROP) == "colmap_points"]
    if points_objs:
        _points_into_capture(capture, points_objs[0], A)
        if len(points_objs) > 1:
            warnings.append(f"{len(points_objs)} COLMAP point clouds in the scene: exported {points_objs[0].name!r} only")
    return capture, warnings


def _same_blender_params(a: BlenderCameraParams, b: BlenderCameraParams) -> bool:
    """Equal up to Blender's float32 storage."""
    if (a.sensor_fit, a.resolution_x, a.resolution_y) != (b.sensor_fit, b.resolution_x, b.resolution_y):
        return False
    fa = np.array([a.lens, a.sensor_width, a.pixel_aspect_x, a.pixel_aspect_y], dtype=np.float64)
    fb = np.array([b.lens, b.sensor_width, b.pixel_aspect_x, b.pixel_aspect_y], dtype=np.float64)
    sa = np.array([a.shift_x, a.shift_y])
    sb = np.array([b.shift_x, b.shift_y])
    return bool(np.allclose(fa, fb, rtol=1e-6, atol=0) and np.allclose(sa, sb, rtol=0, atol=1e-6))


def _points_into_capture(capture: Capture, obj, A: np.ndarray) -> None:
    mesh = obj.data
    n = len(mesh.vertices)
    co = np.empty(n * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    M = np.array(obj.matrix_world, dtype=np.float64)
    world = co.reshape(n, 3).astype(np.float64) @ M[:3, :3].T + M[:3, 3]
    Ainv = np.linalg.inv(A)
    capture.points = world @ Ainv[:3, :3].T + Ainv[:3, 3]

    def attribute(name, dtype, width=1, prop="value"):
        attr = mesh.attributes.get(name)
        if attr is None or attr.domain != "POINT":
            return None
        out = np.empty(n * width, dtype=dtype)
        attr.data.foreach_get(prop, out)
        return out.reshape(n, width) if width > 1 else out

    color = mesh.color_attributes.get("Color")
    if color is not None and color.domain == "POINT":
        rgba = np.empty(n * 4, dtype=np.float32)
        srgb = hasattr(color.data[0], "color_srgb") if n else False
        color.data.foreach_get("color_srgb" if srgb else "color", rgba)
        rgb = rgba.reshape(n, 4)[:, :3]
        if not srgb:
            rgb = np.where(rgb <= 0.0031308, rgb * 12.92, 1.055 * np.power(np.clip(rgb, 0, None), 1 / 2.4) - 0.055)
        capture.colors = np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)
    else:
        capture.colors = np.zeros((n, 3), dtype=np.uint8)
    errors = attribute("reprojection_error", np.float32)
    capture.point_errors = errors.astype(np.float64) if errors is not None else np.zeros(n)
    ids = attribute("colmap_point_id", np.int32)
    capture.point_ids = ids.astype(np.int64) if ids is not None else np.zeros(n, dtype=np.int64)
    counts = attribute("observations", np.int32)
    capture.observation_counts = counts if counts is not None else np.zeros(n, dtype=np.int32)
    capture.tracks = [[] for _ in range(n)]
    if ids is not None and "colmap_track_point_ids" in mesh:
        track_ids = np.array(mesh["colmap_track_point_ids"], dtype=np.int64)
        offsets = np.array(mesh["colmap_track_offsets"], dtype=np.int64)
        flat = np.array(mesh["colmap_track_image_ids"], dtype=np.int64)
        order = np.argsort(track_ids)
        pos = np.searchsorted(track_ids, ids, sorter=order)
        pos = np.clip(pos, 0, max(len(track_ids) - 1, 0))
        if len(track_ids):
            found = track_ids[order[pos]] == ids
            for k in np.flatnonzero(found):
                j = order[pos[k]]
                capture.tracks[k] = flat[offsets[j]:offsets[j + 1]].tolist()


def export_colmap_model(path, scene=None, *, binary: bool = True, cameras=None) -> ExportResult:
    """Write the scene's cameras and COLMAP points as a COLMAP model folder (binary or text).

    The up-axis alignment stored by :func:`import_colmap_model` is undone. Point tracks are kept
    for the images still present; their 2D observations are the points' reprojections.
    """
    scene = scene or bpy.context.scene
    capture, warnings = capture_from_scene(scene, cameras=cameras)
    if not capture.views:
        raise InputError(path, "nothing to export: the scene has no perspective camera")
    folder = colmap_io.write_model(capture, path, binary=binary)
    return ExportResult(Path(folder), len(capture.views), len(capture.points), warnings)
