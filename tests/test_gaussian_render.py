"""The Gaussian renderer: closed-form values, Blender's projection, gradients, backends, job entry point."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from pipeline.core.camera import (PinholeCamera, blender_matrix_from_pose, blender_params_from_pinhole, look_at_pose,
                             matrix_to_quat_wxyz, project_points, quat_wxyz_to_matrix)
from pipeline.core.errors import StageError
from pipeline.gaussians.render import choose_backend, render
from pipeline.gaussians.model import SH_C0, GaussianModel, rgb_to_sh_dc, write_ply

torch.set_num_threads(2)
ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


def model_from(means, quats, scales, opacities, rgb, degree=0, dtype=torch.float64, sh_rest=None):
    n = len(means)
    K = (degree + 1) ** 2
    sh = np.zeros((n, K, 3))
    sh[:, 0] = rgb_to_sh_dc(np.asarray(rgb, dtype=np.float64).reshape(n, 3))
    if sh_rest is not None:
        sh[:, 1:] = sh_rest
    f = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=dtype)  # noqa: E731
    op = np.asarray(opacities, dtype=np.float64)
    return GaussianModel(f(means), f(quats), f(np.log(scales)), f(np.log(op / (1 - op))), f(sh), degree)


def numeric_jacobian(cam, R, t, X, h=1e-6):
    J = np.zeros((2, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        J[:, k] = (project_points(cam, R, t, X + d)[0][0] - project_points(cam, R, t, X - d)[0][0]) / (2 * h)
    return J


def test_single_gaussian_matches_closed_form_2d_gaussian():
    cam = PinholeCamera(48, 36, 40.0, 44.0, 23.3, 17.9)
    R, t = look_at_pose(np.array([0.3, -2.0, 0.5]), np.array([0.05, 0.1, 0.0]))
    X = np.array([0.05, 0.1, 0.0])
    q = np.array([0.9, 0.2, -0.3, 0.1])
    scales = np.array([0.12, 0.05, 0.02])
    colour, opacity, bg = np.array([0.8, 0.3, 0.1]), 0.7, np.array([0.1, 0.2, 0.3])
    model = model_from([X], [q], [scales], [opacity], [colour])
    out = render(model, cam, R, t, backend="cpu", background=tuple(bg))

    Rq = quat_wxyz_to_matrix(q)
    cov3 = Rq @ np.diag(scales**2) @ Rq.T
    J = numeric_jacobian(cam, R, t, X)
    cov2 = J @ cov3 @ J.T + 0.3 * np.eye(2)
    uv, z = project_points(cam, R, t, X[None])
    jj, ii = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    d = np.stack([jj - uv[0, 0], ii - uv[0, 1]], axis=-1)
    power = -0.5 * np.einsum("...i,ij,...j->...", d, np.linalg.inv(cov2), d)
    alpha = np.minimum(0.99, opacity * np.exp(power))
    alpha[alpha < 1 / 255] = 0.0
    assert (alpha > 0).sum() > 40  # the Gaussian covers many pixels
    np.testing.assert_allclose(out["alpha"].numpy(), alpha, atol=1e-7)
    np.testing.assert_allclose(out["rgb"].numpy(), alpha[..., None] * colour + (1 - alpha[..., None]) * bg, atol=1e-7)
    depth = out["depth"].numpy()
    np.testing.assert_allclose(depth[alpha > 0], z[0], rtol=1e-9)
    assert np.all(depth[alpha == 0] == 0)


def test_gaussian_lands_on_blender_projection(fresh_bpy):
    bpy = fresh_bpy
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Matrix, Vector

    cam = PinholeCamera(80, 60, 70.0, 76.0, 36.2, 33.7)  # fx != fy, off-centre principal point
    R, t = look_at_pose(np.array([1.0, -3.0, 1.2]), np.array([0.0, 0.0, 0.3]))
    scene = bpy.context.scene
    p = blender_params_from_pinhole(cam)
    data = bpy.data.cameras.new("cam")
    data.lens, data.sensor_width, data.sensor_fit = p.lens, p.sensor_width, p.sensor_fit
    data.shift_x, data.shift_y = p.shift_x, p.shift_y
    obj = bpy.data.objects.new("cam", data)
    scene.collection.objects.link(obj)
    obj.matrix_world = Matrix(blender_matrix_from_pose(R, t).tolist())
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = p.resolution_x, p.resolution_y, 100
    r.pixel_aspect_x, r.pixel_aspect_y = p.pixel_aspect_x, p.pixel_aspect_y
    bpy.context.view_layer.update()

    rng = np.random.default_rng(1)
    for X in rng.uniform([-0.4, -0.4, 0.0], [0.4, 0.4, 0.6], (4, 3)):
        ndc = world_to_camera_view(scene, obj, Vector(X.tolist()))
        u, v = ndc.x * cam.width, (1.0 - ndc.y) * cam.height
        model = model_from([X], [[1, 0, 0, 0]], [[0.004] * 3], [0.9], [[1, 1, 1]])
        a = render(model, cam, R, t, backend="cpu")["alpha"].numpy()
        i, j = np.unravel_index(a.argmax(), a.shape)
        assert (i, j) == (int(np.floor(v)), int(np.floor(u)))
        jj, ii = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
        centroid = np.array([(a * jj).sum(), (a * ii).sum()]) / a.sum()
        np.testing.assert_allclose(centroid, [u, v], atol=0.02)


def random_scene(n, seed, degree=3, image=(40, 20)):
    rng = np.random.default_rng(seed)
    cam = PinholeCamera(image[0], image[1], 0.75 * image[0], 0.8 * image[0], image[0] / 2 + 0.7, image[1] / 2 - 0.4)
    R, t = look_at_pose(np.array([0.2, -2.5, 0.3]), np.zeros(3))
    means = rng.uniform([-0.6, -0.3, -0.3], [0.6, 0.3, 0.3], (n, 3))
    K = (degree + 1) ** 2
    model = GaussianModel(
        torch.tensor(means), torch.tensor(rng.normal(size=(n, 4))), torch.tensor(np.log(rng.uniform(0.08, 0.2, (n, 3)))),
        torch.tensor(rng.normal(0, 1.5, n)), torch.tensor(rng.normal(0, 0.6, (n, K, 3))), degree)
    return model, cam, R, t


def _loss_fn(cam, R, t, degree, sh_degree, bg, weights):
    wr, wa, wd = weights

    def f(means, quats, log_scales, logits, sh):
        out = render(GaussianModel(means, quats, log_scales, logits, sh, degree), cam, R, t, backend="cpu",
                     background=bg, sh_degree=sh_degree)
        return (out["rgb"] * wr).sum() + (out["alpha"] * wa).sum() + (out["depth"] * wd).sum()

    return f


@pytest.mark.parametrize("sh_degree", [None, 1])
def test_gradients_match_finite_differences(sh_degree):
    model, cam, R, t = random_scene(5, seed=2)
    # one Gaussian centred beyond the left edge (clamped Jacobian) whose tail reaches into the image
    model.means[0] = torch.as_tensor(R.T @ (np.array([-1.45 * 20 / 30 * 3.0, 0.0, 3.0]) - t))
    model.log_scales[0] = np.log(0.6)
    bg = torch.tensor([0.2, 0.5, 0.1], dtype=torch.float64, requires_grad=True)
    g = torch.Generator().manual_seed(0)
    H, W = cam.height, cam.width
    weights = (torch.rand(H, W, 3, generator=g, dtype=torch.float64), torch.rand(H, W, generator=g, dtype=torch.float64),
               torch.rand(H, W, generator=g, dtype=torch.float64))
    params = [p.clone().requires_grad_(True) for p in model.parameters().values()]
    f = _loss_fn(cam, R, t, 3, sh_degree, bg, weights)
    out = render(model, cam, R, t, backend="cpu")
    assert out["alpha"][:, 0].max() > 0.05  # the off-image Gaussian is visible at the left edge
    assert torch.autograd.gradcheck(f, params, eps=1e-6, atol=1e-5, rtol=1e-4)
    # background gradient: d rgb / d bg = transmittance
    out = render(model, cam, R, t, backend="cpu", background=bg)
    (out["rgb"] * weights[0]).sum().backward()
    expected = ((1 - out["alpha"].detach())[..., None] * weights[0]).sum(dim=(0, 1))
    torch.testing.assert_close(bg.grad, expected)


def test_fused_kernels_match_plain_torch_reference():
    """Projection, EWA and SH in numba (forward + backward) equal plain torch autograd."""
    model, cam, R, t = random_scene(150, seed=5, image=(64, 48))
    a = model.clone().requires_grad_(True)
    b = model.clone().requires_grad_(True)
    fa = render(a, cam, R, t, backend="cpu", background=(0.3, 0.3, 0.3))
    fb = render(b, cam, R, t, backend="torch", background=(0.3, 0.3, 0.3))
    for k in ("rgb", "alpha", "depth"):
        torch.testing.assert_close(fa[k], fb[k], rtol=1e-10, atol=1e-10)
    assert 0.2 < fa["alpha"].mean() < 1.0
    w = torch.rand(48, 64, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    ((fa["rgb"] * w).sum() + fa["depth"].sum()).backward()
    ((fb["rgb"] * w).sum() + fb["depth"].sum()).backward()
    for name in GaussianModel.PARAMETER_NAMES:
        torch.testing.assert_close(getattr(a, name).grad, getattr(b, name).grad, rtol=1e-8, atol=1e-9)


def test_meta_gives_the_screen_space_gradient_and_radii_on_every_cpu_path():
    """meta["means2d"].grad = dL/d(means2d) (the densification statistic): the fused kernel's
    (one row per Gaussian, a leaf) equals the plain-torch projection's (the projected rows)."""
    model, cam, R, t = random_scene(120, seed=9, image=(64, 48))
    model.means[:10] -= torch.as_tensor(R[2]) * 5.0  # some behind the camera
    w = torch.rand(48, 64, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    out = render(model.clone().requires_grad_(True), cam, R, t, backend="cpu")
    ref = render(model.clone().requires_grad_(True), cam, R, t, backend="torch")
    ref["meta"]["means2d"].retain_grad()  # a non-leaf of the torch path's graph
    (out["rgb"] * w).sum().backward()
    (ref["rgb"] * w).sum().backward()
    fused, torch_path = out["meta"], ref["meta"]
    idx = torch_path["gaussian_ids"]
    assert fused["gaussian_ids"] is None and fused["means2d"].is_leaf
    visible = fused["radii"] > 0
    assert torch.equal(torch.nonzero(visible).squeeze(1), idx)
    assert not visible[:10].any() and len(idx) > 60
    torch.testing.assert_close(fused["means2d"].grad[idx], torch_path["means2d"].grad, rtol=1e-8, atol=1e-10)
    assert fused["means2d"].grad[~visible].abs().max() == 0
    torch.testing.assert_close(fused["means2d"].detach()[idx], torch_path["means2d"].detach())
    torch.testing.assert_close(fused["radii"][idx], torch_path["radii"])
    assert (fused["width"], fused["height"]) == (torch_path["width"], torch_path["height"]) == (64, 48)
    with torch.no_grad():  # no gradient wanted: means2d is plain values
        assert not render(model, cam, R, t, backend="cpu")["meta"]["means2d"].requires_grad


def test_float32_matches_float64():
    model, cam, R, t = random_scene(200, seed=6, image=(64, 48))
    o64 = render(model, cam, R, t, backend="cpu")
    o32 = render(model.to(dtype=torch.float32), cam, R, t, backend="cpu")
    assert o32["rgb"].dtype == torch.float32
    assert (o32["rgb"].double() - o64["rgb"]).abs().max() < 1e-3


def test_occlusion_saturation_and_depths():
    cam = PinholeCamera(32, 32, 40.0, 40.0, 16.0, 16.0)
    R, t = np.eye(3), np.zeros(3)
    # listed back first: sorting must put the red one (z = 2) in front of the green one (z = 4)
    m = model_from([[0, 0, 4.0], [0, 0, 2.0]], [[1, 0, 0, 0]] * 2, [[2.0] * 3, [2.0] * 3], [0.999, 0.999],
                   [[0, 1, 0], [1, 0, 0]])
    out = render(m, cam, R, t, backend="cpu", return_median_depth=True)
    centre = out["rgb"][16, 16].numpy()
    np.testing.assert_allclose(centre, [0.99, 0.0099, 0.0], atol=1e-6)  # alpha capped at 0.99
    assert abs(out["alpha"][16, 16].item() - (1 - 0.01 * 0.01)) < 1e-9
    d = out["depth"][16, 16].item()
    np.testing.assert_allclose(d, (0.99 * 2 + 0.0099 * 4) / (0.99 + 0.0099), rtol=1e-9)
    assert out["median_depth"][16, 16].item() == 2.0
    # two half-transparent layers: transmittance 0.7 then 0.49 -> the median is the back one
    m2 = model_from([[0, 0, 2.0], [0, 0, 3.0]], [[1, 0, 0, 0]] * 2, [[5.0] * 3, [5.0] * 3], [0.3, 0.3], [[1, 1, 1]] * 2)
    o2 = render(m2, cam, R, t, backend="cpu", return_median_depth=True)
    assert abs(o2["median_depth"][16, 16].item() - 3.0) < 1e-12


def test_early_termination_stops_before_transmittance_1e_4():
    cam = PinholeCamera(16, 16, 20.0, 20.0, 8.0, 8.0)
    # layer 1: alpha 0.99 (capped), layer 2: alpha ~0.98 -> T ~ 2e-4; layer 3 (blue) would take T to
    # ~2e-5 < 1e-4, so it and everything behind it are skipped (3DGS rule)
    m = model_from([[0, 0, z] for z in (1.0, 2.0, 3.0, 4.0)], [[1, 0, 0, 0]] * 4, [[5.0] * 3] * 4,
                   [0.999, 0.98, 0.9, 0.9], [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]])
    out = render(m, cam, np.eye(3), np.zeros(3), backend="cpu")
    T = 1 - out["alpha"][8, 8].item()
    assert 1.9e-4 < T < 2.1e-4
    assert out["rgb"][8, 8, 2].item() == 0.0
    np.testing.assert_allclose(out["rgb"][8, 8, :2].numpy(), [0.99, 0.01 * 0.98], rtol=1e-3)


def test_behind_camera_and_empty_models_render_background():
    cam = PinholeCamera(8, 6, 10.0, 10.0, 4.0, 3.0)
    m = model_from([[0, 0, -2.0]], [[1, 0, 0, 0]], [[1.0] * 3], [0.9], [[1, 1, 1]]).requires_grad_(True)
    out = render(m, cam, np.eye(3), np.zeros(3), backend="cpu", background=(0.25, 0.5, 0.75))
    np.testing.assert_allclose(out["rgb"].detach().numpy(), np.broadcast_to([0.25, 0.5, 0.75], (6, 8, 3)))
    assert out["alpha"].abs().max() == 0
    out["rgb"].sum().backward()
    assert m.means.grad.abs().max() == 0


def test_backend_selection(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert choose_backend("auto") == "cpu"
    m = model_from([[0, 0, 2.0]], [[1, 0, 0, 0]], [[0.1] * 3], [0.5], [[1, 1, 1]])
    cam = PinholeCamera(8, 6, 10.0, 10.0, 4.0, 3.0)
    assert render(m, cam, np.eye(3), np.zeros(3))["backend"] == "cpu"
    with pytest.raises(StageError, match="needs a CUDA GPU"):
        render(m, cam, np.eye(3), np.zeros(3), backend="gsplat")
    # CUDA present but gsplat missing or broken: auto still picks cpu
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setitem(sys.modules, "gsplat", None)  # makes `import gsplat` raise ImportError
    assert choose_backend("auto") == "cpu"
    with pytest.raises(ValueError, match="backend must be one of"):
        choose_backend("opengl")


def _gsplat_ok():
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except Exception:
        return False
    return True


@pytest.mark.skipif(not _gsplat_ok(), reason="needs a CUDA GPU and gsplat (pip install gsplat==1.5.3); none here")
def test_cpu_and_gsplat_agree():
    model, cam, R, t = random_scene(300, seed=7, image=(64, 48))
    model = model.to(dtype=torch.float32)
    assert choose_backend("auto") == "gsplat"
    a = model.clone().requires_grad_(True)
    b = model.to("cuda").requires_grad_(True)
    oc = render(a, cam, R, t, backend="cpu", background=(0.1, 0.2, 0.3))
    og = render(b, cam, R, t, backend="gsplat", background=(0.1, 0.2, 0.3))
    for k in ("rgb", "alpha", "depth"):
        assert (oc[k] - og[k].cpu()).abs().max() < 2e-3, k
    oc["rgb"].sum().backward()
    og["rgb"].sum().backward()
    for name in ("means", "log_scales", "opacity_logits", "sh"):
        ga, gb = getattr(a, name).grad, getattr(b, name).grad.cpu()
        assert torch.nn.functional.cosine_similarity(ga.flatten(), gb.flatten(), dim=0) > 0.99, name


def test_job_entry_point_writes_png_and_reports_bad_input(tmp_path):
    from PIL import Image

    model, cam, R, t = random_scene(40, seed=8, image=(32, 24))
    model = model.to(dtype=torch.float32)
    write_ply(tmp_path / "m.ply", model)
    cmd = [sys.executable, "-m", "pipeline.gaussians.render", "--ply", str(tmp_path / "m.ply"), "--out",
           str(tmp_path / "p.png"), "--camera", *map(str, (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)),
           "--R", *map(repr, R.ravel().tolist()), "--t", *map(repr, t.tolist()), "--backend", "cpu", "--threads", "1"]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    png = np.asarray(Image.open(tmp_path / "p.png")).astype(np.float64) / 255
    direct = render(model, cam, R, t, backend="cpu")
    assert png.shape == (24, 32, 4)
    assert np.abs(png[..., :3] - direct["rgb"].clamp(0, 1).numpy()).max() <= 0.5 / 255 + 1e-6  # PNG clamps
    assert np.abs(png[..., 3] - direct["alpha"].numpy()).max() <= 0.5 / 255 + 1e-6
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\nend_header\n")
    cmd[cmd.index("--ply") + 1] = str(tmp_path / "bad.ply")
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and "bad.ply" in res.stderr and "not supported" in res.stderr
