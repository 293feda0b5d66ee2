"""ACE's reprojection loss with the PoI novel-pixel weight schedule (bpy-free, torch).

Pixels are in COLMAP's convention (top-left pixel centre at (0.5, 0.5)); poses world-to-camera.
"""
from __future__ import annotations

import math

import torch

from ..core.config import CONSTANTS, SCHEMA

# ACE's fixed constants and the schedules' defaults: documented in the config schema (docs/config.md)
MIN_DEPTH = CONSTANTS["scr.loss.min_depth"].value
MAX_DEPTH = CONSTANTS["scr.loss.max_depth"].value
MAX_REPROJECTION = CONSTANTS["scr.loss.max_reprojection"].value
PSEUDO_DEPTH = SCHEMA["scr.pseudo_depth"].default
_TAU_START, _TAU_END = SCHEMA["scr.tau_start"].default, SCHEMA["scr.tau_end"].default
_W_MAX, _W_MIN = SCHEMA["scr.w_max"].default, SCHEMA["scr.w_min"].default


def circle_tau(iteration: int, total: int, start: float = _TAU_START, end: float = _TAU_END) -> float:
    """ACE's "circle" schedule of the tanh threshold: ``start + end`` px at 0, ``end`` px at ``total``."""
    w = min(max(iteration / max(total, 1), 0.0), 1.0)
    w = 1.0 - math.sqrt(max(0.0, 1.0 - w * w))
    return (1.0 - w) * start + end


def novel_weight(iteration: int, total: int, w_max: float = _W_MAX, w_min: float = _W_MIN) -> float:
    """PoI's linear decay of the novel-pixel loss weight, ``w_max`` -> ``w_min``."""
    frac = min(max(iteration / max(total, 1), 0.0), 1.0)
    return w_max - frac * (w_max - w_min)


def reprojection(coords: torch.Tensor, pixels: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor):
    """Per-point camera coordinates, L1 reprojection error (px) and ACE validity.

    ``coords (N, 3)`` world, ``pixels (N, 2)``, ``K (N, 3, 3)``, ``R (N, 3, 3)``, ``t (N, 3)``.
    Returns ``(cam (N, 3), error (N,), valid (N,) bool)``.
    """
    cam = torch.einsum("nij,nj->ni", R, coords) + t
    z = cam[:, 2]
    zs = torch.where(z.abs() < 1e-6, torch.full_like(z, 1e-6), z)
    u = K[:, 0, 0] * cam[:, 0] / zs + K[:, 0, 2]
    v = K[:, 1, 1] * cam[:, 1] / zs + K[:, 1, 2]
    err = (u - pixels[:, 0]).abs() + (v - pixels[:, 1]).abs()
    valid = (z > MIN_DEPTH) & (z < MAX_DEPTH) & (err < MAX_REPROJECTION)
    return cam, err, valid


def ace_loss(coords, pixels, K, R, t, tau: float, weights: torch.Tensor | None = None,
             pseudo_depth: float = PSEUDO_DEPTH):
    """ACE's loss: ``tau tanh(e / tau)`` on valid points, L1 to the point at ``pseudo_depth`` (ACE:
    10 m) of the pixel's ray on invalid ones; weighted, summed and divided by the batch size.
    Returns ``(loss, error, valid)``."""
    cam, err, valid = reprojection(coords, pixels, K, R, t)
    robust = tau * torch.tanh(err / tau)
    ray = torch.stack([(pixels[:, 0] - K[:, 0, 2]) / K[:, 0, 0], (pixels[:, 1] - K[:, 1, 2]) / K[:, 1, 1],
                       torch.ones_like(err)], dim=1)
    pseudo = (cam - float(pseudo_depth) * ray).abs().sum(dim=1)
    per_point = torch.where(valid, robust, pseudo)
    if weights is not None:
        per_point = per_point * weights
    return per_point.sum() / max(len(per_point), 1), err.detach(), valid.detach()
