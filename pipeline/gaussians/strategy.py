"""Adaptive density control of 3DGS training as a strategy object (INRIA's recipe, gsplat's shape).

The trainer calls :meth:`DefaultStrategy.step_pre_backward` with the render's ``meta`` before
``loss.backward()`` and :meth:`DefaultStrategy.step_post_backward` after the optimizer step. The
strategy accumulates, per Gaussian, the norm of the screen-space gradient dL/d(means2d) in NDC
units and the largest screen radius (:class:`DensifyStats`), from whichever backend rendered
(``meta`` of :func:`pipeline.gaussians.render.render`), and on its schedule clones small / splits
large Gaussians whose mean gradient is large, prunes transparent ones (and, after the first
opacity reset, those huge on screen or in the world), and resets opacities.

The parameters are a dict of leaf tensors (:data:`PARAM_NAMES`) with one Adam param group each,
named after it; growing or pruning swaps the tensors and their Adam moments together.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .model import quat_to_rotmat

PARAM_NAMES = ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest")


@dataclass
class DensifyStats:
    """Per-Gaussian statistics accumulated between densification steps."""

    grad_accum: torch.Tensor  # sum of screen-space gradient norms (NDC units)
    denom: torch.Tensor  # number of renders in which the Gaussian was visible
    max_radii: torch.Tensor  # largest screen radius seen (pixels)

    @classmethod
    def zeros(cls, n: int, device=None) -> "DensifyStats":
        return cls(torch.zeros(n, device=device), torch.zeros(n, device=device), torch.zeros(n, device=device))

    def add(self, grad_norm: torch.Tensor, visible: torch.Tensor, radii: torch.Tensor) -> None:
        self.grad_accum[visible] += grad_norm[visible]
        self.denom[visible] += 1
        self.max_radii[visible] = torch.maximum(self.max_radii[visible], radii[visible].to(self.max_radii.dtype))

    def mean_grad(self) -> torch.Tensor:
        g = self.grad_accum / self.denom.clamp(min=1)
        g[self.denom == 0] = 0.0
        return g

    def reset(self, n: int) -> None:
        """Fresh zero statistics for ``n`` Gaussians (after the model changed size)."""
        fresh = DensifyStats.zeros(n, self.grad_accum.device)
        self.grad_accum, self.denom, self.max_radii = fresh.grad_accum, fresh.denom, fresh.max_radii

    def to_dict(self) -> dict:
        return {"grad_accum": self.grad_accum, "denom": self.denom, "max_radii": self.max_radii}


@dataclass
class DefaultStrategy:
    """INRIA's densification schedule and thresholds (the :class:`~pipeline.gaussians.config.TrainConfig`
    fields of the same names, :meth:`from_config`); steps are 0-based iterations."""

    densify_from: int
    densify_until: int
    densify_every: int
    opacity_reset_every: int
    densify_grad_threshold: float = 2e-4  # norm of the mean-position gradient in NDC units
    percent_dense: float = 0.01  # clone below, split above this fraction of the scene extent
    prune_opacity: float = 0.005
    max_screen_size: float = 20.0  # pixels; applied after the first opacity reset
    max_world_size: float = 0.1  # fraction of the scene extent
    max_gaussians: int = 0  # 0: no cap

    @classmethod
    def from_config(cls, config) -> "DefaultStrategy":
        return cls(**{name: getattr(config, name) for name in cls.__dataclass_fields__})

    def initialize_state(self, n: int, device=None) -> DensifyStats:
        return DensifyStats.zeros(n, device)

    def step_pre_backward(self, meta: dict) -> None:
        """Keep the gradient of the render's 2D means (a non-leaf tensor of the graph)."""
        m = meta.get("means2d")
        if isinstance(m, torch.Tensor) and m.requires_grad and not m.is_leaf:
            m.retain_grad()

    def step_post_backward(self, params: dict, optimizer, state: DensifyStats, step: int, meta: dict, *,
                           extent: float, generator: torch.Generator | None = None) -> dict:
        """Accumulate ``meta``'s statistics, then densify / prune and reset opacities when the
        schedule says so; returns the counts ``cloned``, ``split``, ``pruned`` of this step."""
        counts = {"cloned": 0, "split": 0, "pruned": 0}
        if step >= self.densify_until:
            return counts
        self.update_state(state, meta, len(params["means"]))
        it1 = step + 1
        if it1 < self.densify_until and it1 > self.densify_from and it1 % self.densify_every == 0:
            res = self.densify_and_prune(params, optimizer, state, extent,
                                         prune_screen=it1 > self.opacity_reset_every, generator=generator)
            counts = {k: res[k] for k in counts}
            state.reset(len(params["means"]))
        if it1 < self.densify_until and it1 % self.opacity_reset_every == 0:
            reset_opacity(params, optimizer)
        return counts

    @staticmethod
    def update_state(state: DensifyStats, meta: dict, n: int) -> None:
        """Add one render's screen-space gradient norms (NDC units: pixels times (W/2, H/2), as
        INRIA) and radii; a Gaussian counts as seen where its radius is positive."""
        m = meta["means2d"]
        device = state.grad_accum.device
        if m.grad is None:  # nothing reached the loss (no Gaussian on screen)
            return
        scale = torch.tensor([meta["width"] / 2.0, meta["height"] / 2.0], device=m.grad.device)
        norm = (m.grad.reshape(-1, 2) * scale).norm(dim=1).float().to(device)
        radii = meta["radii"].reshape(-1).float().to(device)
        ids = meta.get("gaussian_ids")
        if ids is not None:  # rows of the projected Gaussians only: scatter to one per Gaussian
            ids = ids.to(device)
            norm = torch.zeros(n, device=device).index_copy_(0, ids, norm)
            radii = torch.zeros(n, device=device).index_copy_(0, ids, radii)
        state.add(norm, radii > 0, radii)

    def densify_and_prune(self, params: dict, optimizer, stats: DensifyStats, extent: float, *,
                          prune_screen: bool, generator: torch.Generator | None = None) -> dict:
        """Clone / split / prune as INRIA 3DGS does; returns the counts and the new ``count``.

        Gaussians with mean screen-space gradient >= threshold are cloned when small (max scale
        <= ``percent_dense * extent``) and split into two samples of 1/1.6 the scale when large.
        Then transparent ones (opacity < ``prune_opacity``) are removed, and, with
        ``prune_screen``, those larger than ``max_screen_size`` pixels on screen or
        ``max_world_size * extent`` in the world.
        """
        with torch.no_grad():
            grads = stats.mean_grad()
            n0 = len(grads)
            device = grads.device
            scales = params["log_scales"].exp().max(dim=1).values
            candidates = grads >= self.densify_grad_threshold
            if self.max_gaussians:
                room = max(0, self.max_gaussians - n0)
                idx = torch.nonzero(candidates).squeeze(1)
                if len(idx) > room:  # keep the largest gradients (a split adds one, a clone one)
                    top = grads[idx].topk(room).indices
                    candidates = torch.zeros_like(candidates)
                    candidates[idx[top]] = True
            small = scales <= self.percent_dense * extent
            clone = candidates & small
            split = candidates & ~small
            # clone: exact copies
            new = {n: params[n].detach()[clone].clone() for n in PARAM_NAMES}
            # split: two samples from the Gaussian, scale / 1.6; the original is removed below
            n_split = int(split.sum())
            if n_split:
                s = params["log_scales"].detach()[split].exp().repeat(2, 1)
                rot = quat_to_rotmat(params["quats"].detach()[split]).repeat(2, 1, 1)
                noise = torch.randn(s.shape, generator=generator).to(device) * s  # drawn on the CPU: same on any device
                samples = {n: params[n].detach()[split].repeat((2,) + (1,) * (params[n].dim() - 1)) for n in PARAM_NAMES}
                samples["means"] = samples["means"] + torch.bmm(rot, noise.unsqueeze(-1)).squeeze(-1)
                samples["log_scales"] = torch.log(s / 1.6)
                new = {n: torch.cat([new[n], samples[n]]) for n in PARAM_NAMES}
            n_new = len(new["means"])
            if n_new:
                append_gaussians(optimizer, params, new)
            # prune
            drop = torch.cat([split, torch.zeros(n_new, dtype=torch.bool, device=device)])
            drop |= torch.sigmoid(params["opacity_logits"].detach()) < self.prune_opacity
            if prune_screen:
                radii = torch.cat([stats.max_radii, torch.zeros(n_new, device=device)])
                drop |= radii > self.max_screen_size
                drop |= params["log_scales"].detach().exp().max(dim=1).values > self.max_world_size * extent
            if bool(drop.all()):  # never prune everything: keep the most opaque one
                drop[torch.argmax(params["opacity_logits"].detach())] = False
            keep_gaussians(optimizer, params, ~drop)
            n_clone, n_pruned = int(clone.sum()), int(drop.sum()) - n_split
        return {"cloned": n_clone, "split": n_split, "pruned": n_pruned, "count": len(params["means"])}


# ---------------------------------------------------------------- parameter + optimizer surgery

def _replace_in_optimizer(optimizer, params, make_param, make_state) -> None:
    """Swap every parameter (and its Adam moments) for a resized one."""
    for group in optimizer.param_groups:
        name = group["name"]
        old = group["params"][0]
        new = torch.nn.Parameter(make_param(name, old.detach()))
        state = optimizer.state.pop(old, None)
        if state:
            for key in ("exp_avg", "exp_avg_sq"):
                state[key] = make_state(state[key])
            optimizer.state[new] = state
        group["params"][0] = new
        params[name] = new


def append_gaussians(optimizer, params, new: dict[str, torch.Tensor]) -> None:
    """Append Gaussians (with zero Adam moments)."""
    m = len(new["means"])
    _replace_in_optimizer(
        optimizer, params,
        lambda name, old: torch.cat([old, new[name].to(old.dtype)]),
        lambda s: torch.cat([s, torch.zeros((m,) + s.shape[1:], dtype=s.dtype, device=s.device)]),
    )


def keep_gaussians(optimizer, params, keep: torch.Tensor) -> None:
    """Keep only the Gaussians where the boolean mask ``keep`` is true."""
    _replace_in_optimizer(optimizer, params, lambda name, old: old[keep], lambda s: s[keep])


def reset_opacity(params, optimizer, ceiling: float = 0.01) -> None:
    """Clamp every opacity to at most ``ceiling`` and clear its Adam moments (INRIA's reset)."""
    with torch.no_grad():
        logits = params["opacity_logits"].detach()
        capped = torch.minimum(logits, torch.logit(torch.tensor(ceiling, device=logits.device)))
    _replace_in_optimizer(
        optimizer, params,
        lambda name, old: capped if name == "opacity_logits" else old,
        lambda s: s,
    )
    p = params["opacity_logits"]
    state = optimizer.state.get(p)
    if state:
        state["exp_avg"].zero_()
        state["exp_avg_sq"].zero_()
