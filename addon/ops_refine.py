"""Refine UI: which diffusion refiner renders go through, its weights, its licence, and a check.

Settings live in ``scene.poi_refine``; the pipeline run reads them through :func:`refine_settings`
(the render job calls ``pipeline.views.refine.get_refiner`` with them). Downloads happen only when the
add-on preference allows them *and* Blender's online access is on.
"""
from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty

from ..pipeline.views import refine
from ..pipeline.core.errors import PoIError, StageError
from .common import SidebarPanel, report_poi_errors, schema_description, schema_property, wrapped_label
from .preferences import get_preferences


_BACKEND_ITEMS = [(b.name, b.label, b.description) for b in refine.available_refiners()]

MODEL_ITEMS = [
    ("nvidia/difix", "Difix", "nvidia/difix: single view"),
    ("nvidia/difix_ref", "Difix + reference", "nvidia/difix_ref: also attends to the nearest mapping image"),
    ("CUSTOM", "Local folder", "A folder with the same layout (vae, unet, text_encoder, tokenizer, scheduler)"),
]


class PoIRefineSettings(bpy.types.PropertyGroup):
    backend: schema_property(EnumProperty, "render.refiner", name="Refiner", items=_BACKEND_ITEMS,
                             description="What cleans the rendered novel views (their Refined EXR layer)")
    model: EnumProperty(name="Weights", items=MODEL_ITEMS, default="nvidia/difix_ref",
                        description=schema_description("render.refiner_model"))
    model_folder: StringProperty(name="Folder", subtype="DIR_PATH", default="",
                                 description="Local folder with Difix-layout weights")
    size_mode: EnumProperty(name="Size", default="pad", description="How a view is brought to the model's "
                            "input size (multiples of 8)", items=[
        ("pad", "Pad to x8", "Pad to the next multiple of 8 and crop back (native resolution)"),
        ("resize", "Resize", "Resize to the inference size (multiples of 8) and back"),
    ])
    height: IntProperty(name="Height", min=8, default=576, step=8, subtype="PIXEL",
                        description="Resize: the model's input height (a multiple of 8)")
    width: IntProperty(name="Width", min=8, default=1024, step=8, subtype="PIXEL",
                       description="Resize: the model's input width (a multiple of 8)")
    batch_size: IntProperty(name="Batch", min=1, default=4,
                            description="Views refined at once (more is faster and needs more memory)")
    fp16: BoolProperty(name="Half Precision on GPU", default=True,
                       description="Run the model in 16-bit floats on a GPU: faster, half the memory")
    licence_accepted: BoolProperty(
        name="I accept the licence",
        description="The Difix weights are for non-commercial research use only: tick to accept their licence",
        default=False)
    status: StringProperty(name="Status", default="", description="What the last Check Refiner found")
    # warp: colours from the nearest mapping photos through the Gaussian model's depth (docs/refine.md)
    warp_k: schema_property(IntProperty, "refiner_options.warp.k", name="Photos", soft_max=16)
    warp_tolerance: schema_property(FloatProperty, "refiner_options.warp.depth_tolerance", name="Depth Tolerance",
                                    above=0.001, soft_max=1.0, subtype="FACTOR", short=True)
    warp_blend: schema_property(EnumProperty, "refiner_options.warp.blend", name="Blend", short=True, items=[
        ("angle", "By Angle", "Blend the photos that see the point, closer viewing angle weighs more"),
        ("best", "Best Photo", "Take the photo with the closest viewing angle"),
    ])

def online_access() -> bool:
    """Blender's 'Allow Online Access' (4.2+); older Blender has no such policy."""
    return bool(getattr(bpy.app, "online_access", True))


def refine_settings(context) -> dict:
    """Pipeline-side refiner settings from the scene and preferences (``render`` config keys).

    Raises StageError while the backend's licence is not accepted.
    """
    s = context.scene.poi_refine
    prefs = get_preferences(context)
    if s.backend == "none":
        return {"refiner": "none", "refiner_model": "", "refiner_options": {}}
    if s.backend == "warp":
        return {"refiner": "warp", "refiner_model": "",
                "refiner_options": {"k": s.warp_k, "depth_tolerance": round(s.warp_tolerance, 6),
                                    "blend": s.warp_blend}}
    if refine.refiner_backend(s.backend).licence and not s.licence_accepted:
        raise StageError(f"refiner {s.backend!r}: accept the weights' licence in the PoI > Refine panel first")
    model = s.model_folder if s.model == "CUSTOM" else s.model
    options = {
        "allow_download": bool(prefs is not None and prefs.allow_downloads and online_access()),
        "batch_size": s.batch_size,
        "size_mode": s.size_mode,
        "fp16": None if s.fp16 else False,
    }
    if s.size_mode == "resize":
        options["size"] = [s.height, s.width]
    if prefs is not None and prefs.device != "auto":
        options["device"] = prefs.device
    return {"refiner": s.backend, "refiner_model": bpy.path.abspath(model) if s.model == "CUSTOM" else model,
            "refiner_options": options}


class POI_OT_refine_check(bpy.types.Operator):
    """Check, in the job Python, that the refiner's packages and weights are present"""

    bl_idname = "poi.refine_check"
    bl_label = "Check Refiner"

    @report_poi_errors
    def execute(self, context):
        s = context.scene.poi_refine
        settings = refine_settings(context)
        prefs = get_preferences(context)
        try:
            st = refine.check_refiner_in_job_python(
                settings["refiner"], settings["refiner_model"] or None,
                settings["refiner_options"].get("allow_download", False),
                prefs.python_executable if prefs is not None else "")
        except PoIError as exc:
            s.status = str(exc)  # shown in the panel; the decorator reports it
            raise
        s.status = st.summary()
        self.report({"INFO"} if st.ready else {"WARNING"}, s.status)
        return {"FINISHED"}


class POI_PT_refine(SidebarPanel, bpy.types.Panel):
    bl_label = "Refine"
    bl_idname = "POI_PT_refine"
    bl_order = 3

    def draw(self, context):
        layout = self.layout
        s = context.scene.poi_refine
        layout.prop(s, "backend")
        if s.backend == "none":
            return
        if s.backend == "warp":
            wrapped_label(layout, context, "Mapping photos warped through the Gaussian model's depth; runs on "
                                           "the CPU, no weights to download.", icon="INFO")
            layout.prop(s, "warp_k")
            layout.prop(s, "warp_tolerance")
            layout.prop(s, "warp_blend")
            return
        backend = refine.refiner_backend(s.backend)
        if backend.licence:
            box = layout.box()
            wrapped_label(box, context, backend.licence, icon="INFO", boxed=True)
            box.prop(s, "licence_accepted")
        layout.prop(s, "model")
        if s.model == "CUSTOM":
            layout.prop(s, "model_folder")
        row = layout.row(align=True)
        row.prop(s, "size_mode", expand=True)
        if s.size_mode == "resize":
            row = layout.row(align=True)
            row.prop(s, "height")
            row.prop(s, "width")
        layout.prop(s, "batch_size")
        layout.prop(s, "fp16")
        prefs = get_preferences(context)
        if prefs is not None and prefs.allow_downloads and not online_access():
            wrapped_label(layout, context, "Downloads are allowed in the add-on, but Blender's online access is "
                                           "off (Preferences > System > Network): only local weights are used.",
                          icon="ERROR")
        layout.operator(POI_OT_refine_check.bl_idname, icon="CHECKMARK")
        if s.status:
            wrapped_label(layout, context, s.status)


classes = (PoIRefineSettings, POI_OT_refine_check, POI_PT_refine)


def register_extra():
    bpy.types.Scene.poi_refine = PointerProperty(type=PoIRefineSettings,
                                                 name="PoI", description="PoI: how rendered novel views are refined")


def unregister_extra():
    del bpy.types.Scene.poi_refine
