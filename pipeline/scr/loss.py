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


def novel_weight(iteration: int, total: int, w_max: float = _W_MAX, w_min: float = _W_MIN, start: int = 0) -> float:
    """PoI's linear decay of the novel-pixel loss weight, ``w_max`` at ``start`` (0: the paper's, the
    run's first iteration; ``scr.w_decay_from = "gate"``: the iteration the PoI gate opened) ->
    ``w_min`` at ``total``; ``w_max`` before ``start``."""
    frac = min(max((iteration - start) / max(total - start, 1), 0.0), 1.0)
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


def depth_term(coords, target, K, R, t, tau: float) -> torch.Tensor:
    """Per point: ``tau tanh(e / tau)`` of ``e``, the distance (m) of the predicted point to its depth
    point ``target`` expressed in px at that depth (``e = |X - X_d| fx / z_d``), so that it weighs
    like a reprojection error and also sees errors along the ray, which reprojection cannot.
    0 where ``target`` is NaN (no depth). ``target (N, 3)`` world."""
    has = torch.isfinite(target).all(dim=1)
    tgt = torch.where(has[:, None], target, coords.detach())
    z = (torch.einsum("nij,nj->ni", R, tgt) + t)[:, 2].clamp(min=MIN_DEPTH)
    dist = torch.sqrt(((coords - tgt) ** 2).sum(dim=1) + 1e-12)
    e = dist * K[:, 0, 0] / z
    return torch.where(has, tau * torch.tanh(e / tau), torch.zeros_like(e))


def ace_loss(coords, pixels, K, R, t, tau: float, weights: torch.Tensor | None = None,
             pseudo_depth: float = PSEUDO_DEPTH, target: torch.Tensor | None = None, depth_weight: float = 0.0):
    """ACE's loss: ``tau tanh(e / tau)`` on valid points, L1 to the point at ``pseudo_depth`` (ACE:
    10 m) of the pixel's ray on invalid ones; plus ``depth_weight`` times :func:`depth_term` where
    ``target`` has a depth point; weighted, summed and divided by the batch size.
    Returns ``(loss, error, valid)``."""
    cam, err, valid = reprojection(coords, pixels, K, R, t)
    robust = tau * torch.tanh(err / tau)
    ray = torch.stack([(pixels[:, 0] - K[:, 0, 2]) / K[:, 0, 0], (pixels[:, 1] - K[:, 1, 2]) / K[:, 1, 1],
                       torch.ones_like(err)], dim=1)
    pseudo = (cam - float(pseudo_depth) * ray).abs().sum(dim=1)
    per_point = torch.where(valid, robust, pseudo)
    if target is not None and depth_weight > 0:
        per_point = per_point + float(depth_weight) * depth_term(coords, target, K, R, t, tau)
    if weights is not None:
        per_point = per_point * weights
    return per_point.sum() / max(len(per_point), 1), err.detach(), valid.detach()
