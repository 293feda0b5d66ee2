"""CUDA backend: ``gsplat.rasterization`` (gsplat 1.5, Apache-2.0), with the CPU backend's conventions.

gsplat shares the conventions of :mod:`pipeline.gaussians.render`: pixel centres at +0.5 (so the
COLMAP ``K`` is passed unchanged), world-to-camera ``viewmats``, eps2d 0.3, SH towards the camera
centre with +0.5 and clamp at 0, alpha threshold 1/255 and cap 0.99 ("classic" mode).
Depth is requested accumulated (``RGB+D``) and normalised here exactly as the CPU backend does.
gsplat's own ``meta`` gives the densification statistics: ``means2d`` (its 2D means, whose
``.grad`` after ``retain_grad`` and ``backward`` is the screen-space gradient) and ``radii``.
gsplat compiles its CUDA code on first use; it needs a CUDA device.
"""
from __future__ import annotations

import numpy as np
import torch

from ..core.camera import PinholeCamera
from ..core.errors import StageError
from .model import GaussianModel


def render_gsplat(model: GaussianModel, camera: PinholeCamera, R, t, *, background: torch.Tensor, near: float = 0.01,
                  far: float = 1e10, sh_degree: int | None = None) -> dict:
    if not torch.cuda.is_available():
        raise StageError("the gsplat backend needs a CUDA GPU (torch.cuda.is_available() is False); use backend='cpu'")
    try:
        from gsplat import rasterization
    except Exception as exc:  # ImportError, or a broken CUDA extension
        raise StageError(f"the gsplat backend needs the gsplat package (pip install gsplat==1.5.3): {exc}") from exc
    from .depth import normalise_depth

    dev, dt = model.means.device, model.means.dtype
    if dev.type != "cuda":
        raise StageError(f"the gsplat backend needs the model on a CUDA device, not {dev} (model.to('cuda'))")
    viewmat = torch.eye(4, dtype=dt, device=dev)
    viewmat[:3, :3] = torch.as_tensor(np.asarray(R, dtype=np.float64).reshape(3, 3), dtype=dt, device=dev)
    viewmat[:3, 3] = torch.as_tensor(np.asarray(t, dtype=np.float64).reshape(3), dtype=dt, device=dev)
    K = torch.as_tensor(camera.K, dtype=dt, device=dev)
    degree = model.sh_degree if sh_degree is None else min(int(sh_degree), model.sh_degree)
    colors, alphas, info = rasterization(
        means=model.means,
        quats=model.quats,  # gsplat normalises quaternions itself
        scales=torch.exp(model.log_scales),
        opacities=torch.sigmoid(model.opacity_logits),
        colors=model.sh,
        viewmats=viewmat[None],
        Ks=K[None],
        width=int(camera.width),
        height=int(camera.height),
        near_plane=float(near),
        far_plane=float(far),
        eps2d=0.3,
        sh_degree=degree,
        packed=False,
        tile_size=16,
        render_mode="RGB+D",
        rasterize_mode="classic",
        camera_model="pinhole",
    )
    colors, alpha = colors[0], alphas[0, ..., 0]
    rgb = colors[..., :3] + (1.0 - alpha)[..., None] * background.to(device=dev, dtype=dt)
    radii = info["radii"][0]
    if radii.dim() == 2:  # gsplat >= 1.5 reports (x, y) radii per Gaussian
        radii = radii.max(dim=-1).values
    # means2d stays gsplat's (1, N, 2) tensor: only that one is in the graph (a view of it gets no grad)
    meta = dict(means2d=info["means2d"], radii=radii.float(), gaussian_ids=None, width=int(camera.width),
                height=int(camera.height))
    return dict(rgb=rgb, alpha=alpha, depth=normalise_depth(colors[..., 3], alpha), meta=meta)
