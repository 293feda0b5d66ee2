"""UI for Gaussian models: import a 3DGS ``.ply``, preview the Gaussians through the scene camera.

The work is done by ``pipeline.blender.gaussians`` (``import_gaussians``,
``preview_through_camera``); the preview renders in a background job process.
"""
from __future__ import annotations

import bpy
from bpy.props import StringProperty

from ..pipeline.blender import gaussians as blender_gaussians
from .common import SidebarPanel, report_poi_errors
from .preferences import job_python_preference

try:
    from bpy_extras.io_utils import ImportHelper
except ImportError:  # pragma: no cover - every supported Blender has it
    ImportHelper = object


def _gaussian_object(context):
    obj = context.active_object
    if blender_gaussians.is_gaussian_object(obj):
        return obj
    return next((o for o in context.scene.objects if blender_gaussians.is_gaussian_object(o)), None)


class POI_OT_import_gaussians(bpy.types.Operator, ImportHelper):
    """Import a 3D Gaussian Splatting .ply (INRIA layout) as a point cloud with the splat attributes"""

    bl_idname = "poi.import_gaussians"
    bl_label = "Import Gaussians (.ply)"
    bl_options = {"REGISTER", "UNDO"}

    filename_ext = ".ply"
    filter_glob: StringProperty(default="*.ply", options={"HIDDEN"})
    filepath: StringProperty(name="File", subtype="FILE_PATH", default="")

    @report_poi_errors
    def execute(self, context):
        obj = blender_gaussians.import_gaussians(bpy.path.abspath(self.filepath))
        for o in context.view_layer.objects:
            o.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        self.report({"INFO"}, f"Imported {len(obj.data.vertices)} Gaussians (SH degree "
                              f"{obj[blender_gaussians.GAUSSIAN_TAG]}) as {obj.name!r}")
        return {"FINISHED"}


def preview_unavailable_reason(context) -> str:
    """Why Preview Through Camera is greyed out ("" when it can run)."""
    if _gaussian_object(context) is None:
        return "Needs a Gaussian model: Import"
    if context.scene.camera is None:
        return "Needs a scene camera"
    return ""


class POI_OT_preview_gaussians(bpy.types.Operator):
    """Render the Gaussians through the scene camera with PoI's renderer (background job) and show the image"""

    bl_idname = "poi.preview_gaussians"
    bl_label = "Preview Through Camera"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        reason = preview_unavailable_reason(context)
        if reason and hasattr(cls, "poll_message_set"):
            cls.poll_message_set(reason)
        return not reason

    @report_poi_errors
    def execute(self, context):
        obj = _gaussian_object(context)
        python = job_python_preference(context)

        def done(image, message):
            print(f"PoI: {message}")
            for window in getattr(bpy.context.window_manager, "windows", []):
                for area in window.screen.areas:
                    area.tag_redraw()

        result = blender_gaussians.preview_through_camera(context.scene, obj, python=python, on_done=done)
        warnings = getattr(result, "warnings", [])
        for w in warnings:
            self.report({"WARNING"}, w)
        if isinstance(result, blender_gaussians.PreviewJob):
            self.report({"INFO"}, f"Rendering {obj.name} through {context.scene.camera.name} in the background; "
                                  f"the image {result.image_name!r} appears when done")
        else:
            self.report({"INFO"}, f"Preview loaded as image {blender_gaussians.PREVIEW_IMAGE_NAME!r}")
        return {"FINISHED"}


class POI_PT_gaussians(SidebarPanel, bpy.types.Panel):
    bl_label = "Gaussians"
    bl_idname = "POI_PT_gaussians"
    bl_order = 1

    def draw(self, context):
        layout = self.layout
        layout.operator(POI_OT_import_gaussians.bl_idname, icon="IMPORT")
        obj = _gaussian_object(context)
        if obj is not None:
            layout.label(text=f"{len(obj.data.vertices)} Gaussians", icon="POINTCLOUD_DATA")
        layout.operator(POI_OT_preview_gaussians.bl_idname, icon="RENDER_STILL")
        reason = preview_unavailable_reason(context)
        if reason:
            layout.label(text=reason, icon="INFO")


def _menu_import(self, context):
    self.layout.operator(POI_OT_import_gaussians.bl_idname, text="Gaussian Splats (.ply)")


def register_extra():
    bpy.types.TOPBAR_MT_file_import.append(_menu_import)


def unregister_extra():
    bpy.types.TOPBAR_MT_file_import.remove(_menu_import)


classes = (POI_OT_import_gaussians, POI_OT_preview_gaussians, POI_PT_gaussians)
