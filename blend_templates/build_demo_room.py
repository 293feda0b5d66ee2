"""Builds blend_templates/demo_room.blend, the embedded demo scene (a textured indoor room).

Run:  .venv/bin/python blend_templates/build_demo_room.py   (or blender -b -P this file)
tests/test_synthetic_scene.py checks that the committed file matches what this script builds.
"""
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import bpy  # noqa: E402

from pipeline.blender.demo_room import DEMO_ROOM_BLEND, build_room  # noqa: E402


def main(path=DEMO_ROOM_BLEND):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    build_room(bpy.context.scene)
    bpy.ops.wm.save_as_mainfile(filepath=str(path), compress=True)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
