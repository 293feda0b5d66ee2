"""Blender adapter for Gaussian models: import a ``.ply`` as an object, preview it through a camera.

* :func:`import_gaussians` creates a point-cloud mesh (one vertex per Gaussian) carrying every
  splat value as a float point attribute named like the file property (``f_dc_0``, ``f_rest_7``,
  ``opacity``, ``scale_0``, ``rot_0`` ...), a colour attribute ``Col`` with the DC colour, and a
  Geometry Nodes modifier (Mesh to Points + a material reading ``Col``) so the splats show in the
  viewport. :func:`arrays_from_object` reads the attributes back (edits such as deleted points
  are respected).
* :func:`preview_through_camera` renders the object's Gaussians at a camera with the project's
  renderer in a subprocess of the job Python (preferences, ``$POI_PYTHON``, or this Python when
  torch imports), then loads the PNG as an Image and the camera's background image.
  With ``wait=True`` (default under ``blender -b``) it blocks and returns the RGBA array; in the UI
  it returns at once and a timer loads the result when the job ends.

The object's own transform is not applied: Gaussians are previewed in their file (COLMAP world)
coordinates, which the project keeps as Blender's world; :class:`PreviewJob.warnings` says so
when the object has been moved.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.camera import BlenderCameraParams, PinholeCamera, pinhole_from_blender_params, pose_from_blender_matrix
from ..core.errors import InputError, StageError
from ..gaussians.model import GaussianArrays, read_ply_arrays, sh_coeffs_for_degree, sh_dc_to_rgb, write_ply_arrays

GAUSSIAN_TAG = "poi_gaussians"  # custom property marking a Gaussian object (value: SH degree)
COLOR_ATTRIBUTE = "Col"
PREVIEW_IMAGE_NAME = "PoI Gaussian preview"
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


def import_gaussians(path, name: str | None = None, collection=None):
    """Read a Gaussian ``.ply`` (InputError on bad files) and link it as a new object; returns it."""
    import bpy

    path = Path(path)
    g = read_ply_arrays(path)  # fails before anything is created
    name = name or path.stem
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(g.num_gaussians)
    mesh.vertices.foreach_set("co", np.ascontiguousarray(g.means, np.float32).ravel())
    for attr_name, values in _columns(g).items():
        attr = mesh.attributes.new(attr_name, "FLOAT", "POINT")
        attr.data.foreach_set("value", np.ascontiguousarray(values, np.float32))
    rgba = np.ones((g.num_gaussians, 4), np.float32)
    rgba[:, :3] = sh_dc_to_rgb(g.sh[:, 0])
    col = mesh.attributes.new(COLOR_ATTRIBUTE, "FLOAT_COLOR", "POINT")
    col.data.foreach_set("color", rgba.ravel())
    try:
        mesh.color_attributes.active_color = col
        mesh.color_attributes.render_color_index = mesh.color_attributes.active_color_index
    except (AttributeError, TypeError):
        pass
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    obj[GAUSSIAN_TAG] = int(g.sh_degree)
    obj["poi_source_ply"] = str(path)
    (collection or bpy.context.scene.collection).objects.link(obj)
    scale = float(np.median(np.exp(g.log_scales.max(axis=1)))) if g.num_gaussians else 0.01
    _add_point_display(obj, radius=scale)
    return obj


def _add_point_display(obj, radius: float) -> None:
    """Geometry Nodes 'Mesh to Points' with a DC-colour material, so the splats are visible."""
    import bpy

    try:
        mat = bpy.data.materials.new(f"{obj.name} DC colour")
        mat.use_nodes = True
        nt = mat.node_tree
        attr = nt.nodes.new("ShaderNodeAttribute")
        attr.attribute_name = COLOR_ATTRIBUTE
        bsdf = next(n for n in nt.nodes if n.type == "BSDF_PRINCIPLED")
        nt.links.new(attr.outputs["Color"], bsdf.inputs["Base Color"])
        obj.data.materials.append(mat)
        ng = bpy.data.node_groups.new(f"{obj.name} points", "GeometryNodeTree")
        if hasattr(ng, "interface"):  # Blender 4.0+
            ng.interface.new_socket(name="Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
            ng.interface.new_socket(name="Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
        else:  # Blender 3.x
            ng.inputs.new("NodeSocketGeometry", "Geometry")
            ng.outputs.new("NodeSocketGeometry", "Geometry")
        gin = ng.nodes.new("NodeGroupInput")
        gout = ng.nodes.new("NodeGroupOutput")
        to_points = ng.nodes.new("GeometryNodeMeshToPoints")
        to_points.inputs["Radius"].default_value = max(radius, 1e-4)
        set_mat = ng.nodes.new("GeometryNodeSetMaterial")
        set_mat.inputs["Material"].default_value = mat
        ng.links.new(gin.outputs[0], to_points.inputs["Mesh"])
        ng.links.new(to_points.outputs["Points"], set_mat.inputs["Geometry"])
        ng.links.new(set_mat.outputs["Geometry"], gout.inputs[0])
        mod = obj.modifiers.new("PoI points", "NODES")
        mod.node_group = ng
    except Exception as exc:  # display only; the data is already in place
        print(f"PoI: could not set up the point display for {obj.name}: {exc}", file=sys.stderr)


def is_gaussian_object(obj) -> bool:
    return obj is not None and obj.type == "MESH" and GAUSSIAN_TAG in obj.keys()


def arrays_from_object(obj) -> GaussianArrays:
    """The Gaussians stored on an object made by :func:`import_gaussians`."""
    if not is_gaussian_object(obj):
        raise InputError(getattr(obj, "name", None), "not a PoI Gaussian object (import a Gaussian .ply first)")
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
    png_path: Path
    workdir: Path
    camera_name: str
    image_name: str = PREVIEW_IMAGE_NAME
    warnings: list = field(default_factory=list)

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
        if self.process.returncode != 0 or not self.png_path.is_file():
            self.cleanup()
            raise StageError(f"preview render failed (exit {self.process.returncode}): {(err or '').strip()[-800:]}")
        from PIL import Image

        with Image.open(self.png_path) as im:
            rgba = np.asarray(im.convert("RGBA"), dtype=np.float32) / 255.0
        return rgba

    def cleanup(self) -> None:
        shutil.rmtree(self.workdir, ignore_errors=True)


def start_preview(arrays: GaussianArrays, camera: PinholeCamera, R, t, *, python: str = "", background=(0, 0, 0),
                  camera_name: str = "", threads: int = 0) -> PreviewJob:
    """Write the Gaussians to a temporary .ply and start the render subprocess (bpy-free)."""
    exe = job_python(python)
    workdir = Path(tempfile.mkdtemp(prefix="poi_preview_"))
    ply = write_ply_arrays(workdir / "gaussians.ply", arrays)
    png = workdir / "preview.png"
    cmd = [exe, "-m", "pipeline.gaussians.render", "--ply", str(ply), "--out", str(png),
           "--camera", *map(repr, (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy)),
           "--R", *map(repr, np.asarray(R, dtype=float).ravel().tolist()),
           "--t", *map(repr, np.asarray(t, dtype=float).ravel().tolist()),
           "--background", *map(repr, [float(b) for b in background]), "--threads", str(int(threads))]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(PACKAGE_ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    proc = subprocess.Popen(cmd, cwd=str(PACKAGE_ROOT), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    return PreviewJob(proc, png, workdir, camera_name)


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


def preview_through_camera(scene, gaussian_obj, camera_obj=None, *, python: str = "", wait: bool | None = None,
                           timeout: float | None = 600.0, on_done=None):
    """Render ``gaussian_obj`` at ``camera_obj`` (default: the scene camera) in a subprocess.

    ``wait`` (default: ``bpy.app.background``): block and return the RGBA array (H, W, 4);
    otherwise return the :class:`PreviewJob` and load the image from a timer when it ends,
    then call ``on_done(image_or_None, message)``.
    """
    import bpy

    camera_obj = camera_obj or scene.camera
    camera, R, t = camera_from_blender(camera_obj, scene)
    arrays = arrays_from_object(gaussian_obj)
    if arrays.num_gaussians == 0:
        raise InputError(gaussian_obj.name, "the object has no Gaussians")
    job = start_preview(arrays, camera, R, t, python=python, camera_name=camera_obj.name)
    if not np.allclose(np.array(gaussian_obj.matrix_world), np.eye(4), atol=1e-6):
        job.warnings.append(f"{gaussian_obj.name}: object transform ignored (Gaussians shown in file coordinates)")
    if wait is None:
        wait = bool(bpy.app.background)
    if wait:
        try:
            rgba = job.wait(timeout)
            load_preview(job, rgba)
            return rgba
        finally:
            job.cleanup()

    def _poll():
        if not job.poll():
            return 0.25
        try:
            img = load_preview(job, job._result())
            msg = f"preview of {gaussian_obj.name} through {camera_obj.name} loaded as image {img.name!r}"
        except Exception as exc:  # report in the UI, never raise inside a timer
            img, msg = None, str(exc)
        finally:
            job.cleanup()
        if on_done is not None:
            on_done(img, msg)
        return None

    bpy.app.timers.register(_poll, first_interval=0.25)
    return job
