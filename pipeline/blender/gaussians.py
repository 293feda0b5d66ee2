"""Blender adapter for Gaussian models: import a ``.ply`` as an object, preview it through a camera.

* :func:`import_gaussians` creates a point-cloud mesh (one vertex per Gaussian) carrying every
  splat value as a float point attribute named like the file property (``f_dc_0``, ``f_rest_7``,
  ``opacity``, ``scale_0``, ``rot_0`` ...), and display attributes computed with numpy:
  ``Col`` (DC colour, scene linear, alpha = opacity), ``poi_alpha`` (opacity), ``poi_scale``
  (per-axis scale, exp of the log-scales) and ``poi_rotation`` (XYZ Euler of the quaternion).
  A Geometry Nodes modifier shows them as splats (a smooth ico sphere instanced per Gaussian,
  scaled and rotated by those attributes, with an emission + transparency material whose alpha
  falls off like the Gaussian) or, for large models, as points; :func:`set_display` switches
  and sizes them (the modifier inputs "Splats" and "Size"). :func:`arrays_from_object` reads the
  Gaussians back (edits such as deleted points are respected).
* Where Blender has native Gaussian splats (5.3+, ``PointCloud.type``), :func:`import_gaussians`
  makes a ``'GAUSSIAN_SPLAT'`` point cloud instead, with a display modifier of the same inputs
  (:mod:`pipeline.blender.gaussians_native`); everything below works on either kind.
* :func:`preview_through_camera` renders the object's Gaussians at a camera with the project's
  renderer in a subprocess of the job Python (preferences, ``$POI_PYTHON``, or this Python when
  torch imports; the pose goes in a JSON file), loads the float32 ``.npy`` it writes with numpy
  (nothing Blender lacks) as an Image and the camera's background image. With ``wait=True``
  (default under ``blender -b``) it blocks and returns the RGBA array; in the UI it returns at
  once and a timer (or the operator's modal loop, :func:`finish_preview`) loads the result. A
  failure is kept on the scene (:func:`last_preview_error`) for the Gaussians panel.

The object's own transform is not applied: Gaussians are previewed in their file (COLMAP world)
coordinates, which the project keeps as Blender's world; :class:`PreviewJob.warnings` says so
when the object has been moved.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.atomic import write_text_atomic
from ..core.camera import BlenderCameraParams, PinholeCamera, pinhole_from_blender_params, pose_from_blender_matrix
from ..core.errors import InputError, StageError
from ..gaussians.model import GaussianArrays, read_ply_arrays, sh_coeffs_for_degree, write_ply_arrays
from .splat_display import (ALPHA_ATTRIBUTE, COLOR_ATTRIBUTE, DISPLAY_MODIFIER, ROTATION_ATTRIBUTE,  # noqa: F401
                            SCALE_ATTRIBUTE, SPLAT_SIGMAS, display_attributes, quats_to_euler_xyz)
from .splat_display import new_display_group, splat_material as _splat_material

GAUSSIAN_TAG = "poi_gaussians"  # custom property marking a Gaussian object (value: SH degree)
PREVIEW_IMAGE_NAME = "PoI Gaussian preview"
PREVIEW_ERROR_PROP = "poi_gaussian_preview_error"  # scene custom property: the last preview's error ("" if none)
SPLAT_LIMIT = 200_000  # models with more Gaussians start in point display (splats are heavy in the viewport)
PACKAGE_ROOT = Path(__file__).resolve().parents[2]  # folder that holds the ``pipeline`` package


def _attribute_names(degree: int) -> list[str]:
    K = sh_coeffs_for_degree(degree)
    return ([f"f_dc_{i}" for i in range(3)] + [f"f_rest_{i}" for i in range(3 * (K - 1))] + ["opacity"]
            + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)])


def _columns(g: GaussianArrays) -> dict:
    N, K = g.num_gaussians, g.sh.shape[1]
    rest = g.sh[:, 1:].transpose(0, 2, 1).reshape(N, 3 * (K - 1))
    cols = {f"f_dc_{i}": g.sh[:, 0, i] for i in range(3)}
    cols.update({f"f_rest_{i}": rest[:, i] for i in range(rest.shape[1])})
    cols["opacity"] = g.opacity_logits
    cols.update({f"scale_{i}": g.log_scales[:, i] for i in range(3)})
    cols.update({f"rot_{i}": g.quats[:, i] for i in range(4)})
    return cols


def import_gaussians(path, name: str | None = None, collection=None, *, splats: bool | None = None):
    """Read a Gaussian ``.ply`` (InputError on bad files) and link it as a new object; returns it.
    ``splats``: splat display (default below :data:`SPLAT_LIMIT` Gaussians; always with native
    splats) or point display."""
    import bpy

    from . import gaussians_native as native

    path = Path(path)
    g = read_ply_arrays(path)  # fails before anything is created
    name = name or path.stem
    radius = float(np.median(np.exp(g.log_scales.mean(axis=1)))) if g.num_gaussians else 0.01
    if native.has_native_splats():  # Blender 5.3+: its own splat point cloud, light at any size
        obj = bpy.data.objects.new(name, native.new_native_cloud(g, name))
        obj[GAUSSIAN_TAG] = int(g.sh_degree)
        obj["poi_source_ply"] = str(path)
        (collection or bpy.context.scene.collection).objects.link(obj)
        native.add_native_display(obj, point_radius=radius)
        set_display(obj, splats=True if splats is None else bool(splats))
        return obj
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(g.num_gaussians)
    mesh.vertices.foreach_set("co", np.ascontiguousarray(g.means, np.float32).ravel())
    for attr_name, values in _columns(g).items():
        attr = mesh.attributes.new(attr_name, "FLOAT", "POINT")
        attr.data.foreach_set("value", np.ascontiguousarray(values, np.float32))
    for attr_name, (kind, values) in display_attributes(g).items():
        attr = mesh.attributes.new(attr_name, kind, "POINT")
        key = {"FLOAT_COLOR": "color", "FLOAT_VECTOR": "vector"}.get(kind, "value")
        attr.data.foreach_set(key, np.ascontiguousarray(values, np.float32).ravel())
    try:
        col = mesh.attributes[COLOR_ATTRIBUTE]
        mesh.color_attributes.active_color = col
        mesh.color_attributes.render_color_index = mesh.color_attributes.active_color_index
    except (AttributeError, TypeError, KeyError):
        pass
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    obj[GAUSSIAN_TAG] = int(g.sh_degree)
    obj["poi_source_ply"] = str(path)
    (collection or bpy.context.scene.collection).objects.link(obj)
    _add_splat_display(obj, point_radius=radius)
    set_display(obj, splats=g.num_gaussians <= SPLAT_LIMIT if splats is None else bool(splats))
    return obj


# ---------------------------------------------------------------- the splat / point display

def _add_splat_display(obj, point_radius: float) -> None:
    """Geometry Nodes: splats (ico sphere instances scaled by ``poi_scale`` x Size x 2 sigma,
    rotated by ``poi_rotation``) where "Splats" is on, else points of ``point_radius`` x Size."""

    try:
        splat_mat = _splat_material(f"{obj.name} splats", instanced=True)
        point_mat = _splat_material(f"{obj.name} points", instanced=False)
        obj.data.materials.append(point_mat)
        ng, nodes, link, gin, gout = new_display_group(
            obj, "Show each Gaussian as a splat (its colour, opacity, size and orientation); off: one point per "
                 "Gaussian, light enough for large models")
        geo, splats, size = gin.outputs[0], gin.outputs[1], gin.outputs[2]

        def named(name, data_type):
            n = nodes.new("GeometryNodeInputNamedAttribute")
            n.data_type = data_type
            n.inputs["Name"].default_value = name
            return next(o for o in n.outputs if o.enabled and o.type in ("VECTOR", "VALUE"))

        ico = nodes.new("GeometryNodeMeshIcoSphere")
        ico.inputs["Radius"].default_value = 1.0
        ico.inputs["Subdivisions"].default_value = 2
        smooth = nodes.new("GeometryNodeSetShadeSmooth")
        link(ico.outputs["Mesh"], smooth.inputs["Geometry"])
        scale = nodes.new("ShaderNodeVectorMath")
        scale.operation = "SCALE"
        link(named(SCALE_ATTRIBUTE, "FLOAT_VECTOR"), scale.inputs[0])
        k = nodes.new("ShaderNodeMath")
        k.operation = "MULTIPLY"
        link(size, k.inputs[0])
        k.inputs[1].default_value = SPLAT_SIGMAS
        link(k.outputs[0], scale.inputs["Scale"])
        inst = nodes.new("GeometryNodeInstanceOnPoints")
        link(geo, inst.inputs["Points"])
        link(splats, inst.inputs["Selection"])
        link(smooth.outputs["Geometry"], inst.inputs["Instance"])
        link(named(ROTATION_ATTRIBUTE, "FLOAT_VECTOR"), inst.inputs["Rotation"])
        link(scale.outputs["Vector"], inst.inputs["Scale"])
        inst_mat = nodes.new("GeometryNodeSetMaterial")
        link(inst.outputs["Instances"], inst_mat.inputs["Geometry"])
        inst_mat.inputs["Material"].default_value = splat_mat
        not_splats = nodes.new("FunctionNodeBooleanMath")
        not_splats.operation = "NOT"
        link(splats, not_splats.inputs[0])
        radius = nodes.new("ShaderNodeMath")
        radius.operation = "MULTIPLY"
        link(size, radius.inputs[0])
        radius.inputs[1].default_value = max(point_radius, 1e-4)
        to_points = nodes.new("GeometryNodeMeshToPoints")
        link(geo, to_points.inputs["Mesh"])
        link(not_splats.outputs[0], to_points.inputs["Selection"])
        link(radius.outputs[0], to_points.inputs["Radius"])
        pts_mat = nodes.new("GeometryNodeSetMaterial")
        link(to_points.outputs["Points"], pts_mat.inputs["Geometry"])
        pts_mat.inputs["Material"].default_value = point_mat
        join = nodes.new("GeometryNodeJoinGeometry")
        link(pts_mat.outputs["Geometry"], join.inputs[0])
        link(inst_mat.outputs["Geometry"], join.inputs[0])
        link(join.outputs[0], gout.inputs[0])
        mod = obj.modifiers.new(DISPLAY_MODIFIER, "NODES")
        mod.node_group = ng
    except Exception as exc:  # display only; the data is already in place
        print(f"PoI: could not set up the splat display for {obj.name}: {exc}", file=sys.stderr)


def display_input_keys(obj) -> dict:
    """``{"Splats": key, "Size": key}``: the display modifier's input keys (``mod[key]``)."""
    mod = obj.modifiers.get(DISPLAY_MODIFIER) if obj is not None else None
    if mod is None or mod.node_group is None:
        return {}
    ng = mod.node_group
    if hasattr(ng, "interface"):
        socks = [i for i in ng.interface.items_tree if getattr(i, "in_out", "") == "INPUT"]
    else:
        socks = list(ng.inputs)
    return {s.name: s.identifier for s in socks if s.name in ("Splats", "Size")}


def display_input(obj, name: str):
    """``(owner, property path)`` of the display modifier's input ``name`` ("Splats" or "Size"),
    for ``layout.prop(owner, path)``: Blender 5.2 keeps modifier inputs in
    ``mod.properties.inputs.<id>.value``, earlier versions as the modifier's ID property ``mod[id]``.
    ``(None, "")`` when the object has no display modifier."""
    keys = display_input_keys(obj)
    if name not in keys:
        return None, ""
    mod = obj.modifiers[DISPLAY_MODIFIER]
    inputs = getattr(getattr(mod, "properties", None), "inputs", None)
    if inputs is not None and hasattr(inputs, keys[name]):
        return getattr(inputs, keys[name]), "value"
    return mod, f'["{keys[name]}"]'


def _get_input(obj, name: str):
    owner, path = display_input(obj, name)
    return owner.value if path == "value" else owner[path[2:-2]]


def _set_input(obj, name: str, value) -> None:
    owner, path = display_input(obj, name)
    if path == "value":
        owner.value = value
    else:
        owner[path[2:-2]] = value


def set_display(obj, *, splats: bool | None = None, size: float | None = None) -> None:
    """Switch a Gaussian object between splat and point display and/or set the size multiplier."""
    if len(display_input_keys(obj)) < 2:
        raise InputError(obj.name, f"has no {DISPLAY_MODIFIER!r} modifier (import the .ply again)")
    if size is not None and not size > 0:
        raise InputError(obj.name, f"display size must be > 0, not {size}")
    if splats is not None:
        _set_input(obj, "Splats", bool(splats))
    if size is not None:
        _set_input(obj, "Size", float(size))
    obj.update_tag()


def display_state(obj) -> tuple[bool, float]:
    """(splats on, size multiplier) of a Gaussian object's display."""
    return bool(_get_input(obj, "Splats")), float(_get_input(obj, "Size"))


def is_gaussian_object(obj) -> bool:
    """A mesh of the instanced-splat path or a native splat point cloud (5.3+) made by
    :func:`import_gaussians`."""
    return obj is not None and obj.type in ("MESH", "POINTCLOUD") and GAUSSIAN_TAG in obj.keys()


def num_gaussians(obj) -> int:
    """How many Gaussians a Gaussian object holds (mesh vertices or point-cloud points)."""
    return len(obj.data.points) if obj.type == "POINTCLOUD" else len(obj.data.vertices)


def arrays_from_object(obj) -> GaussianArrays:
    """The Gaussians stored on an object made by :func:`import_gaussians`."""
    if not is_gaussian_object(obj):
        raise InputError(getattr(obj, "name", None), "not a PoI Gaussian object (import a Gaussian .ply first)")
    if obj.type == "POINTCLOUD":
        from . import gaussians_native as native

        missing = native.missing_attributes(obj.data, int(obj[GAUSSIAN_TAG]))
        if missing:
            raise InputError(obj.name, f"missing Gaussian attributes: {', '.join(missing[:6])}")
        return native.arrays_from_native(obj.data, int(obj[GAUSSIAN_TAG]))
    mesh = obj.data
    N = len(mesh.vertices)
    degree = int(obj[GAUSSIAN_TAG])
    missing = [n for n in _attribute_names(degree) if n not in mesh.attributes]
    if missing:
        raise InputError(obj.name, f"missing Gaussian attributes: {', '.join(missing[:6])}")
    means = np.empty(N * 3, np.float32)
    mesh.vertices.foreach_get("co", means)

    def col(n):
        a = np.empty(N, np.float32)
        mesh.attributes[n].data.foreach_get("value", a)
        return a

    K = sh_coeffs_for_degree(degree)
    sh = np.empty((N, K, 3), np.float32)
    sh[:, 0] = np.stack([col(f"f_dc_{i}") for i in range(3)], 1)
    if K > 1:
        rest = np.stack([col(f"f_rest_{i}") for i in range(3 * (K - 1))], 1)
        sh[:, 1:] = rest.reshape(N, 3, K - 1).transpose(0, 2, 1)
    return GaussianArrays(
        means=means.reshape(N, 3),
        quats=np.stack([col(f"rot_{i}") for i in range(4)], 1),
        log_scales=np.stack([col(f"scale_{i}") for i in range(3)], 1),
        opacity_logits=col("opacity"),
        sh=sh,
    )


def camera_from_blender(cam_obj, scene) -> tuple[PinholeCamera, np.ndarray, np.ndarray]:
    """Pinhole camera and COLMAP world-to-camera pose Blender renders ``cam_obj`` with."""
    if cam_obj is None or cam_obj.type != "CAMERA":
        raise InputError(getattr(cam_obj, "name", None), "not a camera object (set an active scene camera)")
    data, r = cam_obj.data, scene.render
    if data.type != "PERSP":
        raise InputError(cam_obj.name, f"camera type {data.type} is not supported (perspective only)")
    params = BlenderCameraParams(
        lens=data.lens, sensor_width=data.sensor_width, sensor_fit=data.sensor_fit, shift_x=data.shift_x,
        shift_y=data.shift_y, resolution_x=r.resolution_x, resolution_y=r.resolution_y,
        pixel_aspect_x=r.pixel_aspect_x, pixel_aspect_y=r.pixel_aspect_y, sensor_height=data.sensor_height,
    )
    cam = pinhole_from_blender_params(params, r.resolution_percentage)
    R, t = pose_from_blender_matrix(np.array(cam_obj.matrix_world))
    return cam, R, t


def job_python(preferred: str = "") -> str:
    """Interpreter for background jobs: ``preferred``, else $POI_PYTHON, else this one if torch imports."""
    for candidate in (preferred, os.environ.get("POI_PYTHON", "")):
        if candidate:
            if not (os.path.isfile(candidate) and os.access(candidate, os.X_OK)):
                raise StageError(f"job Python {candidate!r} is not an executable file")
            return candidate
    try:
        import torch  # noqa: F401
    except ImportError:
        raise StageError("no job Python with torch: set it in the add-on preferences or $POI_PYTHON") from None
    return sys.executable


@dataclass
class PreviewJob:
    """A preview render running in a subprocess."""

    process: subprocess.Popen
    out_path: Path
    workdir: Path
    camera_name: str
    image_name: str = PREVIEW_IMAGE_NAME
    warnings: list = field(default_factory=list)
    object_name: str = ""

    def poll(self) -> bool:
        """True once the subprocess has ended."""
        return self.process.poll() is not None

    def wait(self, timeout: float | None = None) -> np.ndarray:
        """Wait for the render; returns RGBA float32 (H, W, 4) in [0, 1], top row first."""
        try:
            _, err = self.process.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.communicate()
            self.cleanup()
            raise StageError(f"preview render did not finish within {timeout} s") from None
        return self._result(err)

    def _result(self, err: str | None = None) -> np.ndarray:
        if err is None and self.process.stderr is not None:
            err = self.process.stderr.read()
        if self.process.returncode != 0 or not self.out_path.is_file():
            self.cleanup()
            lines = [ln for ln in (err or "").strip().splitlines() if ln.strip()]
            raise StageError(f"preview render failed (exit {self.process.returncode}): "
                             + (lines[-1].strip() if lines else "no message"))
        try:
            rgba = np.load(self.out_path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise StageError(f"{self.out_path}: unreadable preview ({exc})") from None
        if rgba.ndim != 3 or rgba.shape[2] != 4:
            raise StageError(f"{self.out_path}: preview has shape {rgba.shape}, not (H, W, 4)")
        return np.asarray(rgba, np.float32)

    def cleanup(self) -> None:
        shutil.rmtree(self.workdir, ignore_errors=True)


def pose_json(camera: PinholeCamera, R, t) -> str:
    """The pose file ``python -m pipeline.gaussians.render --pose-json`` reads (no number on argv)."""
    return json.dumps({
        "camera": {"width": int(camera.width), "height": int(camera.height), "fx": float(camera.fx),
                   "fy": float(camera.fy), "cx": float(camera.cx), "cy": float(camera.cy)},
        "R": np.asarray(R, dtype=float).reshape(3, 3).tolist(), "t": np.asarray(t, dtype=float).reshape(3).tolist()})


def start_preview(arrays: GaussianArrays, camera: PinholeCamera, R, t, *, python: str = "", background=(0, 0, 0),
                  camera_name: str = "", threads: int = 0) -> PreviewJob:
    """Write the Gaussians to a temporary .ply and start the render subprocess (bpy-free)."""
    exe = job_python(python)
    workdir = Path(tempfile.mkdtemp(prefix="poi_preview_"))
    ply = write_ply_arrays(workdir / "gaussians.ply", arrays)
    pose = write_text_atomic(workdir / "pose.json", pose_json(camera, R, t), durable=False)
    out = workdir / "preview.npy"
    cmd = [exe, "-m", "pipeline.gaussians.render", "--ply", str(ply), "--pose-json", str(pose), "--out", str(out),
           "--background", *map(repr, [float(b) for b in background]), "--threads", str(int(threads))]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(PACKAGE_ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    try:
        proc = subprocess.Popen(cmd, cwd=str(PACKAGE_ROOT), env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True)
    except OSError as exc:
        shutil.rmtree(workdir, ignore_errors=True)
        raise StageError(f"job Python {exe!r} did not start: {exc}") from None
    return PreviewJob(proc, out, workdir, camera_name)


def last_preview_error(scene) -> str:
    """The last preview's error on this scene ("" when it succeeded or none ran)."""
    return str(scene.get(PREVIEW_ERROR_PROP, "")) if scene is not None else ""


def _record(scene, error: str) -> None:
    try:
        scene[PREVIEW_ERROR_PROP] = error
    except (AttributeError, TypeError, ReferenceError):  # a scene removed meanwhile
        pass


def load_preview(job: PreviewJob, rgba: np.ndarray):
    """Put a finished preview into ``bpy.data.images`` and behind the camera; returns the Image."""
    import bpy

    H, W = rgba.shape[:2]
    img = bpy.data.images.get(job.image_name)
    if img is not None and tuple(img.size) != (W, H):
        bpy.data.images.remove(img)
        img = None
    if img is None:
        img = bpy.data.images.new(job.image_name, width=W, height=H, alpha=True)
    img.pixels.foreach_set(np.ascontiguousarray(rgba[::-1], np.float32).ravel())  # Blender rows start at the bottom
    img.update()
    try:
        img.pack()
    except RuntimeError:
        pass
    cam_obj = bpy.data.objects.get(job.camera_name)
    if cam_obj is not None and cam_obj.type == "CAMERA":
        cam = cam_obj.data
        bg = next((b for b in cam.background_images if b.image == img), None) or cam.background_images.new()
        bg.image = img
        bg.alpha = 1.0
        cam.show_background_images = True
    return img


def finish_preview(scene, job: PreviewJob):
    """Load an ended job's image and record the outcome on ``scene``; returns ``(image, message)``.
    Raises StageError (recorded as the scene's last preview error) when the job failed."""
    try:
        img = load_preview(job, job._result())
    except StageError as exc:
        _record(scene, str(exc))
        raise
    except Exception as exc:  # e.g. the image could not be made
        _record(scene, str(exc))
        raise StageError(f"preview could not be shown: {exc}") from None
    finally:
        job.cleanup()
    _record(scene, "")
    return img, f"preview of {job.object_name} through {job.camera_name} loaded as image {img.name!r}"


def _ui_report(level: str, message: str) -> None:
    """Show ``message`` in Blender's status bar and Info log from a timer (no operator of ours is
    running there): through the add-on's modal ``poi.report_message`` when it is registered."""
    import bpy

    windows = list(getattr(bpy.context.window_manager, "windows", []))
    if not windows or not hasattr(bpy.types, "POI_OT_report_message"):
        return
    try:
        with bpy.context.temp_override(window=windows[0]):
            bpy.ops.poi.report_message("INVOKE_DEFAULT", level=level, message=message)
    except (RuntimeError, AttributeError, TypeError):  # no temp_override before 3.2; reported on the console
        pass


def preview_through_camera(scene, gaussian_obj, camera_obj=None, *, python: str = "", wait: bool | None = None,
                           timeout: float | None = 600.0, on_done=None, timer: bool = True):
    """Render ``gaussian_obj`` at ``camera_obj`` (default: the scene camera) in a subprocess.

    ``wait`` (default: ``bpy.app.background``): block and return the RGBA array (H, W, 4);
    otherwise return the :class:`PreviewJob` and (``timer``) load the image from a timer when it
    ends, then call ``on_done(image_or_None, message)``. Either way a failure is kept on the scene
    (:func:`last_preview_error`); blocking, it raises StageError.
    """
    import bpy

    try:
        camera_obj = camera_obj or scene.camera
        camera, R, t = camera_from_blender(camera_obj, scene)
        arrays = arrays_from_object(gaussian_obj)
        if arrays.num_gaussians == 0:
            raise InputError(gaussian_obj.name, "the object has no Gaussians")
        job = start_preview(arrays, camera, R, t, python=python, camera_name=camera_obj.name)
    except Exception as exc:
        _record(scene, str(exc))
        raise
    job.object_name = gaussian_obj.name
    _record(scene, "")
    if not np.allclose(np.array(gaussian_obj.matrix_world), np.eye(4), atol=1e-6):
        job.warnings.append(f"{gaussian_obj.name}: object transform ignored (Gaussians shown in file coordinates)")
    if wait is None:
        wait = bool(bpy.app.background)
    if wait:
        try:
            rgba = job.wait(timeout)
            load_preview(job, rgba)
        except Exception as exc:
            _record(scene, str(exc))
            raise
        finally:
            job.cleanup()
        return rgba
    if not timer:
        return job
    scene_name = scene.name

    def _poll():
        if not job.poll():
            return 0.25
        sc = bpy.data.scenes.get(scene_name)
        try:
            img, msg = finish_preview(sc, job)
            _ui_report("INFO", msg)
        except Exception as exc:  # kept on the scene for the panel; never raise inside a timer
            img, msg = None, str(exc)
            print(f"PoI: {msg}", file=sys.stderr)
            _ui_report("ERROR", msg)
        if on_done is not None:
            on_done(img, msg)
        for window in getattr(bpy.context.window_manager, "windows", []):
            for area in window.screen.areas:
                area.tag_redraw()
        return None

    bpy.app.timers.register(_poll, first_interval=0.25)
    return job
