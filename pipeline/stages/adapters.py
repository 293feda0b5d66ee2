"""The Blender adapters two stages use, handed in by the entry points.

pipeline/blender/ ranks above the stages (tests/test_layout.py), so no stage imports it: the
capture stage's ``demo`` source renders the demo room with bpy, and the report stage saves the
workspace's ``scene.blend``. The entry points (the command line, the job process, the Ray task)
call :func:`pipeline.blender.adapters.install`, which fills :data:`ADAPTERS`; in a process that did
not, the demo source refuses to run, its inputs are the template alone, and no .blend is written.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable


@dataclass
class BlenderAdapters:
    # render(out_dir, SyntheticCaptureConfig) -> Capture: the demo room's capture (needs bpy)
    demo_render: Callable | None = None
    # files() -> list[Path]: the photographs the demo room's walls show (ImportError without bpy)
    demo_files: Callable | None = None
    # save(ws, source) -> Path | None: the workspace's scene.blend; None where this Python has no bpy
    save_blend: Callable | None = None


ADAPTERS = BlenderAdapters()


def install(**adapters: Callable) -> None:
    """Set the named adapters (the fields of :class:`BlenderAdapters`)."""
    for name, fn in adapters.items():
        if not hasattr(ADAPTERS, name):
            raise TypeError(f"no Blender adapter named {name!r}")
        setattr(ADAPTERS, name, fn)
