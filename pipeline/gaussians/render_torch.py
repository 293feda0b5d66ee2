"""The plain-torch render path: projection, EWA covariance and SH in torch autograd, composited by
the project's numba rasterizer (:func:`pipeline.gaussians.render_cpu.rasterize`).

Same maths as the fused CPU kernel (:mod:`pipeline.gaussians.render_cpu`, equal to 1e-10 in
float64, tests/test_gaussian_render.py); CPU training renders through it (the trainer's numbers
were set with it), and tests use it as the reference. Conventions: :mod:`pipeline.gaussians.render`.
"""
from __future__ import annotations

import numpy as np
import torch

from ..core.camera import PinholeCamera
from .depth import normalise_depth
from .model import SH_C0 as _SH_C0, GaussianModel, quat_to_rotmat

EPS_2D = 0.3  # px^2 added to every 2D covariance (3DGS low-pass)

_SH_C1 = 0.4886025119029199
_SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
_SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
          -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


def eval_sh(degree: int, sh: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Real spherical harmonics (3DGS basis and signs) of ``sh`` (N,K,3) along unit ``dirs`` (N,3)."""
    out = _SH_C0 * sh[:, 0]
    if degree < 1:
        return out
    x, y, z = dirs[:, 0:1], dirs[:, 1:2], dirs[:, 2:3]
    out = out - _SH_C1 * y * sh[:, 1] + _SH_C1 * z * sh[:, 2] - _SH_C1 * x * sh[:, 3]
    if degree < 2:
        return out
    xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
    out = (out + _SH_C2[0] * xy * sh[:, 4] + _SH_C2[1] * yz * sh[:, 5] + _SH_C2[2] * (2 * zz - xx - yy) * sh[:, 6]
           + _SH_C2[3] * xz * sh[:, 7] + _SH_C2[4] * (xx - yy) * sh[:, 8])
    if degree < 3:
        return out
    return (out + _SH_C3[0] * y * (3 * xx - yy) * sh[:, 9] + _SH_C3[1] * xy * z * sh[:, 10]
            + _SH_C3[2] * y * (4 * zz - xx - yy) * sh[:, 11] + _SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh[:, 12]
            + _SH_C3[4] * x * (4 * zz - xx - yy) * sh[:, 13] + _SH_C3[5] * z * (xx - yy) * sh[:, 14]
            + _SH_C3[6] * x * (xx - 3 * yy) * sh[:, 15])


def _pose_tensors(R, t, dtype, device):
    R = torch.as_tensor(np.asarray(R, dtype=np.float64), dtype=dtype, device=device).reshape(3, 3)
    t = torch.as_tensor(np.asarray(t, dtype=np.float64), dtype=dtype, device=device).reshape(3)
    return R, t


def project_gaussians(model: GaussianModel, camera: PinholeCamera, R, t, *, near: float = 0.01,
                      far: float = 1e10, sh_degree: int | None = None) -> dict:
    """Project the Gaussians visible in ``camera`` (differentiable, plain torch).

    Returns ``index`` (M,) of the visible Gaussians and, for them, ``means2d`` (M,2), ``conics``
    (M,3), ``colors`` (M,3), ``opacities`` (M,), ``depths`` (M,) camera z and ``extents`` (M,2)
    the pixel half-widths of their alpha >= 1/255 support.
    """
    from .render_cpu import support_extent

    dt, dev = model.means.dtype, model.means.device
    Rt, tt = _pose_tensors(R, t, dt, dev)
    W, H = int(camera.width), int(camera.height)
    fx, fy, cx, cy = float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy)
    with torch.no_grad():
        z_all = model.means @ Rt[2] + tt[2]
        keep = (z_all > near) & (z_all < far)
        index = torch.nonzero(keep).squeeze(1)
    means = model.means[index]
    p = means @ Rt.T + tt
    x, y, z = p.unbind(-1)
    # EWA: Sigma_2d = T T^T + eps I with T = J R R_q S (2x3 per Gaussian); written with broadcasting
    # instead of batched 3x3 matmuls, whose CPU backward is slow for 1e5 tiny matrices.
    tan_x, tan_y = 0.5 * W / fx, 0.5 * H / fy
    lim_xp, lim_xn = (W - cx) / fx + 0.3 * tan_x, cx / fx + 0.3 * tan_x
    lim_yp, lim_yn = (H - cy) / fy + 0.3 * tan_y, cy / fy + 0.3 * tan_y
    xc = torch.clamp(x / z, -lim_xn, lim_xp)
    yc = torch.clamp(y / z, -lim_yn, lim_yp)
    inv_z = (1.0 / z)[:, None]
    JR0 = inv_z * (fx * Rt[0] - (fx * xc)[:, None] * Rt[2])  # (M,3): row 0 of J @ R
    JR1 = inv_z * (fy * Rt[1] - (fy * yc)[:, None] * Rt[2])
    rot = quat_to_rotmat(model.quats[index])
    scales = torch.exp(model.log_scales[index])
    T0 = (JR0[:, :, None] * rot).sum(dim=1) * scales
    T1 = (JR1[:, :, None] * rot).sum(dim=1) * scales
    a = (T0 * T0).sum(-1) + EPS_2D
    b = (T0 * T1).sum(-1)
    c = (T1 * T1).sum(-1) + EPS_2D
    det = a * c - b * b
    conics = torch.stack([c / det, -b / det, a / det], dim=-1)
    means2d = torch.stack([fx * x / z + cx, fy * y / z + cy], dim=-1)
    opacities = torch.sigmoid(model.opacity_logits[index])
    degree = model.sh_degree if sh_degree is None else min(int(sh_degree), model.sh_degree)
    K = (degree + 1) ** 2
    centre = -Rt.T @ tt
    dirs = means - centre
    dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    colors = torch.clamp_min(eval_sh(degree, model.sh[index, :K], dirs) + 0.5, 0.0)
    with torch.no_grad():
        ex, ey = support_extent(a, c, opacities)
        u, v = means2d[:, 0], means2d[:, 1]
        on = (det > 0) & (ex > 0) & (u + ex > 0) & (u - ex < W) & (v + ey > 0) & (v - ey < H)
        on &= torch.isfinite(u) & torch.isfinite(v)
        sel = torch.nonzero(on).squeeze(1)
    return dict(index=index[sel], means2d=means2d[sel], conics=conics[sel], colors=colors[sel],
                opacities=opacities[sel], depths=z[sel], extents=torch.stack([ex, ey], -1)[sel])


def render_torch(model: GaussianModel, camera: PinholeCamera, R, t, background: torch.Tensor, *,
                 near: float = 0.01, sh_degree: int | None = None, want_median: bool = False) -> dict:
    """``rgb``, ``alpha``, ``depth`` (and ``median_depth``) as :func:`pipeline.gaussians.render.render`
    returns them, with ``meta``: ``means2d`` (M, 2) the projected centres, part of the graph (after
    ``retain_grad`` and ``backward`` their ``.grad`` is dL/d(means2d)), ``radii`` (M,) the larger
    half-width of each alpha support (px), ``gaussian_ids`` (M,) their indices in the model."""
    from .render_cpu import rasterize

    proj = project_gaussians(model, camera, R, t, near=near, sh_degree=sh_degree)
    rgb, alpha, depth_sum, median = rasterize(proj["means2d"], proj["conics"], proj["colors"], proj["opacities"],
                                              proj["depths"], background, proj["extents"], camera.width,
                                              camera.height, want_median)
    meta = dict(means2d=proj["means2d"], radii=proj["extents"].detach().max(dim=1).values,
                gaussian_ids=proj["index"], width=int(camera.width), height=int(camera.height))
    out = dict(rgb=rgb, alpha=alpha, depth=normalise_depth(depth_sum, alpha), meta=meta)
    if want_median:
        out["median_depth"] = median
    return out
