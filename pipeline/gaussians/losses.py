"""Training losses and image metrics: L1 + D-SSIM (3DGS), the relative depth error, PSNR."""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

def _gaussian_window(size: int, sigma: float, channels: int, dtype, device) -> torch.Tensor:
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2.0
    g = torch.exp(-(x ** 2) / (2 * sigma ** 2))
    g = g / g.sum()
    return (g[:, None] @ g[None, :]).expand(channels, 1, size, size).contiguous()


def ssim(img1: torch.Tensor, img2: torch.Tensor, window_size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """Mean SSIM of two (H, W, C) images in [0, 1] (Gaussian window 11 / 1.5, as in 3DGS)."""
    a = img1.permute(2, 0, 1)[None]
    b = img2.permute(2, 0, 1)[None]
    c = a.shape[1]
    w = _gaussian_window(window_size, sigma, c, a.dtype, a.device)
    pad = window_size // 2
    mu1 = F.conv2d(a, w, padding=pad, groups=c)
    mu2 = F.conv2d(b, w, padding=pad, groups=c)
    mu1_sq, mu2_sq, mu12 = mu1 * mu1, mu2 * mu2, mu1 * mu2
    s1 = F.conv2d(a * a, w, padding=pad, groups=c) - mu1_sq
    s2 = F.conv2d(b * b, w, padding=pad, groups=c) - mu2_sq
    s12 = F.conv2d(a * b, w, padding=pad, groups=c) - mu12
    C1, C2 = 0.01 ** 2, 0.03 ** 2
    ssim_map = ((2 * mu12 + C1) * (2 * s12 + C2)) / ((mu1_sq + mu2_sq + C1) * (s1 + s2 + C2))
    return ssim_map.mean()


def photometric_loss(render: torch.Tensor, target: torch.Tensor, lambda_dssim: float = 0.2) -> torch.Tensor:
    """3DGS loss ``(1 - lambda) L1 + lambda (1 - SSIM)`` on (H, W, 3) images."""
    l1 = (render - target).abs().mean()
    return (1.0 - lambda_dssim) * l1 + lambda_dssim * (1.0 - ssim(render, target))


def depth_loss(depth: torch.Tensor, alpha: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean relative depth error ``|D - D*| / D*`` over pixels with a valid target (> 0) that the
    render covers (alpha > 0.5); 0 when there are none."""
    ok = (target > 0) & (alpha.detach() > 0.5)
    if not bool(ok.any()):
        return depth.sum() * 0.0
    return ((depth[ok] - target[ok]).abs() / target[ok]).mean()


def psnr(render, target, mask=None) -> float:
    """PSNR in dB of two images in [0, 1] (numpy or torch); with a (H, W) boolean ``mask``, over
    the masked pixels only."""
    a = torch.as_tensor(render, dtype=torch.float64).clamp(0, 1)
    b = torch.as_tensor(target, dtype=torch.float64)
    sq = (a - b) ** 2
    if mask is not None:
        m = torch.as_tensor(np.asarray(mask, dtype=bool))
        if tuple(m.shape) != tuple(sq.shape[:2]):
            raise ValueError(f"mask of shape {tuple(m.shape)} for an image of {tuple(sq.shape[:2])}")
        if not bool(m.any()):
            return float("nan")
        sq = sq[m]
    mse = float(sq.mean())
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)


def training_loss(rgb: torch.Tensor, target: torch.Tensor, lambda_dssim: float, *, depth: torch.Tensor | None = None,
                  alpha: torch.Tensor | None = None, depth_target: torch.Tensor | None = None,
                  depth_weight: float = 0.0) -> torch.Tensor:
    """The trainer's loss of one view: :func:`photometric_loss`, plus ``depth_weight`` times
    :func:`depth_loss` when the view has a depth target."""
    loss = photometric_loss(rgb, target, lambda_dssim)
    if depth_target is not None:
        loss = loss + depth_weight * depth_loss(depth, alpha, depth_target)
    return loss
