"""The renderers' depth convention (shared by every backend): the expected camera z, the
alpha-weighted depth sum divided by the accumulated opacity where a pixel is hit, else 0."""
from __future__ import annotations

import torch

DEPTH_ALPHA_MIN = 1e-6


def normalise_depth(depth_sum: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Expected depth ``depth_sum / alpha`` where ``alpha > 1e-6``, else 0 (see module doc)."""
    hit = alpha > DEPTH_ALPHA_MIN
    return torch.where(hit, depth_sum / torch.where(hit, alpha, torch.ones_like(alpha)), torch.zeros_like(alpha))
