"""Add-on preferences: where the background jobs' Python lives, and other machine settings."""
from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, StringProperty

from .common import schema_property, wrapped_label

# The add-on's module name: the package above ``addon`` (``bl_ext.<repo>.poi_filter`` as an extension).
ADDON_PACKAGE = __package__.rpartition(".")[0]


class PoIPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_PACKAGE

    python_executable: schema_property(
        StringProperty, "job.python",
        name="Job Python",
        suffix="; it needs PoI's packages (torch) for training and rendering",
        subtype="FILE_PATH",
    )
    device: EnumProperty(
        name="Device",
        items=[("auto", "Auto", "CUDA when available, else CPU"), ("cpu", "CPU", "Always the processor"),
               ("cuda", "CUDA", "The NVIDIA GPU (fails where there is none)")],
        default="auto",
        description="Where the background jobs compute (training, refiner)",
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
        problems = dependency_problems()
        box = layout.box()
        if not problems:
            box.label(text="Blender-side packages: all present (numpy, pycolmap)", icon="CHECKMARK")
        for line in problems:
            box.label(text=line, icon="ERROR")
        wrapped_label(box, context, "Training, rendering and reading EXR files run in the Job Python: a "
                                    "separate Python with PoI's packages (torch, OpenEXR), chosen above", icon="INFO",
                      boxed=True)


# Packages the add-on imports inside Blender's process: numpy comes with Blender 4.2+, pycolmap as
# a wheel bundled in the platform's extension zip (scripts/build_extension.py).
BLENDER_SIDE_PACKAGES = {
    "numpy": "bundled with Blender 4.2+; for Blender 3.4 install python3-numpy",
    "pycolmap": "bundled in the extension zip built for this platform (scripts/build_extension.py)",
}


def dependency_problems() -> list:
    """One line per Blender-side package that is missing (checked without importing it)."""
    import importlib.util

    from . import missing_dependencies

    lines = []
    for name, where in BLENDER_SIDE_PACKAGES.items():
        try:
            found = importlib.util.find_spec(name) is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            lines.append(f"Missing Python package {name!r} ({where})")
    for name, modules in missing_dependencies.items():
        if name not in BLENDER_SIDE_PACKAGES:
            lines.append(f"Missing Python package {name!r}")
        lines.append(f"  Not loaded for lack of {name!r}: {', '.join(modules)}")
    return lines


def get_preferences(context=None):
    context = context or bpy.context
    addon = context.preferences.addons.get(ADDON_PACKAGE)
    return addon.preferences if addon is not None else None


def job_python_preference(context=None) -> str:
    """The 'Job Python' preference as an absolute path ('' when unset: the job finds one itself)."""
    prefs = get_preferences(context)
    return bpy.path.abspath(prefs.python_executable) if prefs is not None and prefs.python_executable else ""


classes = (PoIPreferences,)
