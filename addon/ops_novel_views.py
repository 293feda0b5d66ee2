"""Novel Views UI: strategy, count and bounds; sample / clear / add; step through and preview;
coverage; export as a COLMAP model. Settings live in ``scene.poi_novel_views``.

Neighbourhood sampling is numpy-only and runs in the operator; Fisher sampling needs torch and runs
as a background job (``pipeline.blender.jobs``), whose result loader fills the collection.
"""
from __future__ import annotations

import math
import os
import time

import bpy
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, FloatVectorProperty, IntProperty, PointerProperty,
                       StringProperty)

from .common import JobSlotProperties, SidebarPanel, output_folder, report_poi_errors, schema_property, wrapped_label
from .preferences import job_python_preference

FISHER_JOB_KIND = "fisher_views"  # pipeline.blender.novel_views.FISHER_JOB_KIND


def _bnv():
    """The Blender adapter, imported on use: it needs numpy, which Blender 3.4's system Python may lack."""
    from ..pipeline.blender import novel_views as blender_novel_views

    return blender_novel_views


def _bnv_or_report(operator):
    try:
        return _bnv()
    except ImportError as exc:
        operator.report({"ERROR"}, f"novel views need the Python package {exc.name!r} in Blender's Python")
        return None

STRATEGY_ITEMS = [
    ("auto", "Auto", "Picked from the mapping cameras: Fisher for a sparse set (with a Gaussian model), Gaps for "
                     "a path with gaps, Neighbourhood otherwise"),
    ("neighbourhood", "Neighbourhood", "Dense captures: interpolate between neighbouring poses and perturb"),
    ("gaps", "Gaps", "Captures with holes in their path: fill the longest jumps between consecutive cameras "
                     "(name order)"),
    ("gaps+neighbourhood", "Gaps + Neighbourhood", "Half the views in the gaps of the path, half around the "
                                                   "cameras"),
    ("fisher", "Fisher (FisherRF)", "Sparse captures: pick views of highest expected information gain "
                                    "(needs a Gaussian model; runs as a background job)"),
]


class PoINovelViews(JobSlotProperties, bpy.types.PropertyGroup):
    # every novel.* setting: default, range and tooltip from the config schema (as run.py samples)
    strategy: schema_property(EnumProperty, "novel.strategy", name="Strategy", items=STRATEGY_ITEMS,
                              description="How the novel cameras are placed")
    count: schema_property(IntProperty, "novel.count", name="Count", suffix=", locked cameras included")
    seed: schema_property(IntProperty, "novel.seed", name="Seed", suffix=": the same seed gives the same cameras")
    neighbours: schema_property(IntProperty, "novel.neighbours", name="Neighbours", short=True)
    gap_factor: schema_property(FloatProperty, "novel.gap_factor", name="Gap Factor", above=0.01)
    max_translation: schema_property(FloatProperty, "novel.max_translation", name="Max Offset", subtype="DISTANCE",
                                     unit="LENGTH")
    # an angle in Blender's way (radians inside, degrees shown); max_rotation_deg below for the pipeline
    max_rotation: schema_property(FloatProperty, "novel.max_rotation_deg", name="Max Turn", scale=math.pi / 180,
                                  subtype="ANGLE", unit="ROTATION")
    margin: schema_property(FloatProperty, "novel.margin", name="Margin", subtype="DISTANCE", unit="LENGTH",
                            short=True)
    use_box: BoolProperty(name="Custom Box", description="Keep cameras inside the box below instead", default=False)
    box_min: FloatVectorProperty(name="Box Min", size=3, subtype="XYZ", unit="LENGTH", default=(-1.0, -1.0, -1.0),
                                 description="Lowest corner of the box the novel cameras stay in")
    box_max: FloatVectorProperty(name="Box Max", size=3, subtype="XYZ", unit="LENGTH", default=(1.0, 1.0, 1.0),
                                 description="Highest corner of the box the novel cameras stay in")
    min_distance: schema_property(FloatProperty, "novel.min_distance", name="Min Distance", subtype="DISTANCE",
                                  unit="LENGTH", short=True)
    min_coverage: schema_property(FloatProperty, "novel.min_coverage", name="Min Coverage", subtype="FACTOR",
                                  short=True)
    candidates: schema_property(IntProperty, "novel.candidates", name="Candidates")
    model_path: StringProperty(name="Gaussian Model", description="Fisher: trained 3DGS .ply", subtype="FILE_PATH")
    jobs_dir: StringProperty(name="Jobs Folder", subtype="DIR_PATH", default="//poi_jobs",
                             description="Fisher: each sampling job gets its own folder in here")
    export_dir: StringProperty(name="Export Folder", subtype="DIR_PATH", default="//novel_colmap",
                               description="Folder Export COLMAP writes the novel cameras to ('//': beside the "
                                           ".blend file)")
    # The job state (Fisher sampling), written by pipeline.blender.jobs, comes from JobSlotProperties

    @property
    def max_rotation_deg(self) -> float:
        return round(math.degrees(self.max_rotation), 4)

    def sampling_settings(self):
        from ..pipeline.views.sampling import SamplingSettings

        box = (tuple(self.box_min), tuple(self.box_max)) if self.use_box else (None, None)
        return SamplingSettings(strategy=self.strategy, count=self.count, seed=self.seed, neighbours=self.neighbours,
                                max_translation=self.max_translation, max_rotation_deg=self.max_rotation_deg,
                                margin=self.margin, box_min=box[0], box_max=box[1], min_distance=self.min_distance,
                                min_coverage=self.min_coverage, candidates=self.candidates,
                                gap_factor=self.gap_factor)


def _slot(scene):
    return getattr(scene, "poi_novel_views", None)


def _look_through(context):
    for area in getattr(context.screen, "areas", ()) if context.screen else ():
        if area.type == "VIEW_3D":
            area.spaces.active.region_3d.view_perspective = "CAMERA"
            area.tag_redraw()


class POI_OT_novel_sample(bpy.types.Operator):
    bl_idname = "poi.novel_sample"
    bl_label = "Sample Novel Cameras"
    bl_description = "Replace the unlocked cameras of 'PoI Novel Cameras' with newly sampled ones"
    bl_options = {"REGISTER", "UNDO"}

    @report_poi_errors
    def execute(self, context):
        bnv = _bnv_or_report(self)
        if bnv is None:
            return {"CANCELLED"}
        props = context.scene.poi_novel_views
        settings, why = bnv.resolve_auto_strategy(context.scene, props.sampling_settings(),
                                                  bpy.path.abspath(props.model_path))
        if why:
            self.report({"INFO"}, f"Auto: {settings.strategy} ({why})")
        if settings.strategy == "fisher":
            workdir = os.path.join(bpy.path.abspath(props.jobs_dir), f"fisher-{time.strftime('%Y%m%d-%H%M%S')}")
            status = bnv.start_fisher_job(context.scene, props, settings, bpy.path.abspath(props.model_path),
                                          workdir, job_python_preference(context))
            self.report({"ERROR"} if status.state == "failed" else {"INFO"}, status.summary())
            return {"FINISHED"}
        cams = bnv.sample_novel_cameras(context.scene, settings)
        self.report({"INFO"}, f"{len(cams)} novel cameras sampled into {bnv.NOVEL_COLLECTION!r}")
        return {"FINISHED"}


class POI_OT_novel_clear(bpy.types.Operator):
    bl_idname = "poi.novel_clear"
    bl_label = "Clear"
    bl_description = "Delete the novel cameras (locked ones too unless 'Keep Locked')"
    bl_options = {"REGISTER", "UNDO"}

    keep_locked: BoolProperty(name="Keep Locked", default=False,
                              description="Delete only the unlocked novel cameras (Lock keeps chosen ones)")

    def execute(self, context):
        bnv = _bnv_or_report(self)
        if bnv is None:
            return {"CANCELLED"}
        n = bnv.clear_novel_cameras(context.scene, keep_locked=self.keep_locked)
        self.report({"INFO"}, f"{n} novel cameras deleted")
        return {"FINISHED"}


class POI_OT_novel_add(bpy.types.Operator):
    bl_idname = "poi.novel_add"
    bl_label = "Add Camera Here"
    bl_description = "Add a novel camera at the current viewport view (intrinsics of the scene camera)"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        bnv = _bnv_or_report(self)
        if bnv is None:
            return {"CANCELLED"}
        rv3d = getattr(context, "region_data", None) or getattr(context.space_data, "region_3d", None)
        if rv3d is not None:
            matrix = rv3d.view_matrix.inverted()
        elif context.scene.camera is not None:
            matrix = context.scene.camera.matrix_world
        else:
            self.report({"ERROR"}, "no 3D view or scene camera to place the novel camera at")
            return {"CANCELLED"}
        obj = bnv.add_novel_camera(context.scene, matrix, like=context.scene.camera)
        self.report({"INFO"}, f"added novel camera {obj.name!r}")
        return {"FINISHED"}


class POI_OT_novel_lock(bpy.types.Operator):
    bl_idname = "poi.novel_lock"
    bl_label = "Lock Selected"
    bl_description = "Keep the selected novel cameras when re-sampling (toggle)"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        bnv = _bnv_or_report(self)
        if bnv is None:
            return {"CANCELLED"}
        novel = {o.name for o in bnv.novel_camera_objects(context.scene)}
        chosen = [o for o in context.selected_objects if o.name in novel]
        if not chosen:
            self.report({"WARNING"}, "select novel cameras first")
            return {"CANCELLED"}
        lock = not all(bnv.is_locked(o) for o in chosen)
        for o in chosen:
            o[bnv.LOCK_KEY] = lock
        self.report({"INFO"}, f"{len(chosen)} novel cameras {'locked' if lock else 'unlocked'}")
        return {"FINISHED"}


class POI_OT_novel_step(bpy.types.Operator):
    bl_idname = "poi.novel_step"
    bl_label = "Next Novel Camera"
    bl_description = "Look through the next (or previous) novel camera and show its Gaussian render"

    step: IntProperty(name="Step", default=1, description="How many cameras on: 1 the next, -1 the previous")

    @report_poi_errors
    def execute(self, context):
        bnv = _bnv_or_report(self)
        if bnv is None:
            return {"CANCELLED"}
        obj = bnv.step_novel_camera(context.scene, self.step)
        shown = bnv.preview_gaussian_render(context.scene, obj, job_python_preference(context))
        _look_through(context)
        self.report({"INFO"}, f"{obj.name}" + ("" if shown is not None else " (no Gaussian preview available)"))
        return {"FINISHED"}


class POI_OT_novel_coverage(bpy.types.Operator):
    bl_idname = "poi.novel_coverage"
    bl_label = "Update Coverage"
    bl_description = "Write 'observations_with_novel' on the point cloud: observations plus novel cameras seeing each point"

    @report_poi_errors
    def execute(self, context):
        bnv = _bnv_or_report(self)
        if bnv is None:
            return {"CANCELLED"}
        counts = bnv.update_coverage(context.scene)
        self.report({"INFO"}, f"{bnv.COVERAGE_ATTRIBUTE}: {int((counts == 0).sum())} of {len(counts)} points unseen")
        return {"FINISHED"}


class POI_OT_novel_export(bpy.types.Operator):
    bl_idname = "poi.novel_export"
    bl_label = "Export COLMAP"
    bl_description = "Write the novel cameras as a COLMAP model"

    binary: BoolProperty(name="Binary", default=True, description="Write .bin files (else .txt)")
    directory: StringProperty(name="Folder", subtype="DIR_PATH", options={"SKIP_SAVE"},
                              description="Folder to write the model to (empty: the panel's Export Folder)")

    def invoke(self, context, event):
        export_dir = context.scene.poi_novel_views.export_dir
        if self.directory or not (export_dir.startswith("//") and not bpy.data.filepath):
            return self.execute(context)
        # the Export Folder is relative to a .blend file never saved: ask where to write instead
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    @report_poi_errors
    def execute(self, context):
        bnv = _bnv_or_report(self)
        if bnv is None:
            return {"CANCELLED"}
        props = context.scene.poi_novel_views
        folder = output_folder(self.directory or props.export_dir, "novel cameras' COLMAP model")
        if self.directory:
            props.export_dir = self.directory  # the next export goes there too
        path = bnv.export_novel_colmap(context.scene, folder, binary=self.binary)
        self.report({"INFO"}, f"novel cameras written to {path}")
        return {"FINISHED"}


class POI_PT_novel_views(SidebarPanel, bpy.types.Panel):
    bl_label = "Novel Views"
    bl_idname = "POI_PT_novel_views"
    bl_order = 2

    def draw(self, context):
        layout = self.layout
        props = context.scene.poi_novel_views
        col = layout.column(align=True)  # labels above or inside fields: they fit the default width
        col.label(text="Strategy")
        col.prop(props, "strategy", text="")
        col = layout.column(align=True)
        col.prop(props, "count")
        col.prop(props, "seed")
        if props.strategy in ("fisher", "auto"):
            col.label(text="Gaussian Model (.ply)")
            col.prop(props, "model_path", text="")
            col.prop(props, "candidates")
            col.label(text="Jobs Folder")
            col.prop(props, "jobs_dir", text="")
        col = layout.column(align=True)
        if "gaps" in props.strategy or props.strategy == "auto":
            col.prop(props, "gap_factor")
        if props.strategy != "gaps":
            col.prop(props, "neighbours")
        col.prop(props, "max_translation")
        col.prop(props, "max_rotation")
        box = layout.box()
        box.label(text="Bounds")
        box.prop(props, "use_box")
        if props.use_box:
            box.prop(props, "box_min")
            box.prop(props, "box_max")
        else:
            box.prop(props, "margin")
        box.prop(props, "min_distance")
        box.prop(props, "min_coverage")
        row = layout.row(align=True)
        row.enabled = props.state not in ("starting", "running")
        row.operator(POI_OT_novel_sample.bl_idname, text="Sample", icon="OUTLINER_OB_CAMERA")
        row.operator(POI_OT_novel_clear.bl_idname, icon="TRASH")
        row = layout.row(align=True)
        row.operator(POI_OT_novel_add.bl_idname, text="Add Here", icon="ADD")
        row.operator(POI_OT_novel_lock.bl_idname, text="Lock", icon="LOCKED")
        row = layout.row(align=True)
        row.operator(POI_OT_novel_step.bl_idname, text="Previous", icon="TRIA_LEFT").step = -1
        row.operator(POI_OT_novel_step.bl_idname, text="Next", icon="TRIA_RIGHT").step = 1
        try:
            n = len(_bnv().novel_camera_objects(context.scene))
            layout.label(text=f"{n} novel cameras", icon="CAMERA_DATA")
        except ImportError as exc:
            layout.label(text=f"needs {exc.name} in Blender's Python", icon="ERROR")
        layout.operator(POI_OT_novel_coverage.bl_idname, icon="POINTCLOUD_DATA")
        col = layout.column(align=True)
        col.label(text="Export Folder")
        col.prop(props, "export_dir", text="")
        col.operator(POI_OT_novel_export.bl_idname, icon="EXPORT")
        if props.workdir:
            box = layout.box()
            text = f"{props.state.capitalize()} {props.step}/{props.total}" if props.total else props.state.capitalize()
            box.label(text=f"Fisher job: {text} ({100 * props.progress:.0f}%)")
            if props.error:
                wrapped_label(box, context, props.error, icon="ERROR", boxed=True)
            elif props.message:
                wrapped_label(box, context, props.message, icon="INFO", boxed=True)


classes = (PoINovelViews, POI_OT_novel_sample, POI_OT_novel_clear, POI_OT_novel_add, POI_OT_novel_lock,
           POI_OT_novel_step, POI_OT_novel_coverage, POI_OT_novel_export, POI_PT_novel_views)


def _load_fisher_result(scene, slot, status):
    return _bnv().load_fisher_result(scene, slot, status)


def register_extra():
    from ..pipeline.blender import jobs as blender_jobs

    bpy.types.Scene.poi_novel_views = PointerProperty(
        type=PoINovelViews, name="PoI", description="PoI: novel-view sampling settings and its job")
    blender_jobs.register_slot(_slot)
    blender_jobs.register_result_loader(FISHER_JOB_KIND, _load_fisher_result)
    blender_jobs.register()


def unregister_extra():
    from ..pipeline.blender import jobs as blender_jobs

    blender_jobs.unregister()
    blender_jobs.unregister_result_loader(FISHER_JOB_KIND)
    blender_jobs.unregister_slot(_slot)
    del bpy.types.Scene.poi_novel_views
