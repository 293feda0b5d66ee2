"""UI for Gaussian models: import a 3DGS ``.ply``, preview the Gaussians through the scene camera.

The work is done by ``pipeline.blender.gaussians`` (``import_gaussians``,
``preview_through_camera``); the preview renders in a background job process (the operator
waits for it modally in the UI and reports its outcome; the panel shows the last error). The
panel's Splats / Size fields (``Object.poi_gaussian_splats`` / ``poi_gaussian_size``) read and write
the display modifier's inputs.
"""
from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, StringProperty

from ..pipeline.blender import gaussians as blender_gaussians
from ..pipeline.core.errors import PoIError
from .common import SidebarPanel, report_poi_errors, wrapped_label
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
    filter_glob: StringProperty(default="*.ply", options={"HIDDEN"}, description="Files the file browser lists")
    filepath: StringProperty(name="File", subtype="FILE_PATH", default="",
                             description="The Gaussian model: a 3DGS .ply (INRIA layout)")

    @report_poi_errors
    def execute(self, context):
        obj = blender_gaussians.import_gaussians(bpy.path.abspath(self.filepath))
        for o in context.view_layer.objects:
            o.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        self.report({"INFO"}, f"Imported {blender_gaussians.num_gaussians(obj)} Gaussians (SH degree "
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
        modal = not bpy.app.background and context.window is not None
        result = blender_gaussians.preview_through_camera(context.scene, obj, python=python, wait=not modal,
                                                          timer=False)
        for w in getattr(result, "warnings", []):
            self.report({"WARNING"}, w)
        if not modal:
            self.report({"INFO"}, f"Preview loaded as image {blender_gaussians.PREVIEW_IMAGE_NAME!r}")
            return {"FINISHED"}
        self._job, self._scene = result, context.scene.name
        self._timer = context.window_manager.event_timer_add(0.25, window=context.window)
        context.window_manager.modal_handler_add(self)
        self.report({"INFO"}, f"Rendering {obj.name} through {context.scene.camera.name} in the background; "
                              f"the image {result.image_name!r} appears when done")
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type != "TIMER" or not self._job.poll():
            return {"PASS_THROUGH"}
        context.window_manager.event_timer_remove(self._timer)
        try:
            _, message = blender_gaussians.finish_preview(bpy.data.scenes.get(self._scene), self._job)
        except PoIError as exc:
            self.report({"ERROR"}, str(exc))
            status = {"CANCELLED"}
        else:
            self.report({"INFO"}, message)
            status = {"FINISHED"}
        for area in context.screen.areas if context.screen else []:
            area.tag_redraw()
        return status


class POI_OT_report_message(bpy.types.Operator):
    """Show a message of a PoI background job in the status bar and the Info log"""

    bl_idname = "poi.report_message"
    bl_label = "PoI Message"
    bl_options = {"INTERNAL"}

    level: EnumProperty(name="Level", description="How the message is shown",
                        items=[("INFO", "Info", "A plain message"), ("WARNING", "Warning", "A warning"),
                               ("ERROR", "Error", "An error")], default="INFO")
    message: StringProperty(name="Message", description="The text to show", default="")

    def execute(self, context):
        self.report({self.level}, self.message)
        return {"FINISHED"}

    def invoke(self, context, event):
        # reports of an operator that runs modally reach the status bar and the Info log (those of a
        # plain call from a timer go to the console only), so report from the first timer event
        if context.window is None:
            return self.execute(context)
        self._timer = context.window_manager.event_timer_add(0.01, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        context.window_manager.event_timer_remove(self._timer)
        return self.execute(context)


class POI_PT_gaussians(SidebarPanel, bpy.types.Panel):
    bl_label = "Gaussians"
    bl_idname = "POI_PT_gaussians"
    bl_order = 1

    def draw(self, context):
        layout = self.layout
        layout.operator(POI_OT_import_gaussians.bl_idname, icon="IMPORT")
        obj = _gaussian_object(context)
        if obj is not None:
            layout.label(text=f"{blender_gaussians.num_gaussians(obj)} Gaussians", icon="POINTCLOUD_DATA")
            if blender_gaussians.display_input_keys(obj):  # the display modifier's inputs, live in the viewport
                layout.prop(obj, "poi_gaussian_splats")
                layout.prop(obj, "poi_gaussian_size")
        layout.operator(POI_OT_preview_gaussians.bl_idname, icon="RENDER_STILL")
        reason = preview_unavailable_reason(context)
        if reason:
            wrapped_label(layout, context, reason, icon="INFO")
        error = blender_gaussians.last_preview_error(context.scene)
        if error:
            # the whole message, wrapped to the sidebar (a long one cut at 240 characters)
            wrapped_label(layout, context, error if len(error) <= 240 else error[:239] + "…", icon="ERROR")


def _menu_import(self, context):
    self.layout.operator(POI_OT_import_gaussians.bl_idname, text="Gaussian Splats (.ply)")


def _get_splats(obj):
    return bool(blender_gaussians.display_input_keys(obj)) and blender_gaussians.display_state(obj)[0]


def _set_splats(obj, value):
    if blender_gaussians.display_input_keys(obj):
        blender_gaussians.set_display(obj, splats=bool(value))


def _get_size(obj):
    return blender_gaussians.display_state(obj)[1] if blender_gaussians.display_input_keys(obj) else 1.0


def _set_size(obj, value):
    if blender_gaussians.display_input_keys(obj):
        blender_gaussians.set_display(obj, size=max(float(value), 0.01))


def register_extra():
    # stored nowhere but in the display modifier, so the panel and the modifier never disagree
    bpy.types.Object.poi_gaussian_splats = BoolProperty(
        name="Splats", get=_get_splats, set=_set_splats,
        description="Show each Gaussian as a splat with its colour, opacity, size and orientation "
                    "(Material Preview or Rendered shading); off: one point per Gaussian, light enough for large models")
    bpy.types.Object.poi_gaussian_size = FloatProperty(
        name="Size", get=_get_size, set=_set_size, min=0.01, soft_max=10.0,
        description="Scale factor on every splat's (or point's) size; 1 is the Gaussians' own size")
    bpy.types.TOPBAR_MT_file_import.append(_menu_import)


def unregister_extra():
    bpy.types.TOPBAR_MT_file_import.remove(_menu_import)
    del bpy.types.Object.poi_gaussian_size
    del bpy.types.Object.poi_gaussian_splats


classes = (POI_OT_import_gaussians, POI_OT_preview_gaussians, POI_OT_report_message, POI_PT_gaussians)
