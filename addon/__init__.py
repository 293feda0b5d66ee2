"""Blender UI of PoI: operators, panels, properties and preferences only.

Each ``ops_*`` module owns one stage's UI. It exposes ``classes`` (registered in order) and may
define ``register_extra()`` / ``unregister_extra()`` for properties and handlers. Operators gather
settings, call one ``pipeline`` function, and report; no algorithm lives here.
"""
from __future__ import annotations

import importlib

import bpy

# Order matters: preferences and shared properties first. The panels' order in the sidebar is
# their ``bl_order`` (the order of the work: Capture, Gaussians, Novel Views, Refine, Train, Results).
_MODULE_NAMES = (
    "preferences",
    "ops_colmap",
    "ops_gaussians",
    "ops_novel_views",
    "ops_refine",
    "ops_train",
    "ops_exr",
    "ops_workspace",
)

_registered: list = []
# Python packages a stage's UI needs that Blender's Python lacks: {package: [ui modules]}. The
# add-on preferences show them; that UI is left out instead of failing the whole add-on.
missing_dependencies: dict = {}


def _modules():
    missing_dependencies.clear()
    for name in _MODULE_NAMES:
        try:
            yield importlib.import_module(f".{name}", __package__)
        except ImportError as exc:
            missing = (getattr(exc, "name", None) or "").split(".")[0]
            if not missing or missing == __package__.split(".")[0] or missing in ("bl_ext",):
                raise  # our own code is broken: show it
            missing_dependencies.setdefault(missing, []).append(name)
            print(f"PoI: the {name} UI needs the Python package {missing!r}, which Blender's Python lacks")


def register():
    for module in _modules():
        for cls in getattr(module, "classes", ()):
            bpy.utils.register_class(cls)
            _registered.append(cls)
        extra = getattr(module, "register_extra", None)
        if extra is not None:
            extra()
        _registered.append(module)


def unregister():
    while _registered:
        item = _registered.pop()
        if isinstance(item, type):
            bpy.utils.unregister_class(item)
        else:
            extra = getattr(item, "unregister_extra", None)
            if extra is not None:
                extra()
