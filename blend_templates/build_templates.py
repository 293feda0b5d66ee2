"""Build the compositor template ``blend_templates/poi_inspect.blend`` from code.

It holds one node group, "PoI Inspect" (beauty with rejected pixels overlaid, depth view,
reprojection-error heat map), built by ``pipeline.blender.compositor.build_inspect_group``; the
add-on appends it on demand ("Open in Compositor"). Rebuild after changing that function; the
test ``tests/test_blend_templates.py`` fails while the committed file differs from the code.

Run with the bpy module or Blender 5.0+:

    .venv/bin/python blend_templates/build_templates.py [--output FILE]
    blender -b -P blend_templates/build_templates.py -- [--output FILE]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import bpy  # noqa: E402

from pipeline.blender.compositor import TEMPLATE_PATH, save_template  # noqa: E402


def main(argv: list[str]) -> int:
    args = argv[argv.index("--") + 1:] if "--" in argv else argv[1:]
    parser = argparse.ArgumentParser(description="Build the PoI compositor template .blend")
    parser.add_argument("--output", default=str(TEMPLATE_PATH), help=f"default: {TEMPLATE_PATH}")
    opts = parser.parse_args(args)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    path = save_template(opts.output)
    print(f"wrote {path} ({path.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
