"""Builds blend_templates/demo_room.blend, the embedded demo scene (a photo-textured indoor room).

Run:  .venv/bin/python blend_templates/build_demo_room.py   (or blender -b -P this file, 5.0+)
tests/test_synthetic_scene.py checks that the committed file matches what this script builds.

The file holds the room's geometry, emission materials and image datablocks (names and sizes),
not the photographs' pixels: open_room() cuts those at run time from the CC0 HDRIs of the running
Blender (pipeline/blender/photo_textures.py), so nothing derived from them is committed.
"""
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import bpy  # noqa: E402

from pipeline.blender.demo_room import build_room  # noqa: E402
from pipeline.core.demo_capture import DEMO_ROOM_BLEND  # noqa: E402


def main(path=DEMO_ROOM_BLEND):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    build_room(bpy.context.scene)
    bpy.ops.wm.save_as_mainfile(filepath=str(path), compress=True)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
