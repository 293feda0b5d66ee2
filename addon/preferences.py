"""Add-on preferences: where the background jobs' Python lives, and other machine settings."""
from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, StringProperty

# The add-on's module name: the package above ``addon`` (``bl_ext.<repo>.poi_filter`` as an extension).
ADDON_PACKAGE = __package__.rpartition(".")[0]


class PoIPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_PACKAGE

    python_executable: StringProperty(
        name="Job Python",
        description=(
            "Python interpreter with torch, used for background jobs (training, rendering). "
            "Empty: $POI_PYTHON, then a .venv beside the add-on"
        ),
        subtype="FILE_PATH",
        default="",
    )
    device: EnumProperty(
        name="Device",
        items=[("auto", "Auto", "CUDA when available, else CPU"), ("cpu", "CPU", ""), ("cuda", "CUDA", "")],
        default="auto",
    )
    allow_downloads: BoolProperty(
        name="Allow model downloads",
        description="Let optional stages (e.g. diffusion refinement) download weights; also needs Blender's online access",
        default=False,
    )

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "python_executable")
        layout.prop(self, "device")
        layout.prop(self, "allow_downloads")


def get_preferences(context=None):
    context = context or bpy.context
    addon = context.preferences.addons.get(ADDON_PACKAGE)
    return addon.preferences if addon is not None else None


def job_python_preference(context=None) -> str:
    """The 'Job Python' preference as an absolute path ('' when unset: the job finds one itself)."""
    prefs = get_preferences(context)
    return bpy.path.abspath(prefs.python_executable) if prefs is not None and prefs.python_executable else ""


classes = (PoIPreferences,)
