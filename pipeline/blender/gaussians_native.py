"""Blender's native Gaussian splats (Blender 5.3+): a ``PointCloud`` of type ``'GAUSSIAN_SPLAT'``.

Used by :func:`pipeline.blender.gaussians.import_gaussians` where :func:`has_native_splats` holds
(a feature check: ``PointCloud.type`` exists); older Blenders keep the instanced-mesh splats.
The cloud carries the attributes Blender's own 3DGS ``.ply`` import makes (EEVEE and Cycles render
them with view-dependent SH, no material needed):

* ``position`` (FLOAT_VECTOR), ``radiance:base`` (FLOAT4: raw DC coefficients, sigmoid(opacity)),
  ``scale`` (exp of the log-scales), ``rotation`` (QUATERNION ``w x y z``, normalised),
  ``radiance:sh_i`` (FLOAT_VECTOR, SH coefficient i+1 for degree >= 1);
* ``poi_opacity``: the raw opacity logit (``radiance:base``'s alpha saturates: a logit of 30 reads
  back as 1.0), so :func:`arrays_from_native` gives the file's values back;
* ``Col`` / ``poi_alpha``: the DC colour and opacity the point display's material shows.

The display modifier (same name and inputs "Splats", "Size" as the old path, so
:func:`~pipeline.blender.gaussians.set_display` and the panel work unchanged) scales ``scale`` by
Size and keeps the splat type; with Splats off it sets the type to points
(``GeometryNodePointsSetType``) with ``radius`` = the median Gaussian size x Size and the emission
material of ``Col``.
"""
from __future__ import annotations

import sys

import numpy as np

from ..gaussians.model import GaussianArrays, sh_coeffs_for_degree

SPLAT_TYPE = "GAUSSIAN_SPLAT"
RAW_OPACITY_ATTRIBUTE = "poi_opacity"
# GeometryNodePointsSetType's "Type" menu items
_MENU_POINTS, _MENU_SPLATS = "Points", "3D Gaussian Splat"
_FOREACH_KEY = {"FLOAT": "value", "QUATERNION": "value", "FLOAT_COLOR": "color", "FLOAT_VECTOR": "vector",
                "FLOAT4": "vector"}
_WIDTH = {"FLOAT": 1, "QUATERNION": 4, "FLOAT_COLOR": 4, "FLOAT_VECTOR": 3, "FLOAT4": 4}


def has_native_splats() -> bool:
    """True where this Blender has native Gaussian splat point clouds (``PointCloud.type``)."""
    import bpy

    cls = getattr(bpy.types, "PointCloud", None)  # absent in some older builds
    return cls is not None and "type" in cls.bl_rna.properties


def sigmoid(x) -> np.ndarray:
    return (1.0 / (1.0 + np.exp(-np.asarray(x, np.float64)))).astype(np.float32)


def normalised_quats(quats) -> np.ndarray:
    """(N,4) ``w x y z`` quaternions of unit length; a zero quaternion becomes the identity."""
    q = np.asarray(quats, np.float64)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    out = np.where(norm > 1e-30, q / np.maximum(norm, 1e-30), [1.0, 0.0, 0.0, 0.0])
    return out.astype(np.float32)


def native_attributes(g: GaussianArrays) -> dict:
    """The native splat cloud's POINT attributes: name -> (Blender type, values)."""
    from .splat_display import ALPHA_ATTRIBUTE, COLOR_ATTRIBUTE, display_attributes

    N, K = g.num_gaussians, g.sh.shape[1]
    alpha = sigmoid(g.opacity_logits)
    base = np.empty((N, 4), np.float32)
    base[:, :3], base[:, 3] = g.sh[:, 0], alpha
    attrs = {
        "position": ("FLOAT_VECTOR", np.asarray(g.means, np.float32)),
        "radiance:base": ("FLOAT4", base),
        "scale": ("FLOAT_VECTOR", np.exp(np.asarray(g.log_scales, np.float64)).astype(np.float32)),
        "rotation": ("QUATERNION", normalised_quats(g.quats)),
    }
    for i in range(K - 1):
        attrs[f"radiance:sh_{i}"] = ("FLOAT_VECTOR", np.asarray(g.sh[:, i + 1], np.float32))
    attrs[RAW_OPACITY_ATTRIBUTE] = ("FLOAT", np.asarray(g.opacity_logits, np.float32))
    shown = display_attributes(g)  # the point display's colour and alpha, as the old path has them
    for name in (COLOR_ATTRIBUTE, ALPHA_ATTRIBUTE):
        attrs[name] = shown[name]
    return attrs


def new_native_cloud(g: GaussianArrays, name: str):
    """A new ``PointCloud`` datablock of type GAUSSIAN_SPLAT holding ``g``."""
    import bpy

    cloud = bpy.data.pointclouds.new(name)
    cloud.type = SPLAT_TYPE
    cloud.resize(g.num_gaussians)
    for attr_name, (kind, values) in native_attributes(g).items():
        attr = cloud.attributes.get(attr_name) or cloud.attributes.new(attr_name, kind, "POINT")  # position exists
        attr.data.foreach_set(_FOREACH_KEY[kind], np.ascontiguousarray(values, np.float32).ravel())
    return cloud


def read_attribute(cloud, name: str) -> np.ndarray:
    """A POINT attribute of ``cloud`` as float32 (N,) or (N, width)."""
    attr = cloud.attributes[name]
    width = _WIDTH[attr.data_type]
    out = np.empty(len(cloud.points) * width, np.float32)
    attr.data.foreach_get(_FOREACH_KEY[attr.data_type], out)
    return out if width == 1 else out.reshape(-1, width)


def arrays_from_native(cloud, degree: int) -> GaussianArrays:
    """The Gaussians of a native splat cloud (edits such as deleted points are respected)."""
    N, K = len(cloud.points), sh_coeffs_for_degree(degree)
    base = read_attribute(cloud, "radiance:base")
    sh = np.empty((N, K, 3), np.float32)
    sh[:, 0] = base[:, :3]
    for i in range(K - 1):
        sh[:, i + 1] = read_attribute(cloud, f"radiance:sh_{i}")
    if RAW_OPACITY_ATTRIBUTE in cloud.attributes:
        opacity = read_attribute(cloud, RAW_OPACITY_ATTRIBUTE)
    else:  # a cloud made elsewhere: the logit of the (saturating) alpha
        a = np.clip(base[:, 3].astype(np.float64), 1e-7, 1 - 1e-7)
        opacity = np.log(a / (1 - a)).astype(np.float32)
    scale = np.maximum(read_attribute(cloud, "scale").astype(np.float64), 1e-30)
    return GaussianArrays(means=read_attribute(cloud, "position"), quats=read_attribute(cloud, "rotation"),
                          log_scales=np.log(scale).astype(np.float32), opacity_logits=opacity, sh=sh)


def missing_attributes(cloud, degree: int) -> list[str]:
    need = ["position", "radiance:base", "scale", "rotation"]
    need += [f"radiance:sh_{i}" for i in range(sh_coeffs_for_degree(degree) - 1)]
    return [n for n in need if n not in cloud.attributes]


def add_native_display(obj, point_radius: float) -> None:
    """Geometry Nodes: "Splats" on: ``scale`` x Size, the splat type kept; off: the type set to
    points of ``radius`` = ``point_radius`` x Size with the DC colour's emission material."""

    from .splat_display import DISPLAY_MODIFIER, new_display_group, splat_material as _splat_material

    try:
        point_mat = _splat_material(f"{obj.name} points", instanced=False)
        ng, nodes, link, gin, gout = new_display_group(
            obj, "Show the Gaussians as Blender's native splats (colour with view-dependent SH, opacity, size, "
                 "orientation); off: one point per Gaussian in its DC colour")
        geo, splats, size = gin.outputs[0], gin.outputs[1], gin.outputs[2]

        # splats: scale *= Size (Store Named Attribute keeps the cloud's type)
        named = nodes.new("GeometryNodeInputNamedAttribute")
        named.data_type = "FLOAT_VECTOR"
        named.inputs["Name"].default_value = "scale"
        scaled = nodes.new("ShaderNodeVectorMath")
        scaled.operation = "SCALE"
        link(named.outputs["Attribute"], scaled.inputs[0])
        link(size, scaled.inputs["Scale"])
        store = nodes.new("GeometryNodeStoreNamedAttribute")
        store.data_type, store.domain = "FLOAT_VECTOR", "POINT"
        store.inputs["Name"].default_value = "scale"
        link(geo, store.inputs["Geometry"])
        link(scaled.outputs["Vector"], store.inputs["Value"])
        set_splat = nodes.new("GeometryNodePointsSetType")  # a no-op on a splat cloud; says what comes out
        set_splat.inputs["Type"].default_value = _MENU_SPLATS
        link(store.outputs["Geometry"], set_splat.inputs["Points"])

        # points: type POINTS, radius = point_radius x Size, the emission material of Col
        set_points = nodes.new("GeometryNodePointsSetType")
        set_points.inputs["Type"].default_value = _MENU_POINTS
        link(geo, set_points.inputs["Points"])
        radius = nodes.new("ShaderNodeMath")
        radius.operation = "MULTIPLY"
        link(size, radius.inputs[0])
        radius.inputs[1].default_value = max(point_radius, 1e-4)
        set_radius = nodes.new("GeometryNodeSetPointRadius")
        link(set_points.outputs[0], set_radius.inputs["Points"])
        link(radius.outputs[0], set_radius.inputs["Radius"])
        pts_mat = nodes.new("GeometryNodeSetMaterial")
        link(set_radius.outputs[0], pts_mat.inputs["Geometry"])
        pts_mat.inputs["Material"].default_value = point_mat

        switch = nodes.new("GeometryNodeSwitch")
        switch.input_type = "GEOMETRY"
        link(splats, switch.inputs["Switch"])
        link(pts_mat.outputs["Geometry"], switch.inputs["False"])
        link(set_splat.outputs[0], switch.inputs["True"])
        link(switch.outputs[0], gout.inputs[0])
        mod = obj.modifiers.new(DISPLAY_MODIFIER, "NODES")
        mod.node_group = ng
    except Exception as exc:  # display only; the data is already in place
        print(f"PoI: could not set up the splat display for {obj.name}: {exc}", file=sys.stderr)
