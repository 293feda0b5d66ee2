"""The splat display's shared parts (bpy only inside functions): the point attributes computed from
a Gaussian model, the modifier's name, its sockets and the splat material. Both the instanced
splats of :mod:`pipeline.blender.gaussians` (Blender 3.4-5.2) and the native splat cloud of
:mod:`pipeline.blender.gaussians_native` (5.3+) use them."""
from __future__ import annotations

import numpy as np

from ..core.color import srgb_to_linear
from ..gaussians.model import GaussianArrays, sh_dc_to_rgb

COLOR_ATTRIBUTE = "Col"
DISPLAY_MODIFIER = "PoI Gaussian display"
SPLAT_SIGMAS = 2.0  # the splat mesh reaches this many standard deviations; alpha falls off to exp(-2) there
ALPHA_ATTRIBUTE, SCALE_ATTRIBUTE, ROTATION_ATTRIBUTE = "poi_alpha", "poi_scale", "poi_rotation"


def quats_to_euler_xyz(quats: np.ndarray) -> np.ndarray:
    """(N,4) quaternions ``w x y z`` (any norm) -> (N,3) Blender XYZ Euler angles (R = Rz Ry Rx)."""
    q = np.asarray(quats, np.float64)
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-30)
    w, x, y, z = q.T
    r00, r10 = 1 - 2 * (y * y + z * z), 2 * (x * y + w * z)
    r20, r21, r22 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    r01, r11 = 2 * (x * y - w * z), 1 - 2 * (x * x + z * z)
    cy = np.hypot(r00, r10)
    regular = cy > 1e-6
    ex = np.where(regular, np.arctan2(r21, r22), np.arctan2(-2 * (y * z - w * x), r11))
    ez = np.where(regular, np.arctan2(r10, r00), 0.0)
    return np.stack([ex, np.arctan2(-r20, cy), ez], 1).astype(np.float32)


def display_attributes(g: GaussianArrays) -> dict:
    """The splat display's point attributes: name -> (Blender type, values)."""
    opacity = 1.0 / (1.0 + np.exp(-np.asarray(g.opacity_logits, np.float64)))
    rgba = np.empty((g.num_gaussians, 4), np.float32)
    rgba[:, :3] = srgb_to_linear(np.clip(sh_dc_to_rgb(g.sh[:, 0]), 0.0, 1.0))  # the renderer's colours are sRGB
    rgba[:, 3] = opacity
    return {
        COLOR_ATTRIBUTE: ("FLOAT_COLOR", rgba),
        ALPHA_ATTRIBUTE: ("FLOAT", opacity.astype(np.float32)),
        SCALE_ATTRIBUTE: ("FLOAT_VECTOR", np.exp(np.asarray(g.log_scales, np.float64)).astype(np.float32)),
        ROTATION_ATTRIBUTE: ("FLOAT_VECTOR", quats_to_euler_xyz(g.quats)),
    }


# ---------------------------------------------------------------- the splat / point display

def new_socket(ng, name, in_out, socket_type, default=None, lo=None, hi=None, description=""):
    if hasattr(ng, "interface"):  # Blender 4.0+
        sock = ng.interface.new_socket(name=name, in_out=in_out, socket_type=socket_type, description=description)
    else:  # Blender 3.x
        sock = (ng.inputs if in_out == "INPUT" else ng.outputs).new(socket_type, name)
        if description and hasattr(sock, "description"):
            sock.description = description
    if default is not None:
        sock.default_value = default
    if lo is not None:
        sock.min_value, sock.max_value = lo, hi
    return sock


def splat_material(name: str, instanced: bool):
    """Emission of ``Col`` over transparency; alpha = opacity x a Gaussian falloff towards the
    splat mesh's rim (from the shading normal: 1 - (N.V)^2 is the squared radius on a sphere)."""
    import bpy

    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nt = mat.node_tree
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    kind = "INSTANCER" if instanced else "GEOMETRY"
    col = nt.nodes.new("ShaderNodeAttribute")
    col.attribute_name, col.attribute_type = COLOR_ATTRIBUTE, kind
    alpha = nt.nodes.new("ShaderNodeAttribute")
    alpha.attribute_name, alpha.attribute_type = ALPHA_ATTRIBUTE, kind
    fac = alpha.outputs["Fac"]
    if instanced:
        weight = nt.nodes.new("ShaderNodeLayerWeight")  # Facing = 1 - |N.V|
        weight.inputs["Blend"].default_value = 0.5

        def math(op, x, y=None):
            m = nt.nodes.new("ShaderNodeMath")
            m.operation = op
            for i, v in enumerate((x, y)):
                if v is None:
                    continue
                if isinstance(v, (int, float)):
                    m.inputs[i].default_value = v
                else:
                    nt.links.new(v, m.inputs[i])
            return m.outputs[0]

        d = math("SUBTRACT", 1.0, weight.outputs["Facing"])
        r2 = math("SUBTRACT", 1.0, math("MULTIPLY", d, d))
        falloff = math("EXPONENT", math("MULTIPLY", r2, -0.5 * SPLAT_SIGMAS ** 2))
        fac = math("MULTIPLY", falloff, fac)
    emit = nt.nodes.new("ShaderNodeEmission")
    nt.links.new(col.outputs["Color"], emit.inputs["Color"])
    clear = nt.nodes.new("ShaderNodeBsdfTransparent")
    mix = nt.nodes.new("ShaderNodeMixShader")
    nt.links.new(fac, mix.inputs["Fac"])
    nt.links.new(clear.outputs[0], mix.inputs[1])
    nt.links.new(emit.outputs[0], mix.inputs[2])
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(mix.outputs[0], out.inputs["Surface"])
    # order-independent transparency: EEVEE Legacy's alpha hashed, EEVEE Next's dithered
    if hasattr(mat, "surface_render_method"):
        mat.surface_render_method = "DITHERED"
    if hasattr(mat, "blend_method"):
        try:
            mat.blend_method = "HASHED"
        except TypeError:
            pass
    if hasattr(mat, "shadow_method"):
        mat.shadow_method = "NONE"
    mat.use_backface_culling = True  # one layer per splat: the front half of the ellipsoid
    mat.diffuse_color = (0.8, 0.8, 0.8, 1.0)
    return mat


def new_display_group(obj, splats_description: str):
    """The display modifier's node group with its interface (Geometry, "Splats", "Size" in; Geometry
    out): ``(group, nodes, link, group input, group output)``."""
    import bpy

    ng = bpy.data.node_groups.new(f"{obj.name} display", "GeometryNodeTree")
    new_socket(ng, "Geometry", "INPUT", "NodeSocketGeometry")
    new_socket(ng, "Splats", "INPUT", "NodeSocketBool", True, description=splats_description)
    new_socket(ng, "Size", "INPUT", "NodeSocketFloat", 1.0, 0.01, 100.0,
               description="Scale factor on every splat's (or point's) size; 1 is the Gaussians' own size")
    new_socket(ng, "Geometry", "OUTPUT", "NodeSocketGeometry")
    return ng, ng.nodes, ng.links.new, ng.nodes.new("NodeGroupInput"), ng.nodes.new("NodeGroupOutput")

