"""The Blender adapters the stages take (:mod:`pipeline.stages.adapters`): the demo room's render
and the workspace's .blend. Called by the entry points before they run a stage; bpy is imported
only when an adapter runs."""
from __future__ import annotations

from pathlib import Path

from ..stages.adapters import install as install_adapters
from . import have_bpy


def _demo_files() -> list[Path]:
    from .photo_textures import PhotoSource

    return PhotoSource().files()


def _save_blend(ws, source: str | None) -> Path | None:
    if not have_bpy():
        return None
    from .workspace import save_workspace_blend

    return save_workspace_blend(ws, source)


def install() -> None:
    """Hand the stages the demo room's renderer, its photographs and the .blend writer."""
    from .demo_room import render_synthetic_capture

    install_adapters(demo_render=render_synthetic_capture, demo_files=_demo_files, save_blend=_save_blend)
