"""Blender adapter: the "PoI Inspect" compositor node group and a compositor set-up for view EXRs.

Blender 5.0+: compositor trees are ``scene.compositing_node_group``, Group Output instead of
Composite, ``ShaderNodeMath``/``ShaderNodeMix`` instead of the old compositor nodes; the group comes
from the committed template (a 5.0 file). Older Blender (4.2-4.5, and 3.4 as a legacy add-on) has
the older API (``scene.use_nodes`` + ``scene.node_tree``, Composite node, ``CompositorNodeMath`` /
``MixRGB`` / ``MapRange`` / ``ValToRGB``): there the same group is built in code
(:func:`build_legacy_inspect_group`). ``bpy`` is imported inside the functions, so this module
imports anywhere. The OpenEXR module is never imported inside Blender's process (the pip build
clashes with Blender's own OpenEXR library and crashes Blender): summaries run in the job Python.

The node group is built by :func:`build_inspect_group`; ``blend_templates/build_templates.py``
saves it into ``blend_templates/poi_inspect.blend``, which the add-on appends on demand
(:func:`open_exr_in_compositor`). :func:`describe_node_tree` gives a structural description
(nodes, types, key values, links) to compare the committed template with what the code builds.
"""
from __future__ import annotations

from pathlib import Path

from ..core.errors import InputError, StageError

INSPECT_GROUP_NAME = "PoI Inspect"
VIEW_TREE_NAME = "PoI Inspect View"
TEMPLATE_PATH = Path(__file__).resolve().parents[2] / "blend_templates" / "poi_inspect.blend"
MIN_BLENDER = (5, 0, 0)  # the template and the new compositor API; older Blender: the legacy path
LEGACY_MIN_BLENDER = (3, 4, 0)

# Outputs of the group, in order; the first is the default view.
VIEWS = ("Overlay", "Depth View", "Error Heat Map", "Rejected")
# Image-node passes (EXR layers) wired to the group's inputs of the same name.
PASS_INPUTS = {"Image": "Image", "POI": "POI", "Depth": "Depth", "ReprojError": "ReprojError"}

OVERLAY_COLOUR = (1.0, 0.0, 1.0, 1.0)  # magenta: rejected pixels
NO_ERROR_COLOUR = (0.05, 0.05, 0.05, 1.0)  # pixels never evaluated (NaN reprojection error)
# Heat map of the reprojection error over [0, Error Max]: blue, cyan, green, yellow, red.
HEAT_RAMP = (
    (0.0, (0.0, 0.0, 1.0, 1.0)),
    (0.25, (0.0, 1.0, 1.0, 1.0)),
    (0.5, (0.0, 1.0, 0.0, 1.0)),
    (0.75, (1.0, 1.0, 0.0, 1.0)),
    (1.0, (1.0, 0.0, 0.0, 1.0)),
)

# (name, socket type, default, min, max, description)
_GROUP_INPUTS = (
    ("Image", "NodeSocketColor", (0.0, 0.0, 0.0, 1.0), None, None, "Beauty (EXR Combined pass)"),
    ("POI", "NodeSocketFloat", 1.0, 0.0, 1.0, "PoI mask: 1 kept, 0 rejected"),
    ("Depth", "NodeSocketFloat", 0.0, None, None, "Camera z in metres"),
    ("ReprojError", "NodeSocketFloat", 0.0, None, None, "Reprojection error in pixels (NaN: not evaluated)"),
    ("Overlay Colour", "NodeSocketColor", OVERLAY_COLOUR, None, None, "Colour of rejected pixels"),
    ("Overlay Opacity", "NodeSocketFloat", 1.0, 0.0, 1.0, "How strongly rejected pixels are tinted"),
    ("Depth Near", "NodeSocketFloat", 0.0, 0.0, None, "Depth shown black (metres)"),
    ("Depth Far", "NodeSocketFloat", 5.0, 0.0, None, "Depth shown white (metres)"),
    ("Error Max", "NodeSocketFloat", 10.0, 0.0, None, "Reprojection error shown red (pixels)"),
)
_GROUP_OUTPUTS = (
    ("Overlay", "NodeSocketColor", "Beauty with rejected pixels in the overlay colour"),
    ("Depth View", "NodeSocketColor", "Depth mapped from Near (black) to Far (white)"),
    ("Error Heat Map", "NodeSocketColor", "Reprojection error, blue (0) to red (Error Max); dark grey: not evaluated"),
    ("Rejected", "NodeSocketFloat", "1 where the PoI filter rejected the pixel"),
)


def _bpy(legacy_ok: bool = False):
    import bpy

    if legacy_ok and tuple(bpy.app.version) >= LEGACY_MIN_BLENDER:
        return bpy
    if tuple(bpy.app.version) < MIN_BLENDER:
        raise StageError(
            f"this PoI compositor function needs Blender {'.'.join(map(str, MIN_BLENDER[:2]))} or newer "
            f"(this is {bpy.app.version_string}); the EXR files themselves open in any compositor"
        )
    return bpy


def legacy_compositor() -> bool:
    """Whether this Blender has the compositor API before 5.0 (``scene.node_tree``)."""
    import bpy

    return tuple(bpy.app.version) < MIN_BLENDER


def _available(sockets) -> list:
    """The sockets a node shows (enabled and available)."""
    return [s for s in sockets if getattr(s, "enabled", True) and not getattr(s, "is_unavailable", False)]


def _socket(sockets, key: str):
    """A node socket by identifier, else by name among the available sockets."""
    for s in sockets:
        if s.identifier == key:
            return s
    for s in _available(sockets):
        if s.name == key:
            return s
    raise KeyError(key)


class _Nodes:
    """Node factories and socket lookups of the compositor API of Blender 5.0+ (shader nodes in
    compositor trees); :class:`_LegacyNodes` has those of older Blender. :func:`_wire_inspect_group`
    builds the one graph from either."""

    math_type = "ShaderNodeMath"
    ramp_type = "ShaderNodeValToRGB"

    def __init__(self, nodes):
        self.nodes = nodes

    def new(self, idname: str, node_name: str, location):
        node = self.nodes.new(idname)
        node.name = node.label = node_name
        node.location = location
        return node

    def math(self, node_name, operation, location, clamp=False):
        node = self.new(self.math_type, node_name, location)
        node.operation = operation
        node.use_clamp = clamp
        return node

    def mix(self, node_name, location):
        node = self.new("ShaderNodeMix", node_name, location)
        node.data_type = "RGBA"
        node.blend_type = "MIX"
        node.clamp_factor = True
        return node

    def mix_sockets(self, node):
        """(factor, A, B) inputs and the result output of a colour mix."""
        inputs = node.inputs
        return (_socket(inputs, "Factor_Float"), _socket(inputs, "A_Color"), _socket(inputs, "B_Color"),
                _socket(node.outputs, "Result_Color"))

    def map_range(self, node_name, location):
        node = self.new("ShaderNodeMapRange", node_name, location)
        node.data_type = "FLOAT"
        node.interpolation_type = "LINEAR"
        node.clamp = True
        return node

    def map_range_sockets(self, node):
        """(value, from min, from max, to min, to max) inputs and the result output of a map range."""
        return (*(_socket(node.inputs, key) for key in ("Value", "From Min", "From Max", "To Min", "To Max")),
                _socket(node.outputs, "Result"))


class _LegacyNodes(_Nodes):
    """The compositor nodes of Blender before 5.0 (3.4, 4.2-4.5)."""

    math_type = "CompositorNodeMath"
    ramp_type = "CompositorNodeValToRGB"

    def mix(self, node_name, location):
        node = self.new("CompositorNodeMixRGB", node_name, location)
        node.blend_type = "MIX"
        node.use_clamp = True
        return node

    def mix_sockets(self, node):
        return node.inputs[0], node.inputs[1], node.inputs[2], node.outputs[0]

    def map_range(self, node_name, location):
        node = self.new("CompositorNodeMapRange", node_name, location)
        node.use_clamp = True
        return node

    def map_range_sockets(self, node):
        return (*(node.inputs[key] for key in ("Value", "From Min", "From Max", "To Min", "To Max")),
                node.outputs[0])


def _new_inspect_group(bpy, name: str):
    """An empty compositor node group with the PoI Inspect interface (4.0+: ``group.interface``;
    3.x: ``group.inputs`` / ``group.outputs``, without descriptions)."""
    group = bpy.data.node_groups.new(name, "CompositorNodeTree")
    if hasattr(group, "description"):
        group.description = "PoI: beauty with rejected pixels overlaid, depth view, reprojection-error heat map"
    interface = getattr(group, "interface", None)
    for sock_name, sock_type, default, lo, hi, doc in _GROUP_INPUTS:
        item = (interface.new_socket(sock_name, in_out="INPUT", socket_type=sock_type, description=doc)
                if interface is not None else group.inputs.new(sock_type, sock_name))
        item.default_value = default
        if lo is not None:
            item.min_value = lo
        if hi is not None:
            item.max_value = hi
    for sock_name, sock_type, doc in _GROUP_OUTPUTS:
        if interface is not None:
            interface.new_socket(sock_name, in_out="OUTPUT", socket_type=sock_type, description=doc)
        else:
            group.outputs.new(sock_type, sock_name)
    return group


def _wire_inspect_group(group, kit: _Nodes):
    """Fill ``group`` with the PoI Inspect graph, nodes made by ``kit``; returns the group."""
    links = group.links
    gin = kit.new("NodeGroupInput", "Group Input", (-900, 0))
    gout = kit.new("NodeGroupOutput", "Group Output", (600, 0))

    # Overlay: factor = (1 - POI) * opacity; mix(beauty, overlay colour, factor).
    rejected = kit.math("Rejected", "SUBTRACT", (-600, 300), clamp=True)
    rejected.inputs[0].default_value = 1.0
    links.new(gin.outputs["POI"], rejected.inputs[1])
    factor = kit.math("Overlay Factor", "MULTIPLY", (-400, 300), clamp=True)
    links.new(rejected.outputs[0], factor.inputs[0])
    links.new(gin.outputs["Overlay Opacity"], factor.inputs[1])
    overlay = kit.mix("Overlay Mix", (-150, 300))
    fac, a, b, result = kit.mix_sockets(overlay)
    links.new(factor.outputs[0], fac)
    links.new(gin.outputs["Image"], a)
    links.new(gin.outputs["Overlay Colour"], b)
    links.new(result, gout.inputs["Overlay"])
    links.new(rejected.outputs[0], gout.inputs["Rejected"])

    # Depth view: (depth - near) / (far - near), clamped to [0, 1].
    depth = kit.map_range("Depth Range", (-400, 0))
    value, from_min, from_max, to_min, to_max, result = kit.map_range_sockets(depth)
    to_min.default_value, to_max.default_value = 0.0, 1.0
    links.new(gin.outputs["Depth"], value)
    links.new(gin.outputs["Depth Near"], from_min)
    links.new(gin.outputs["Depth Far"], from_max)
    links.new(result, gout.inputs["Depth View"])

    # Heat map. NaN (never evaluated) must not reach the mix: NaN * 0 is still NaN. MINIMUM
    # returns its finite operand when the first one is NaN, so the ramp sees a finite value, and
    # "Evaluated" (COMPARE x with x: 0 for NaN) picks the dark grey for those pixels.
    evaluated = kit.math("Evaluated", "COMPARE", (-600, -300))
    links.new(gin.outputs["ReprojError"], evaluated.inputs[0])
    links.new(gin.outputs["ReprojError"], evaluated.inputs[1])
    evaluated.inputs[2].default_value = 0.0
    finite = kit.math("Finite Error", "MINIMUM", (-600, -500))
    links.new(gin.outputs["ReprojError"], finite.inputs[0])
    links.new(gin.outputs["Error Max"], finite.inputs[1])
    error = kit.map_range("Error Range", (-400, -450))
    value, from_min, from_max, to_min, to_max, error_result = kit.map_range_sockets(error)
    to_min.default_value, to_max.default_value = 0.0, 1.0
    links.new(finite.outputs[0], value)
    from_min.default_value = 0.0
    links.new(gin.outputs["Error Max"], from_max)
    ramp = kit.new(kit.ramp_type, "Heat Ramp", (-200, -450))
    elements = ramp.color_ramp.elements
    while len(elements) < len(HEAT_RAMP):
        elements.new(0.5)
    for element, (position, colour) in zip(elements, HEAT_RAMP):
        element.position = position
        element.color = colour
    ramp.color_ramp.interpolation = "LINEAR"
    links.new(error_result, ramp.inputs[0])
    heat = kit.mix("Heat Mix", (100, -300))
    fac, a, b, result = kit.mix_sockets(heat)
    links.new(evaluated.outputs[0], fac)
    a.default_value = NO_ERROR_COLOUR
    links.new(ramp.outputs[0], b)
    links.new(result, gout.inputs["Error Heat Map"])
    return group


def build_inspect_group(name: str = INSPECT_GROUP_NAME):
    """Create the "PoI Inspect" compositor node group in ``bpy.data`` and return it.

    Inputs: Image, POI, Depth, ReprojError (the EXR passes) plus display settings; outputs:
    Overlay (beauty, rejected pixels in the overlay colour), Depth View, Error Heat Map, Rejected.
    """
    group = _new_inspect_group(_bpy(), name)
    return _wire_inspect_group(group, _Nodes(group.nodes))


def _value(v):
    if isinstance(v, float):
        return round(v, 6)
    if hasattr(v, "__len__") and not isinstance(v, str):
        return [_value(x) for x in v]
    return v


_NODE_PROPS = ("operation", "use_clamp", "data_type", "blend_type", "clamp_factor", "clamp",
               "interpolation_type", "clamp_result")


def describe_node_tree(tree) -> dict:
    """Structural description of a node tree: interface, nodes (type, key values), links.

    Unlinked input default values and colour-ramp stops are included; locations are not.
    """
    interface = []
    for item in tree.interface.items_tree:
        if getattr(item, "item_type", "SOCKET") != "SOCKET":
            continue
        entry = {"name": item.name, "in_out": item.in_out, "socket_type": item.socket_type}
        for prop in ("default_value", "min_value", "max_value"):
            if hasattr(item, prop):
                entry[prop] = _value(getattr(item, prop))
        interface.append(entry)
    nodes = {}
    for node in tree.nodes:
        entry = {"type": node.bl_idname}
        for prop in _NODE_PROPS:
            if hasattr(node, prop):
                entry[prop] = _value(getattr(node, prop))
        if getattr(node, "node_tree", None) is not None:
            entry["node_tree"] = node.node_tree.name
        defaults = {}
        for sock in node.inputs:
            if sock.is_linked or not sock.enabled or not hasattr(sock, "default_value"):
                continue
            defaults[sock.identifier] = _value(sock.default_value)
        entry["defaults"] = defaults
        if node.bl_idname == "ShaderNodeValToRGB":
            entry["ramp"] = [[_value(e.position), _value(e.color)] for e in node.color_ramp.elements]
            entry["ramp_interpolation"] = node.color_ramp.interpolation
        nodes[node.name] = entry
    links = sorted(
        [l.from_node.name, l.from_socket.identifier, l.to_node.name, l.to_socket.identifier] for l in tree.links
    )
    return {"name": tree.name, "type": tree.bl_idname, "interface": interface, "nodes": nodes, "links": links}


def describe_wiring(tree) -> dict:
    """What a node group computes, in terms both compositor APIs share (Blender 3.4 to 5.x).

    Nodes by name with their kind (math operation and clamp, mix, map range, colour-ramp stops);
    links with sockets named by their position among the node's available sockets (the group's
    own inputs and outputs by name); unlinked available inputs' default values by position. The
    5.0 group and the one built for older Blender describe alike when they compute the same.
    """
    def kind(node):
        idname = node.bl_idname
        if idname in ("NodeGroupInput", "NodeGroupOutput"):
            return idname
        if idname.endswith("Math"):
            return ["math", node.operation, bool(node.use_clamp)]
        if idname.endswith(("Mix", "MixRGB")):
            return ["mix", node.blend_type]
        if idname.endswith("MapRange"):
            return ["map_range"]
        if idname.endswith("ValToRGB"):
            return ["ramp", node.color_ramp.interpolation,
                    [[_value(e.position), _value(list(e.color))] for e in node.color_ramp.elements]]
        return [idname]

    def end(node, socket, sockets):
        if node.bl_idname in ("NodeGroupInput", "NodeGroupOutput"):
            return socket.name
        return [s.as_pointer() for s in _available(sockets)].index(socket.as_pointer())

    nodes = {}
    for node in tree.nodes:
        defaults = {i: _value(s.default_value) for i, s in enumerate(_available(node.inputs))
                    if not s.is_linked and hasattr(s, "default_value")}
        nodes[node.name] = {"kind": kind(node), "defaults": defaults}
    links = sorted([l.from_node.name, end(l.from_node, l.from_socket, l.from_node.outputs),
                    l.to_node.name, end(l.to_node, l.to_socket, l.to_node.inputs)] for l in tree.links)
    if getattr(tree, "interface", None) is not None:
        items = [(i, i.in_out) for i in tree.interface.items_tree if getattr(i, "item_type", "SOCKET") == "SOCKET"]
    else:  # before 4.0
        items = [(i, "INPUT") for i in tree.inputs] + [(i, "OUTPUT") for i in tree.outputs]
    interface = [[item.name, in_out, *(_value(getattr(item, prop, None))
                                       for prop in ("default_value", "min_value", "max_value"))]
                 for item, in_out in sorted(items, key=lambda pair: pair[1] != "INPUT")]  # inputs first
    return {"interface": interface, "nodes": nodes, "links": [[str(x) for x in link] for link in links]}


def save_template(path=TEMPLATE_PATH) -> Path:
    """Build the node group and write it (only it) into a compressed .blend; returns the path."""
    from ..core.atomic import atomic_path

    bpy = _bpy()
    path = Path(path)
    old = bpy.data.node_groups.get(INSPECT_GROUP_NAME)
    if old is not None:
        bpy.data.node_groups.remove(old)
    group = build_inspect_group()
    group.use_fake_user = True
    with atomic_path(path, suffix=".blend") as tmp:
        bpy.data.libraries.write(str(tmp), {group}, fake_user=True, compress=True)
    return path


def load_inspect_group(template_path=TEMPLATE_PATH):
    """The "PoI Inspect" group: already in the file, else appended from the template .blend
    (Blender 5.0+) or built in code (older Blender, which cannot read the 5.0 template)."""
    bpy = _bpy(legacy_ok=True)
    group = bpy.data.node_groups.get(INSPECT_GROUP_NAME)
    if group is not None and group.library is None:
        return group
    if legacy_compositor():
        return build_legacy_inspect_group()
    template_path = Path(template_path)
    if not template_path.is_file():
        raise InputError(template_path, "compositor template not found (run blend_templates/build_templates.py)")
    with bpy.data.libraries.load(str(template_path), link=False) as (src, dst):
        if INSPECT_GROUP_NAME not in src.node_groups:
            raise InputError(template_path, f"has no node group {INSPECT_GROUP_NAME!r}")
        dst.node_groups = [INSPECT_GROUP_NAME]
    return dst.node_groups[0]


EXR_MAGIC = b"\x76\x2f\x31\x01"


def _check_exr_file(path: Path) -> None:
    """bpy- and OpenEXR-free check that ``path`` is an EXR file (Blender's Python has no OpenEXR)."""
    if not path.is_file():
        raise InputError(path, "EXR file not found")
    with open(path, "rb") as f:
        if f.read(4) != EXR_MAGIC:
            raise InputError(path, "not an OpenEXR file")


def open_exr_in_compositor(exr_path, *, scene=None, view: str = "Overlay", template_path=TEMPLATE_PATH):
    """Show a view EXR through "PoI Inspect" in the scene's compositor; returns the compositor tree.

    The scene's compositor tree becomes "PoI Inspect View": an Image node with the EXR, the group
    (appended from the template on demand) and the chosen ``view`` (one of ``VIEWS``) at the
    Group Output and a Viewer (the editor's backdrop). Layers missing from the file leave the
    group's defaults (e.g. POI = 1). On error the scene's compositor is left as it was.
    Before Blender 5.0 the scene's own ``node_tree`` is used (Composite + Viewer nodes).
    """
    bpy = _bpy(legacy_ok=True)
    exr_path = Path(exr_path)
    _check_exr_file(exr_path)
    if view not in VIEWS:
        raise ValueError(f"view must be one of {VIEWS}, not {view!r}")
    scene = scene or bpy.context.scene
    try:
        image = bpy.data.images.load(str(exr_path), check_existing=True)
    except RuntimeError as exc:
        raise InputError(exr_path, f"Blender cannot load it ({exc})") from None
    image.reload()  # pick up a file rewritten by add_layers
    group = load_inspect_group(template_path)
    if legacy_compositor():
        return _open_legacy(scene, image, group, view, exr_path)

    tree = bpy.data.node_groups.new(VIEW_TREE_NAME, "CompositorNodeTree")
    try:
        _fill_view_tree(tree, image, group, view, exr_path)
    except BaseException:
        bpy.data.node_groups.remove(tree)
        raise
    old = bpy.data.node_groups.get(VIEW_TREE_NAME)
    if old is not None and old != tree and old.bl_idname == "CompositorNodeTree":
        if scene.compositing_node_group == old:
            scene.compositing_node_group = None
        if old.users == 0:
            bpy.data.node_groups.remove(old)
    tree.name = VIEW_TREE_NAME
    scene.compositing_node_group = tree
    return tree


def _add_exr_and_group(tree, image, group, exr_path: Path):
    """An Image node with the view EXR wired into a "PoI Inspect" group node; returns the group node."""
    image_node = tree.nodes.new("CompositorNodeImage")
    image_node.name = image_node.label = "PoI EXR"
    image_node.image = image
    image_node.location = (-400, 0)
    passes = {s.name: s for s in image_node.outputs if s.enabled}
    beauty = passes.get("Combined") or passes.get("Image")
    if beauty is None:
        raise InputError(exr_path, "has no beauty (R, G, B) layer for the compositor")
    group_node = tree.nodes.new("CompositorNodeGroup")
    group_node.name = "PoI Inspect"
    group_node.node_tree = group
    group_node.location = (0, 0)
    tree.links.new(beauty, group_node.inputs["Image"])
    for pass_name, input_name in PASS_INPUTS.items():
        if pass_name != "Image" and pass_name in passes:
            tree.links.new(passes[pass_name], group_node.inputs[input_name])
    return group_node


def _show(tree, socket, output_type: str, output_name: str) -> None:
    """``socket`` at the tree's output node (``output_type``) and at a Viewer (the editor's backdrop)."""
    for idname, node_name, location in ((output_type, output_name, (300, 0)), ("CompositorNodeViewer", "Viewer", (300, -200))):
        node = tree.nodes.new(idname)
        node.name = node_name
        node.location = location
        tree.links.new(socket, node.inputs[0])


def _fill_view_tree(tree, image, group, view: str, exr_path: Path) -> None:
    tree.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
    group_node = _add_exr_and_group(tree, image, group, exr_path)
    _show(tree, group_node.outputs[view], "NodeGroupOutput", "Group Output")


def _in_blender() -> bool:
    """Whether this process is Blender (binary or bpy module): then OpenEXR must not be imported."""
    import sys

    return "bpy" in sys.modules


def summarise_exr(exr_path, python_preference: str = "") -> str:
    """``exr_io.inspect_exr`` of a file. Inside Blender's process (whatever is on ``sys.path``) it
    runs ``python -m pipeline.io.exr inspect`` in the job Python (add-on preference,
    ``$POI_PYTHON``, a ``.venv`` beside the add-on, else Blender's Python in a subprocess): the pip
    OpenEXR module loaded beside Blender's own OpenEXR crashes Blender."""
    exr_path = Path(exr_path)
    _check_exr_file(exr_path)
    if not _in_blender():
        try:
            from ..io.exr import inspect_exr
        except ImportError:
            pass
        else:
            return inspect_exr(exr_path)
    import subprocess

    from ..workspace.job import find_job_python

    root = Path(__file__).resolve().parents[2]
    python = find_job_python(python_preference, addon_dir=root, module="OpenEXR")
    proc = subprocess.run([python, "-m", "pipeline.io.exr", "inspect", str(exr_path)],
                          cwd=str(root), stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        problem = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else f"exit status {proc.returncode}"
        raise InputError(None, problem.removeprefix("error: "))
    return proc.stdout.strip()


def exr_size(path) -> tuple[int, int]:
    """``(width, height)`` of an EXR from its header's dataWindow (part 0), without OpenEXR."""
    import struct

    with open(path, "rb") as f:
        data = f.read(1 << 20)
    if data[:4] != EXR_MAGIC:
        raise InputError(path, "not an OpenEXR file")
    pos = 8
    while pos < len(data) and data[pos] != 0:
        end = data.index(b"\0", pos)
        name = data[pos:end].decode("latin-1")
        end2 = data.index(b"\0", end + 1)
        size = struct.unpack_from("<i", data, end2 + 1)[0]
        value = end2 + 5
        if name == "dataWindow":
            x0, y0, x1, y1 = struct.unpack_from("<4i", data, value)
            return x1 - x0 + 1, y1 - y0 + 1
        pos = value + size
    raise InputError(path, "EXR header has no dataWindow")


def render_inspect_png(exr_path, png_path, *, view: str = "Overlay", scene=None, template_path=TEMPLATE_PATH) -> Path:
    """Render the compositor result for one view EXR to an 8-bit sRGB PNG at the EXR's size.

    Sets up the compositor with :func:`open_exr_in_compositor`, then renders a tiny Cycles frame
    (1 sample; the compositor output replaces it). View transform "Standard": PNG values are the
    sRGB encoding of the compositor's linear output.
    """
    bpy = _bpy()
    W, H = exr_size(exr_path)
    scene = scene or bpy.context.scene
    open_exr_in_compositor(exr_path, scene=scene, view=view, template_path=template_path)
    if scene.camera is None:
        cam = bpy.data.objects.new("PoI Inspect Camera", bpy.data.cameras.new("PoI Inspect Camera"))
        scene.collection.objects.link(cam)
        scene.camera = cam
    render = scene.render
    render.engine = "CYCLES"
    scene.cycles.samples = 1
    scene.cycles.use_denoising = False
    render.resolution_x, render.resolution_y, render.resolution_percentage = W, H, 100
    render.use_compositing = True
    render.dither_intensity = 0.0  # exact 8-bit values
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    settings = render.image_settings
    settings.file_format = "PNG"
    settings.color_mode = "RGB"
    settings.color_depth = "8"
    png_path = Path(png_path)
    render.filepath = str(png_path)
    render.use_file_extension = False
    bpy.ops.render.render(write_still=True, scene=scene.name)
    if not png_path.is_file():
        raise StageError(f"{png_path}: Blender rendered no image")
    return png_path


# ---------------------------------------------------------------- Blender before 5.0

def build_legacy_inspect_group(name: str = INSPECT_GROUP_NAME):
    """The "PoI Inspect" group with the compositor nodes of Blender before 5.0: the same graph as
    :func:`build_inspect_group` (:func:`describe_wiring` of the two is equal; tested under 3.4)."""
    group = _new_inspect_group(_bpy(legacy_ok=True), name)
    return _wire_inspect_group(group, _LegacyNodes(group.nodes))


def _open_legacy(scene, image, group, view: str, exr_path: Path):
    """Blender before 5.0: the scene's own compositor tree shows ``view`` (Composite + Viewer)."""
    scene.use_nodes = True
    tree = scene.node_tree
    for node in list(tree.nodes):
        tree.nodes.remove(node)
    group_node = _add_exr_and_group(tree, image, group, exr_path)
    _show(tree, group_node.outputs[view], "CompositorNodeComposite", "Composite")
    return tree


# ---------------------------------------------------------------- the compositor in the UI

def _view_tree(scene):
    """The scene's compositor tree when it is a PoI view tree (5.0+: the group; before: node_tree)."""
    if legacy_compositor():
        tree = getattr(scene, "node_tree", None)
    else:
        tree = getattr(scene, "compositing_node_group", None)
    if tree is None or "PoI Inspect" not in tree.nodes or "PoI EXR" not in tree.nodes:
        return None
    return tree


def set_compositor_view(scene, view: str) -> bool:
    """Show ``view`` (one of ``VIEWS``) of the EXR already open in the scene's compositor, by
    relinking the group's output; False when the compositor holds no PoI view tree."""
    if view not in VIEWS:
        raise ValueError(f"view must be one of {VIEWS}, not {view!r}")
    tree = _view_tree(scene)
    if tree is None:
        return False
    socket = tree.nodes["PoI Inspect"].outputs[view]
    for node in tree.nodes:
        if node.bl_idname in ("NodeGroupOutput", "CompositorNodeComposite", "CompositorNodeViewer"):
            tree.links.new(socket, node.inputs[0])
    return True


COMPOSITING_WORKSPACE = "Compositing"


def _compositor_areas(screen):
    return [a for a in screen.areas if a.type == "NODE_EDITOR"
            and getattr(a.spaces.active, "tree_type", "") == "CompositorNodeTree"]


def show_compositor(window=None, image_size=None) -> str:
    """Bring the compositor into view in ``window`` (the context's, else the first): switch to the
    Compositing workspace, or where the file has none, turn the window's largest area that is not
    a 3D view into a compositor editor. Its node editors show the scene's tree with the backdrop,
    zoomed so that an image of ``image_size`` (width, height) fits the editor.
    Returns the workspace's name ("" without a window, e.g. in a background script)."""
    import bpy

    window = window or bpy.context.window or next(iter(bpy.context.window_manager.windows), None)
    if window is None:
        return ""
    workspace = bpy.data.workspaces.get(COMPOSITING_WORKSPACE)
    if workspace is not None and workspace.screens:
        if window.workspace != workspace:
            window.workspace = workspace
        screen = workspace.screens[0]
    else:
        workspace, screen = window.workspace, window.screen
        if not _compositor_areas(screen):
            others = [a for a in screen.areas if a.type != "VIEW_3D"] or list(screen.areas)
            area = max(others, key=lambda a: a.width * a.height)
            area.type = "NODE_EDITOR"
            area.spaces.active.tree_type = "CompositorNodeTree"
    for area in screen.areas:
        if area.type != "NODE_EDITOR":
            continue
        space = area.spaces.active
        space.tree_type = "CompositorNodeTree"
        if hasattr(space, "show_backdrop"):
            space.show_backdrop = True
        if image_size and min(image_size) > 0 and hasattr(space, "backdrop_zoom"):
            zoom = 0.8 * min(area.width / image_size[0], area.height / image_size[1])
            space.backdrop_zoom = min(max(zoom, 0.05), 10.0)
        if hasattr(space, "pin"):
            space.pin = False  # follow the scene's compositor tree
        area.tag_redraw()
    return workspace.name
