"""Train UI: SCR training settings, Train / Cancel / Resume buttons, progress of the background job.

The job runs in a separate process (``pipeline.workspace.job``); its state lives in ``scene.poi_train`` and
is kept up to date by ``pipeline.blender.jobs`` (timer poll, reattach when a .blend is opened).
"""
from __future__ import annotations

import json
import os
import time

import bpy
from bpy.props import EnumProperty, IntProperty, PointerProperty, StringProperty

from ..pipeline.blender import jobs as blender_jobs
from .common import JobSlotProperties, SidebarPanel, report_poi_errors, schema_property, wrapped_label
from .preferences import get_preferences, job_python_preference

MODES = [
    ("base", "Base", "Mapping images only"),
    ("poi", "PoI", "Mapping images plus novel pixels kept by the PoI filter"),
    ("poa", "All novel pixels", "Mapping images plus every novel pixel (no filter)"),
    ("por", "Random novel pixels", "Mapping images plus random novel pixels, as many as PoI keeps"),
]

WAIT_ITEMS = [
    ("AUTO", "Auto", "Wait for the job under blender -b, run it in the background in the UI"),
    ("WAIT", "Wait", "Block until the job ends, printing progress"),
    ("DETACH", "Detach", "Return at once; the job keeps running"),
]


class PoITrainJob(JobSlotProperties, bpy.types.PropertyGroup):
    # Settings (the job state, written by pipeline.blender.jobs, comes from JobSlotProperties)
    workspace_dir: StringProperty(name="Workspace", description="Folder where the pipeline keeps every stage's output "
                                  "(Open Workspace loads it)", subtype="DIR_PATH", default="//poi_workspace")
    image_dir: StringProperty(name="Images", description="Folder of the capture's photos (default: the folder "
                              "recorded at import)", subtype="DIR_PATH", default="")
    gaussian_iterations: schema_property(IntProperty, "gaussians.iterations", name="3DGS Iterations",
                                         suffix=" (when no Gaussian model is imported)")
    jobs_dir: StringProperty(name="Jobs Folder", description="Each job of another kind (scripts: "
                             "poi.train_start(kind=..)) gets its own folder in here", subtype="DIR_PATH",
                             default="//poi_jobs")
    mode: schema_property(EnumProperty, "scr.mode", name="Mode", items=MODES,
                          description="Which pixels the scene coordinate regressor trains on")
    iterations: schema_property(IntProperty, "scr.iterations", name="Iterations",
                                prefix="Scene coordinate regression: ", short=True)
    seed: schema_property(IntProperty, "scr.seed", name="Seed", prefix="Scene coordinate regression: ")

def _slot(scene):
    return getattr(scene, "poi_train", None)


class POI_OT_train_start(bpy.types.Operator):
    bl_idname = "poi.train_start"
    bl_label = "Train"
    bl_description = ("Export the capture and novel cameras to the workspace, then render the novel views, train "
                      "the scene coordinate regressor with the PoI filter and localise the queries in a background "
                      "process (the same stages as pipeline/run.py)")

    kind: StringProperty(name="Job Kind", default="pipeline", options={"HIDDEN", "SKIP_SAVE"},
                         description="Which job to run (scripts): pipeline, or another registered job kind")
    params_json: StringProperty(name="Extra Parameters", description="JSON object merged into the job's parameters",
                                default="", options={"HIDDEN", "SKIP_SAVE"})
    wait: EnumProperty(name="Wait", default="AUTO", options={"SKIP_SAVE"}, items=WAIT_ITEMS,
                       description="Whether Blender waits for the job to end")

    @report_poi_errors
    def execute(self, context):
        if self.kind == "pipeline":
            return self._run_pipeline(context)
        return self._run_kind(context)

    def _run_pipeline(self, context):
        from ..pipeline.blender import pipeline_job as blender_pipeline

        from .ops_refine import refine_settings

        settings = context.scene.poi_train
        block = None if self.wait == "AUTO" else self.wait == "WAIT"
        workspace = bpy.path.abspath(settings.workspace_dir)
        render = refine_settings(context)  # the Refine panel's choice reaches the render stage (checked first)
        prefs = get_preferences(context)
        scr = {"mode": settings.mode, "iterations": settings.iterations, "seed": settings.seed}
        if prefs is not None and prefs.device != "auto":
            scr["device"] = prefs.device
        from ..pipeline.blender.novel_views import novel_camera_objects

        if settings.mode != "base" and not novel_camera_objects(context.scene):  # checked before anything is written
            self.report({"ERROR"}, "no novel cameras: sample or add some first (or choose mode Base)")
            return {"CANCELLED"}
        exported = blender_pipeline.export_scene_to_workspace(
            context.scene, workspace, image_dir=bpy.path.abspath(settings.image_dir) if settings.image_dir else "")
        cfg = blender_pipeline.pipeline_config(context.scene, {
            "scr": scr, "gaussians": {"iterations": settings.gaussian_iterations},
            "render": render,
            "job": {"python": job_python_preference(context)}})
        stages = blender_pipeline.RUN_STAGES if settings.mode != "base" else ("train", "evaluate")
        status = blender_pipeline.start_pipeline_job(context.scene, settings, workspace, cfg, stages=stages,
                                                     python_preference=job_python_preference(context), block=block)
        for w in exported["warnings"]:
            self.report({"WARNING"}, w)
        self.report({"ERROR"} if status.state == "failed" else {"INFO"}, status.summary())
        return {"FINISHED"}

    def _run_kind(self, context):
        settings = context.scene.poi_train
        params = {"config": {"mode": settings.mode, "iterations": settings.iterations, "seed": settings.seed}}
        prefs = get_preferences(context)
        if prefs is not None and prefs.device != "auto":
            params["config"]["device"] = prefs.device
        try:
            params.update(json.loads(self.params_json) if self.params_json else {})
        except json.JSONDecodeError as exc:
            self.report({"ERROR"}, f"extra parameters are not JSON: {exc}")
            return {"CANCELLED"}
        workdir = os.path.join(bpy.path.abspath(settings.jobs_dir), f"{self.kind}-{time.strftime('%Y%m%d-%H%M%S')}")
        block = None if self.wait == "AUTO" else self.wait == "WAIT"
        status = blender_jobs.start_scene_job(context.scene, settings, self.kind, params, workdir,
                                              job_python_preference(context), block=block)
        self.report({"ERROR"} if status.state == "failed" else {"INFO"}, status.summary())
        return {"FINISHED"}


class POI_OT_train_cancel(bpy.types.Operator):
    bl_idname = "poi.train_cancel"
    bl_label = "Cancel"
    bl_description = "Stop the training job; it saves a checkpoint that Resume continues from"

    @classmethod
    def poll(cls, context):
        return context.scene.poi_train.state in ("starting", "running")

    @report_poi_errors
    def execute(self, context):
        blender_jobs.cancel_scene_job(context.scene.poi_train)
        self.report({"INFO"}, "Cancel requested: the job stops at its next checkpoint")
        return {"FINISHED"}


class POI_OT_train_resume(bpy.types.Operator):
    bl_idname = "poi.train_resume"
    bl_label = "Resume"
    bl_description = "Continue the cancelled or failed job from its last checkpoint"

    wait: EnumProperty(name="Wait", default="AUTO", options={"SKIP_SAVE"}, items=WAIT_ITEMS,
                       description="Whether Blender waits for the job to end")

    @classmethod
    def poll(cls, context):
        return context.scene.poi_train.state in ("cancelled", "failed")

    @report_poi_errors
    def execute(self, context):
        block = None if self.wait == "AUTO" else self.wait == "WAIT"
        status = blender_jobs.resume_scene_job(context.scene, context.scene.poi_train,
                                               job_python_preference(context), block=block)
        self.report({"INFO"}, status.summary())
        return {"FINISHED"}


class POI_PT_train(SidebarPanel, bpy.types.Panel):
    bl_label = "Train"
    bl_idname = "POI_PT_train"
    bl_order = 4

    def draw(self, context):
        layout = self.layout
        job = context.scene.poi_train
        col = layout.column(align=True)  # labels above the fields: they fit the default sidebar width
        col.label(text="Workspace")
        col.prop(job, "workspace_dir", text="")
        col.label(text="Photos (empty: as imported)")
        col.prop(job, "image_dir", text="")
        col = layout.column(align=True)
        col.label(text="Mode")
        col.prop(job, "mode", text="")
        col = layout.column(align=True)
        col.prop(job, "gaussian_iterations", text="3DGS Iter.")
        col.prop(job, "iterations", text="SCR Iter.")
        col.prop(job, "seed")
        active = job.state in ("starting", "running")
        row = layout.row(align=True)
        row.enabled = not active
        row.operator(POI_OT_train_start.bl_idname, icon="PLAY")
        if job.state in ("cancelled", "failed"):
            row.operator(POI_OT_train_resume.bl_idname, icon="FILE_REFRESH")
        if not job.workdir:
            return
        box = layout.box()
        text = f"{job.state.capitalize()} {job.step}/{job.total}" if job.total else job.state.capitalize()
        if hasattr(box, "progress"):  # Blender 4.0+
            box.progress(factor=job.progress, type="BAR", text=text)
        else:
            box.label(text=f"{text} ({100 * job.progress:.0f}%)")
        if job.metrics_text:
            wrapped_label(box, context, job.metrics_text, boxed=True)
        if job.eta_text:
            box.label(text=job.eta_text, icon="TIME")
        if job.error:
            wrapped_label(box, context, job.error, icon="ERROR", boxed=True)
        elif job.message:
            wrapped_label(box, context, job.message, icon="INFO", boxed=True)
        if active:
            box.operator(POI_OT_train_cancel.bl_idname, icon="CANCEL")
        wrapped_label(box, context, bpy.path.basename(job.workdir.rstrip("/\\")) or job.workdir, icon="FILE_FOLDER",
                      boxed=True)


classes = (PoITrainJob, POI_OT_train_start, POI_OT_train_cancel, POI_OT_train_resume, POI_PT_train)


def register_extra():
    bpy.types.Scene.poi_train = PointerProperty(type=PoITrainJob,
                                                name="PoI", description="PoI: training settings and the training job")
    blender_jobs.register_slot(_slot)
    blender_jobs.register()
    try:  # the pipeline's result loader needs numpy, which Blender 3.4's Python may lack
        from ..pipeline.blender import pipeline_job as blender_pipeline

        blender_pipeline.register()
    except ImportError:
        pass


def unregister_extra():
    blender_jobs.unregister()
    blender_jobs.unregister_slot(_slot)
    del bpy.types.Scene.poi_train
