"""Blender adapter for novel views: sample into a camera collection, step through, coverage, export.

The novel set is whatever camera objects the scene's "PoI Novel Cameras" collection (and its
children) holds at the time it is read, plus camera objects elsewhere whose custom property
``poi_role`` is ``"novel"``; a camera in the collection with another role (e.g. ``"mapping"``) is
not novel. Names do not matter. Re-sampling keeps the novel cameras an artist locked: custom
property ``poi_locked`` true, or any of the object's location/rotation lock flags set.

Mapping cameras and the sparse point cloud are those of the COLMAP import
(:mod:`pipeline.blender.capture`: ``poi_role`` ``"colmap_camera"`` / ``"colmap_points"``, per-camera
render size in ``poi_resolution``, alignment in ``scene["poi_world_from_colmap"]``); novel cameras
are made and read with the same functions, and exported with its COLMAP writer.
"""
from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np

from ..core.camera import blender_matrix_from_pose, pose_from_blender_matrix
from ..core.capture import Capture, View
from ..core.errors import InputError, StageError
from ..views.sampling import SamplingSettings, frustum_counts, sample_novel_views

NOVEL_COLLECTION = "PoI Novel Cameras"
ROLE_KEY = "poi_role"
NOVEL_ROLE = "novel"
MAPPING_ROLES = ("colmap_camera", "mapping")  # the COLMAP import tags its cameras "colmap_camera"
POINTS_ROLES = ("colmap_points", "points")
LOCK_KEY = "poi_locked"
OBSERVATIONS_ATTRIBUTE = "observations"
COVERAGE_ATTRIBUTE = "observations_with_novel"


def _bpy():
    import bpy

    return bpy


def _sibling(name: str):
    """``pipeline.blender.<name>`` when that module exists in this build, else ``None``."""
    try:
        return importlib.import_module(f"{__package__}.{name}")
    except ModuleNotFoundError as exc:
        if exc.name == f"{__package__}.{name}":
            return None
        raise


# ---------------------------------------------------------------- scene <-> views

def world_from_colmap(scene) -> np.ndarray:
    """The scene's stored up-axis alignment (identity when none)."""
    from .capture import scene_alignment

    return scene_alignment(scene)


def is_locked(obj) -> bool:
    return bool(obj.get(LOCK_KEY, False)) or any(obj.lock_location) or any(obj.lock_rotation)


def novel_collection(scene, create: bool = False):
    """The "PoI Novel Cameras" collection (created and linked into ``scene`` with ``create``)."""
    bpy = _bpy()
    coll = bpy.data.collections.get(NOVEL_COLLECTION)
    if coll is None and create:
        coll = bpy.data.collections.new(NOVEL_COLLECTION)
    if coll is not None and create and coll not in _all_collections(scene):
        scene.collection.children.link(coll)
    return coll


def _all_collections(scene):
    out, stack = [], [scene.collection]
    while stack:
        c = stack.pop()
        out.append(c)
        stack.extend(c.children)
    return out


def novel_camera_objects(scene) -> list:
    """The novel set, sorted by name (see the module docstring)."""
    found = {}
    coll = novel_collection(scene)
    if coll is not None:
        for obj in coll.all_objects:
            if obj.type == "CAMERA" and obj.get(ROLE_KEY, NOVEL_ROLE) == NOVEL_ROLE:
                found[obj.name] = obj
    for obj in scene.objects:
        if obj.type == "CAMERA" and obj.get(ROLE_KEY) == NOVEL_ROLE:
            found[obj.name] = obj
    return [found[k] for k in sorted(found)]


def view_from_camera_object(obj, scene, kind: str = NOVEL_ROLE) -> View:
    """COLMAP view of a Blender camera object: pose from ``matrix_world``, the intrinsics Blender
    renders it with (its stored ``poi_resolution``, else the scene's render size)."""
    from .capture import pinhole_of_camera

    R, t = pose_from_blender_matrix(np.array(obj.matrix_world), world_from_colmap(scene))
    camera_id = obj.get("colmap_camera_id")
    return View(obj.name, pinhole_of_camera(scene, obj), R, t, kind=kind,
                camera_id=int(camera_id) if camera_id is not None else None)


def create_camera_object(scene, view: View, collection):
    """A camera object for ``view`` (``poi_role = "novel"``) linked into ``collection``."""
    bpy = _bpy()
    from mathutils import Matrix

    from .capture import set_camera_intrinsics

    obj = bpy.data.objects.new(view.name, bpy.data.cameras.new(view.name))
    set_camera_intrinsics(obj, view.camera)
    obj.matrix_world = Matrix(blender_matrix_from_pose(view.R, view.t, world_from_colmap(scene)).tolist())
    obj[ROLE_KEY] = NOVEL_ROLE
    if view.camera_id is not None:
        obj["colmap_camera_id"] = int(view.camera_id)
    collection.objects.link(obj)
    return obj


def mapping_camera_objects(scene) -> list:
    """The imported mapping cameras (``poi_role`` ``"colmap_camera"``), sorted by name."""
    return sorted((o for o in scene.objects if o.type == "CAMERA" and o.get(ROLE_KEY) in MAPPING_ROLES),
                  key=lambda o: o.name)


def point_cloud_object(scene):
    """The imported sparse point cloud (``poi_role`` ``"colmap_points"``), or ``None``."""
    for obj in scene.objects:
        if obj.type == "MESH" and obj.get(ROLE_KEY) in POINTS_ROLES:
            return obj
    return None


def point_positions(obj, world: np.ndarray) -> np.ndarray:
    """Vertex positions of ``obj`` in COLMAP world coordinates."""
    n = len(obj.data.vertices)
    co = np.empty(n * 3, dtype=np.float64)
    obj.data.vertices.foreach_get("co", co)
    X = co.reshape(-1, 3) @ np.array(obj.matrix_world)[:3, :3].T + np.array(obj.matrix_world)[:3, 3]
    inv = np.linalg.inv(world)
    return X @ inv[:3, :3].T + inv[:3, 3]


def scene_capture(scene) -> Capture:
    """Mapping views and sparse points of the imported capture in ``scene``
    (:func:`pipeline.blender.capture.capture_from_scene`: unchanged imported cameras keep their
    exact poses)."""
    from .capture import capture_from_scene

    cameras = mapping_camera_objects(scene)
    if cameras:
        capture, _warnings = capture_from_scene(scene, cameras=cameras)
    else:
        capture = Capture(world_from_colmap=world_from_colmap(scene))
        cloud = point_cloud_object(scene)
        if cloud is not None:
            capture.points = point_positions(cloud, capture.world_from_colmap)
    for v in capture.views:
        v.kind = "mapping"
    capture.source = f"scene {scene.name!r}"
    return capture


def novel_capture(scene) -> Capture:
    """The novel set as a capture (``kind="novel"`` views, the scene's sparse points)."""
    cap = scene_capture(scene)
    cap.views = [view_from_camera_object(o, scene, kind=NOVEL_ROLE) for o in novel_camera_objects(scene)]
    return cap


# ---------------------------------------------------------------- sample / clear

def clear_novel_cameras(scene, keep_locked: bool = False) -> int:
    """Delete the novel cameras (all, or the unlocked ones); returns how many were deleted."""
    bpy = _bpy()
    removed = 0
    for obj in novel_camera_objects(scene):
        if keep_locked and is_locked(obj):
            continue
        data = obj.data
        if scene.camera == obj:
            scene.camera = None
        bpy.data.objects.remove(obj, do_unlink=True)
        if data is not None and data.users == 0:
            bpy.data.cameras.remove(data)
        removed += 1
    if scene.camera is None:  # Previous/Next had made a novel camera the scene camera: fall back
        cameras = mapping_camera_objects(scene) or sorted((o for o in scene.objects if o.type == "CAMERA"),
                                                          key=lambda o: o.name)
        if cameras:
            from .capture import apply_camera_resolution

            scene.camera = cameras[0]
            apply_camera_resolution(scene, cameras[0])
    return removed


def add_novel_views(scene, views: list[View]) -> list:
    coll = novel_collection(scene, create=True)
    return [create_camera_object(scene, v, coll) for v in views]


def sample_novel_cameras(scene, settings: SamplingSettings, model=None, anchors: list[View] | None = None) -> list:
    """Re-sample the novel set in ``scene``: locked novel cameras stay, the others are replaced.

    ``settings.count`` is the size of the whole set (locked cameras included). On bad input
    (:class:`InputError`) the scene is left exactly as it was.
    """
    capture = scene_capture(scene)
    kept = [view_from_camera_object(o, scene) for o in novel_camera_objects(scene) if is_locked(o)]
    views = sample_novel_views(capture, settings, anchors=anchors, keep=kept, model=model)
    clear_novel_cameras(scene, keep_locked=True)
    return add_novel_views(scene, views)


def resolve_auto_strategy(scene, settings: SamplingSettings, model_path="") -> tuple[SamplingSettings, str]:
    """``strategy = "auto"``: the settings with the strategy :func:`choose_strategy` picks for the
    scene's mapping cameras, and why (Fisher only when a Gaussian model file is given); other
    strategies come back as they are, with an empty reason."""
    from ..views.sampling import resolve_strategy

    if settings.strategy != "auto":
        return settings, ""
    anchors = scene_capture(scene).views
    if not anchors:
        raise InputError("scene", "has no mapping cameras to sample novel views around")
    return resolve_strategy(settings, anchors, bool(model_path) and Path(model_path).is_file())


# ---------------------------------------------------------------- Fisher in a background job

FISHER_JOB_KIND = "fisher_views"


def start_fisher_job(scene, slot, settings: SamplingSettings, model_path, workdir, python_preference: str = "",
                     block: bool | None = None):
    """Run Fisher sampling as a background job tracked in ``slot`` (torch never runs in Blender's
    UI thread); :func:`load_fisher_result` puts the picked views into the scene when it finishes.

    Checks the input first: on bad input it raises and starts nothing.
    """
    from . import jobs as blender_jobs
    from ..views.sampling import write_fisher_job_input

    capture = scene_capture(scene)
    if not capture.views:
        raise InputError(capture.source, "has no mapping cameras to sample novel views around")
    if not model_path or not Path(model_path).is_file():
        raise InputError(model_path or "Gaussian model", "Fisher sampling needs a Gaussian model (.ply): no such file")
    settings = SamplingSettings(**{**settings.__dict__, "strategy": "fisher"})
    settings.validate()
    workdir = Path(workdir)
    kept = [view_from_camera_object(o, scene) for o in novel_camera_objects(scene) if is_locked(o)]
    workdir.mkdir(parents=True, exist_ok=True)
    write_fisher_job_input(workdir / "fisher_input.json", capture, settings, kept)
    params = {"input": str(workdir / "fisher_input.json"), "model": str(model_path),
              "output": str(workdir / "fisher_views.json")}
    return blender_jobs.start_scene_job(scene, slot, FISHER_JOB_KIND, params, workdir / "job", python_preference,
                                        block=block)


def apply_views_file(scene, output_path) -> list:
    """Replace the unlocked novel cameras with the views in a job's output file."""
    import json

    from ..views.sampling import views_from_json

    path = Path(output_path)
    if not path.is_file():
        raise StageError(f"{path}: the Fisher job wrote no result")
    views = views_from_json(json.loads(path.read_text()))
    clear_novel_cameras(scene, keep_locked=True)
    return add_novel_views(scene, views)


def load_fisher_result(scene, slot, status) -> str:
    """Result loader for ``pipeline.blender.jobs`` (job kind ``fisher_views``)."""
    result = status.result or {}
    cams = apply_views_file(scene, result.get("output", Path(status.workdir).parent / "fisher_views.json"))
    return f"{len(cams)} Fisher-selected novel cameras in {NOVEL_COLLECTION!r}"


def add_novel_camera(scene, matrix_world, like=None):
    """A hand-placed novel camera at ``matrix_world`` with the intrinsics of camera object ``like``
    (else of the first mapping camera, else the scene's render size at a 50 mm lens)."""
    from mathutils import Matrix

    from ..core.camera import PinholeCamera, pose_from_blender_matrix as _pose

    source = like if like is not None and like.type == "CAMERA" else next(iter(mapping_camera_objects(scene)), None)
    if source is not None:
        camera = view_from_camera_object(source, scene).camera
    else:
        W, H = scene.render.resolution_x, scene.render.resolution_y
        f = 50.0 * W / 36.0
        camera = PinholeCamera(W, H, f, f, W / 2, H / 2)
    existing = [view_from_camera_object(o, scene) for o in novel_camera_objects(scene)]
    from ..views.sampling import NOVEL_NAME_FORMAT, _next_free_index

    R, t = _pose(np.array(Matrix(matrix_world)), world_from_colmap(scene))
    view = View(NOVEL_NAME_FORMAT.format(_next_free_index(existing)), camera, R, t, kind=NOVEL_ROLE)
    return add_novel_views(scene, [view])[0]


# ---------------------------------------------------------------- preview

def step_novel_camera(scene, step: int = 1):
    """Make the next (``step=1``) or previous (``-1``) novel camera the scene camera; returns it."""
    cams = novel_camera_objects(scene)
    if not cams:
        raise InputError(NOVEL_COLLECTION, "holds no novel cameras: sample or add some first")
    names = [o.name for o in cams]
    current = scene.camera.name if scene.camera is not None and scene.camera.name in names else None
    i = (names.index(current) + step) % len(cams) if current is not None else (0 if step > 0 else len(cams) - 1)
    scene.camera = cams[i]
    from .capture import apply_camera_resolution

    apply_camera_resolution(scene, cams[i])  # render at the camera's own size
    return cams[i]


def preview_gaussian_render(scene, camera_obj, python: str = ""):
    """Render the scene's Gaussian object through ``camera_obj`` with
    :func:`pipeline.blender.gaussians.preview_through_camera` (a subprocess; headless it waits and
    returns the RGBA array, in the UI it returns the running job). ``None`` when the scene has no
    Gaussian object or the build has no Gaussian preview."""
    module = _sibling("gaussians")
    if module is None or not hasattr(module, "preview_through_camera"):
        return None
    gaussians = next((o for o in scene.objects if module.is_gaussian_object(o)), None)
    if gaussians is None:
        return None
    return module.preview_through_camera(scene, gaussians, camera_obj, python=python)


# ---------------------------------------------------------------- coverage

def update_coverage(scene) -> np.ndarray:
    """Write ``observations_with_novel`` on the point cloud: its observation count plus the number
    of novel cameras that have the point in front and inside the image. Returns the new counts."""
    cloud = point_cloud_object(scene)
    if cloud is None:
        raise InputError(f"scene {scene.name!r}", "has no sparse point cloud (import a COLMAP model first)")
    mesh = cloud.data
    n = len(mesh.vertices)
    base = np.zeros(n, dtype=np.int32)
    attr = mesh.attributes.get(OBSERVATIONS_ATTRIBUTE)
    if attr is not None and attr.domain == "POINT" and len(attr.data) == n:
        kind = "value"
        values = np.empty(n, dtype=np.float64)
        attr.data.foreach_get(kind, values)
        base = values.astype(np.int32)
    views = [view_from_camera_object(o, scene) for o in novel_camera_objects(scene)]
    counts = base + frustum_counts(point_positions(cloud, world_from_colmap(scene)), views)
    out = mesh.attributes.get(COVERAGE_ATTRIBUTE)
    if out is not None and (out.data_type != "INT" or out.domain != "POINT"):
        mesh.attributes.remove(out)
        out = None
    if out is None:
        out = mesh.attributes.new(COVERAGE_ATTRIBUTE, "INT", "POINT")
    out.data.foreach_set("value", counts.astype(np.int32))
    mesh.update()
    return counts


# ---------------------------------------------------------------- export

def export_novel_colmap(scene, folder, binary: bool = True) -> Path:
    """Write the novel set as a COLMAP model in ``folder`` with the capture export's writer
    (:func:`pipeline.blender.capture.export_colmap_model`; the alignment is undone, images are
    named ``<camera>.png``, the sparse points come along)."""
    from .capture import export_colmap_model

    cams = novel_camera_objects(scene)
    if not cams:
        raise InputError(NOVEL_COLLECTION, "holds no novel cameras: nothing to export")
    return export_colmap_model(folder, scene, binary=binary, cameras=cams).folder
