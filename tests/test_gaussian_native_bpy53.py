"""Blender 5.3's native Gaussian splats as an artist has them: the clean bpy 5.3 module environment
(.venv-bpy53: Python 3.13 and only bpy, made by scripts/setup_env.sh; optional, the test skips
without it). The add-on imports the model of the bpy 5.2 preview test (400 Gaussians, SH degree 1)
as a GAUSSIAN_SPLAT point cloud: its attributes hold the .ply's values (positions, DC colour, exp
scales, unit quaternions, sigmoid opacity, SH), the panel's Size scales the evaluated splats and
keeps the type, Splats off shows points; EEVEE renders it through a camera close to the pipeline's
own render of that pose, and Preview Through Camera of the native object equals that render."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest

from addon_helpers import PREVIEW_CAMERA, ROOT, gaussian_preview_case, psnr, run_addon_script

BPY53_PYTHON = ROOT / ".venv-bpy53" / "bin" / "python"
EEVEE_SAMPLES = 64

NATIVE_BODY = r"""
import importlib, math, time
import numpy as np
case = json.loads(sys.argv[1])
bg_mod = importlib.import_module(MODULE + ".pipeline.blender.gaussians")
native = importlib.import_module(MODULE + ".pipeline.blender.gaussians_native")
camera_mod = importlib.import_module(MODULE + ".pipeline.core.camera")
os.environ["POI_PYTHON"] = case["python"]
RESULT["bpy_version"] = list(bpy.app.version)
RESULT["native"] = native.has_native_splats()
RESULT["import"] = sorted(bpy.ops.poi.import_gaussians(filepath=case["ply"]))
scene = bpy.context.scene
gobj = bpy.context.active_object
RESULT["kind"] = [gobj.type, gobj.data.type, bg_mod.num_gaussians(gobj), bg_mod.is_gaussian_object(gobj)]
cloud = gobj.data
RESULT["attributes"] = {a.name: [a.data_type, a.domain] for a in cloud.attributes}
np.savez(case["attrs"], **{a.name: native.read_attribute(cloud, a.name) for a in cloud.attributes})
g = bg_mod.arrays_from_object(gobj)
np.savez(case["arrays"], means=g.means, quats=g.quats, log_scales=g.log_scales, opacity=g.opacity_logits, sh=g.sh)


def evaluated():
    dg = bpy.context.evaluated_depsgraph_get()
    data = gobj.evaluated_get(dg).data
    out = {"type": data.type, "n": len(data.points)}
    for name in ("scale", "radius"):
        if name in data.attributes:
            out[name] = native.read_attribute(data, name).tolist()
    out["materials"] = [m.name for m in data.materials if m is not None]
    return out


RESULT["splats"] = [bg_mod.display_state(gobj), evaluated()]
gobj.poi_gaussian_size = 2.0  # the Gaussians panel's field
RESULT["splats_size2"] = [bg_mod.display_state(gobj), evaluated()]
gobj.poi_gaussian_splats = False
RESULT["points_size2"] = [bg_mod.display_state(gobj), evaluated()]
gobj.poi_gaussian_splats, gobj.poi_gaussian_size = True, 1.0
RESULT["splats_again"] = [bg_mod.display_state(gobj), evaluated()["scale"][:3]]  # three splats

""" + PREVIEW_CAMERA + r"""# EEVEE, black transparent film, no view transform: the EXR holds scene-linear premultiplied RGBA
r.engine = "BLENDER_EEVEE"
scene.eevee.taa_render_samples = case["samples"]
r.film_transparent = True
scene.view_settings.view_transform = "Standard"
r.image_settings.file_format, r.image_settings.color_depth = "OPEN_EXR", "32"
r.filepath = case["exr"]
t0 = time.monotonic()
bpy.ops.render.render(write_still=True)
RESULT["render_s"] = time.monotonic() - t0
img = bpy.data.images.load(case["exr"])
px = np.empty(img.size[0] * img.size[1] * 4, np.float32)
img.pixels.foreach_get(px)
np.save(case["render"], px.reshape(img.size[1], img.size[0], 4)[::-1])  # top row first
RESULT["preview"] = sorted(bpy.ops.poi.preview_gaussians())
pimg = bpy.data.images[bg_mod.PREVIEW_IMAGE_NAME]
px = np.empty(pimg.size[0] * pimg.size[1] * 4, np.float32)
pimg.pixels.foreach_get(px)
np.save(case["pixels"], px.reshape(pimg.size[1], pimg.size[0], 4)[::-1])
RESULT["job_packages_loaded"] = sorted(m for m in ("PIL", "torch", "cv2", "OpenEXR") if m in sys.modules)
"""


@pytest.mark.slow
def test_native_gaussian_splats_in_clean_bpy53(tmp_path, monkeypatch):
    if not BPY53_PYTHON.is_file():
        pytest.skip(f"{BPY53_PYTHON}: no clean bpy 5.3 environment (optional); make it with "
                    "`bash scripts/setup_env.sh` (Python 3.13 from $POI_PYTHON313, python3.13 or pyenv, ~1.1 GB)")
    import torch

    from pipeline.core.camera import PinholeCamera
    from pipeline.core.color import linear_to_srgb
    from pipeline.gaussians.model import read_ply, read_ply_arrays
    from pipeline.gaussians.render import render

    for name in ("PYTHONPATH", "POI_PYTHON", "VIRTUAL_ENV"):  # nothing of the job environment leaks in
        monkeypatch.delenv(name, raising=False)
    case = gaussian_preview_case(tmp_path)
    case.update(attrs=str(tmp_path / "attrs.npz"), arrays=str(tmp_path / "arrays.npz"), exr=str(tmp_path / "eevee.exr"),
                render=str(tmp_path / "eevee.npy"), samples=EEVEE_SAMPLES)
    start = time.monotonic()
    result = run_addon_script(NATIVE_BODY, tmp_path, args=[json.dumps(case)],
                              python=str(BPY53_PYTHON), timeout=300)
    assert result["bpy_version"][:2] == [5, 3], result["bpy_version"]
    assert result["native"] and result["import"] == ["FINISHED"], result
    n = case["n"]
    assert result["kind"] == ["POINTCLOUD", "GAUSSIAN_SPLAT", n, True], result["kind"]

    # the attributes against the .ply
    g = read_ply_arrays(case["ply"])
    attrs = dict(np.load(case["attrs"]))
    kinds = result["attributes"]
    for name, kind in (("position", "FLOAT_VECTOR"), ("radiance:base", "FLOAT4"), ("scale", "FLOAT_VECTOR"),
                       ("rotation", "QUATERNION"), ("radiance:sh_0", "FLOAT_VECTOR"), ("radiance:sh_2", "FLOAT_VECTOR"),
                       ("poi_opacity", "FLOAT")):
        assert kinds.get(name) == [kind, "POINT"], (name, kinds)
    assert "radiance:sh_3" not in kinds, kinds  # SH degree 1: three higher coefficients
    np.testing.assert_allclose(attrs["position"], g.means, atol=1e-6)
    np.testing.assert_allclose(attrs["radiance:base"][:, :3], g.sh[:, 0], atol=1e-6)  # raw DC coefficients
    np.testing.assert_allclose(attrs["radiance:base"][:, 3], 1 / (1 + np.exp(-g.opacity_logits.astype(np.float64))),
                               atol=1e-6)
    np.testing.assert_allclose(attrs["scale"], np.exp(g.log_scales.astype(np.float64)), rtol=1e-6)
    q = g.quats / np.linalg.norm(g.quats, axis=1, keepdims=True)
    np.testing.assert_allclose(attrs["rotation"], q, atol=1e-6)  # w x y z, unit length
    np.testing.assert_allclose(np.linalg.norm(attrs["rotation"], axis=1), 1.0, atol=1e-6)
    for i in range(3):
        np.testing.assert_allclose(attrs[f"radiance:sh_{i}"], g.sh[:, i + 1], atol=1e-6)
    np.testing.assert_array_equal(attrs["poi_opacity"], g.opacity_logits)  # the raw logit kept
    back = np.load(case["arrays"])  # arrays_from_object: what the preview job renders
    np.testing.assert_allclose(back["log_scales"], g.log_scales, atol=1e-5)
    np.testing.assert_array_equal(back["opacity"], g.opacity_logits)
    np.testing.assert_allclose(back["sh"], g.sh, atol=1e-6)

    # Size scales the evaluated splats and keeps the type; Splats off: points of radius x Size
    (state, ev), (state2, ev2), (pstate, pev) = result["splats"], result["splats_size2"], result["points_size2"]
    assert state == [True, 1.0] and ev["type"] == "GAUSSIAN_SPLAT" and ev["n"] == n, ev["type"]
    np.testing.assert_allclose(ev["scale"], attrs["scale"], rtol=1e-6)
    assert state2 == [True, 2.0] and ev2["type"] == "GAUSSIAN_SPLAT", (state2, ev2["type"])
    np.testing.assert_allclose(ev2["scale"], 2 * attrs["scale"], rtol=1e-6)
    radius = float(np.median(np.exp(g.log_scales.mean(axis=1))))
    assert pstate == [False, 2.0] and pev["type"] == "POINTS" and pev["n"] == n, (pstate, pev["type"])
    np.testing.assert_allclose(pev["radius"], 2 * radius, rtol=1e-5)
    assert pev["materials"] and ev["materials"] == [], (pev["materials"], ev["materials"])  # SH shading kept
    assert result["splats_again"][0] == [True, 1.0], result["splats_again"]
    np.testing.assert_allclose(result["splats_again"][1], attrs["scale"][:3], rtol=1e-6)

    # EEVEE's render against the pipeline's render of the same pose
    R, t = np.array(result["R"]), np.array(result["t"])
    with torch.no_grad():
        out = render(read_ply(case["ply"]), PinholeCamera(*case["camera"]), R, t, backend="cpu")
        dc = read_ply(case["ply"])
        dc.sh.data[:, 1:] = 0  # the same model without view-dependent colour
        out_dc = render(dc, PinholeCamera(*case["camera"]), R, t, backend="cpu")
    want = torch.cat([out["rgb"].clamp(0, 1), out["alpha"][..., None]], -1).numpy()
    want_dc = out_dc["rgb"].clamp(0, 1).numpy()
    got = np.load(case["render"])
    assert got.shape == want.shape and want[..., 3].mean() > 0.3, (got.shape, want.shape)
    alpha = got[..., 3:]
    # Blender reads the SH colour as sRGB and blends in scene-linear light; back to display values
    shown = linear_to_srgb(np.clip(got[..., :3] / np.maximum(alpha, 1e-6), 0, 1)) * alpha
    alpha_psnr, colour_psnr, dc_psnr = psnr(alpha, want[..., 3:]), psnr(shown, want[..., :3]), psnr(shown, want_dc)
    print(f"bpy {result['bpy_version']}: EEVEE ({EEVEE_SAMPLES} samples, {result['render_s']:.0f} s) against the "
          f"pipeline's render: alpha {alpha_psnr:.1f} dB, colour {colour_psnr:.1f} dB (DC-only reference "
          f"{dc_psnr:.1f} dB); {time.monotonic() - start:.0f} s in all")
    assert alpha_psnr >= 30.0, alpha_psnr
    assert colour_psnr >= 21.0, colour_psnr
    assert colour_psnr > dc_psnr + 1.0, (colour_psnr, dc_psnr)  # the SH is evaluated, with 3DGS's signs

    # Preview Through Camera of the native object: the pipeline's render exactly
    assert result["preview"] == ["FINISHED"], result
    value = psnr(np.load(case["pixels"]), want)
    assert value >= 40.0, value
    assert result["job_packages_loaded"] == [], result
    assert "Traceback" not in result["_stderr"], result["_stderr"][-3000:]
