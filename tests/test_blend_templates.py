"""The committed compositor template matches what blend_templates/build_templates.py builds, and
opens in the bpy module. Compared structurally (nodes, types, key values, links), not by bytes.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.blender import compositor as bc

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "blend_templates" / "build_templates.py"
TEMPLATE = ROOT / "blend_templates" / "poi_inspect.blend"


def describe_group_in(bpy, blend_path) -> dict:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    with bpy.data.libraries.load(str(blend_path), link=False) as (src, dst):
        assert bc.INSPECT_GROUP_NAME in src.node_groups, f"{blend_path} lacks {bc.INSPECT_GROUP_NAME!r}"
        dst.node_groups = [bc.INSPECT_GROUP_NAME]
    return bc.describe_node_tree(dst.node_groups[0])


def test_committed_template_matches_what_the_build_script_builds(fresh_bpy, tmp_path):
    built = tmp_path / "poi_inspect.blend"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--output", str(built)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert built.is_file()
    fresh = describe_group_in(fresh_bpy, built)
    committed = describe_group_in(fresh_bpy, TEMPLATE)
    assert committed == fresh, "blend_templates/poi_inspect.blend is stale: run blend_templates/build_templates.py"
    # And both equal what the code builds in this process.
    fresh_bpy.ops.wm.read_factory_settings(use_empty=True)
    assert bc.describe_node_tree(bc.build_inspect_group()) == committed


def test_template_holds_the_documented_group(fresh_bpy):
    desc = describe_group_in(fresh_bpy, TEMPLATE)
    outputs = [s["name"] for s in desc["interface"] if s["in_out"] == "OUTPUT"]
    inputs = {s["name"]: s for s in desc["interface"] if s["in_out"] == "INPUT"}
    assert outputs == list(bc.VIEWS)
    assert set(bc.PASS_INPUTS.values()) <= set(inputs)
    assert inputs["POI"]["default_value"] == 1.0  # a file without POI shows nothing rejected
    types = {n["type"] for n in desc["nodes"].values()}
    assert "CompositorNodeMath" not in types and "ShaderNodeMath" in types  # Blender 5.0 API
    ramp = desc["nodes"]["Heat Ramp"]["ramp"]
    assert [p for p, _ in ramp] == [p for p, _ in bc.HEAT_RAMP]


def test_template_opens_in_bpy_and_is_small(fresh_bpy):
    bpy = fresh_bpy
    assert TEMPLATE.stat().st_size < 200_000
    assert TEMPLATE.read_bytes()[:4] == b"\x28\xb5\x2f\xfd"  # zstd: saved compressed
    bpy.ops.wm.open_mainfile(filepath=str(TEMPLATE))
    group = bpy.data.node_groups[bc.INSPECT_GROUP_NAME]
    assert group.bl_idname == "CompositorNodeTree" and group.use_fake_user
    assert len(bpy.data.node_groups) == 1 and len(bpy.data.objects) == 0
    bpy.ops.wm.read_factory_settings(use_empty=True)


def test_load_inspect_group_reports_a_missing_template(fresh_bpy, tmp_path):
    from pipeline.core.errors import InputError

    with pytest.raises(InputError, match="compositor template not found") as exc:
        bc.load_inspect_group(tmp_path / "nowhere.blend")
    assert "nowhere.blend" in str(exc.value)


LEGACY_WIRING = """
import json, sys
sys.path.insert(0, {root!r})
from pipeline.blender import compositor as bc
print("WIRING " + json.dumps(bc.describe_wiring(bc.build_legacy_inspect_group())))
"""


def legacy_wiring(command: list) -> dict:
    proc = subprocess.run(command + [LEGACY_WIRING.format(root=str(ROOT))], capture_output=True, text=True, timeout=300)
    lines = [l for l in proc.stdout.splitlines() if l.startswith("WIRING ")]
    assert proc.returncode == 0 and lines, proc.stdout + proc.stderr
    return json.loads(lines[0].removeprefix("WIRING "))


def template_wiring(bpy) -> dict:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    with bpy.data.libraries.load(str(TEMPLATE), link=False) as (src, dst):
        dst.node_groups = [bc.INSPECT_GROUP_NAME]
    wiring = json.loads(json.dumps(bc.describe_wiring(dst.node_groups[0])))
    assert len(wiring["links"]) == 22 and "Heat Ramp" in wiring["nodes"]
    return wiring


@pytest.mark.blender_binary
def test_group_built_for_blender_34_computes_what_the_template_does(fresh_bpy):
    """Blender 3.4 (Debian's, the legacy add-on) cannot read the 5.0 template, so the add-on builds the
    group there from the older compositor nodes: the same nodes, maths, defaults and links."""
    blender = shutil.which("blender")
    if blender is None:
        pytest.fail("no `blender` executable on PATH (Debian's blender 3.4 is expected here)")
    legacy = legacy_wiring([blender, "-b", "--factory-startup", "--python-expr"])
    template = template_wiring(fresh_bpy)
    assert legacy["interface"] == template["interface"]
    assert legacy["nodes"] == template["nodes"]
    assert legacy["links"] == template["links"]


def test_group_built_for_blender_4x_computes_what_the_template_does(fresh_bpy):
    """The same under the bpy 4.x module (4.2-4.5 have the older compositor API too), named by
    $POI_BPY4_PYTHON as in tests/test_addon_artist.py."""
    python = os.environ.get("POI_BPY4_PYTHON", "")
    if not python or not os.path.isfile(python):
        pytest.skip("set $POI_BPY4_PYTHON to a Python with the bpy 4.x module to test the older compositor API")
    assert legacy_wiring([python, "-c"]) == template_wiring(fresh_bpy)
