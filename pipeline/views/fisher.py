"""FisherRF next-best-view selection by expected information gain (bpy-free, needs torch).

Following method.md: the diagonal Fisher of the Gaussian parameters (positions, SH colours,
scales, opacities; rotations excluded by default) for a view is ``H = sum over pixels of
(d pixel / d param)^2``. With plain autograd it is estimated without bias by backpropagating
random +-1 weights per pixel and channel and squaring the parameter gradient
(``E[(J^T v)^2] = diag(J^T J)``), averaged over a few probes. A candidate's score is
``sum(H_c / (H_train + lambda))``; views are picked greedily, each pick's ``H`` joining ``H_train``.

The renderer is ``render_fn(model, camera, R, t) -> {"rgb": (H, W, 3), ...}`` (differentiable);
by default :func:`pipeline.gaussians.render.render`.
"""
from __future__ import annotations

import numpy as np

from ..core.capture import View
from ..core.errors import StageError
from .common import progress_bar, render_camera

FISHER_PARAMETERS = ("means", "sh", "log_scales", "opacity_logits")
# Candidate Fisher vectors are kept in memory as bfloat16 (fp32 range, 3 significant digits).
DEFAULT_MEMORY_BUDGET = 4 * 1024**3


def _default_render():
    from ..gaussians.render import render

    return render


def _probe_seed(seed: int, index: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


def view_fisher(model, view: View, *, render_fn=None, long_side: int = 64, probes: int = 2, seed: int = 0,
                parameters=FISHER_PARAMETERS):
    """Estimated diagonal Fisher of ``parameters`` for one view: a flat float32 tensor.

    The view is rendered at ``long_side`` pixels on its longer side; ``probes`` random +-1 probes
    (seeded by ``seed``) are averaged.
    """
    import torch

    render_fn = render_fn or _default_render()
    work = model.detach().clone()
    params = [getattr(work, n).requires_grad_(True) for n in parameters]
    cam = render_camera(view.camera, long_side)
    gen = torch.Generator().manual_seed(seed)
    with torch.enable_grad():
        rgb = render_fn(work, cam, view.R, view.t)["rgb"]
        total = [torch.zeros_like(p) for p in params]
        for k in range(probes):
            v = (torch.randint(0, 2, rgb.shape, generator=gen) * 2 - 1).to(dtype=rgb.dtype, device=rgb.device)
            grads = torch.autograd.grad(rgb, params, grad_outputs=v, retain_graph=k < probes - 1, allow_unused=True)
            for acc, g in zip(total, grads):
                if g is not None:
                    acc += g.detach() ** 2
    return torch.cat([(acc / probes).reshape(-1) for acc in total]).float().cpu()


def information_gain(H_candidates, H_train, lam: float = 1e-6, chunk: int = 64):
    """Scores ``sum(H_c / (H_train + lam))`` for the rows of ``H_candidates`` (float64 numpy array)."""
    import torch

    inv = 1.0 / (H_train.double() + lam)
    scores = []
    for i in range(0, H_candidates.shape[0], chunk):
        scores.append((H_candidates[i:i + chunk].double() * inv).sum(dim=1))
    return torch.cat(scores).numpy()


def select_next_best_views(model, train_views: list[View], candidates: list[View], count: int, *, render_fn=None,
                           long_side: int = 64, probes: int = 2, lam: float = 1e-6, seed: int = 0,
                           memory_budget: int = DEFAULT_MEMORY_BUDGET, progress: bool = False,
                           return_scores: bool = False):
    """Indices into ``candidates`` of ``count`` views picked greedily by expected information gain.

    ``train_views`` (mapping views, and any novel views already kept) form the initial ``H_train``.
    With ``return_scores`` also returns each pick's score at the time it was picked.
    """
    import torch

    render_fn = render_fn or _default_render()
    count = min(int(count), len(candidates))
    n_params = sum(getattr(model, n).numel() for n in FISHER_PARAMETERS)
    need = n_params * 2 * len(candidates)
    if need > memory_budget:
        raise StageError(f"Fisher sampling would hold {need / 1024**3:.1f} GiB of candidate information for "
                         f"{len(candidates)} candidates and {model.num_gaussians} Gaussians; use fewer candidates "
                         f"(budget {memory_budget / 1024**3:.1f} GiB)")
    kw = dict(render_fn=render_fn, long_side=long_side, probes=probes)
    H_train = torch.zeros(n_params, dtype=torch.float64)
    bar = progress_bar(len(train_views) + len(candidates), "Fisher information", progress)
    for i, v in enumerate(train_views):
        H_train += view_fisher(model, v, seed=_probe_seed(seed, i), **kw).double()
        bar.update(1)
    H_cand = torch.empty((len(candidates), n_params), dtype=torch.bfloat16)
    for i, v in enumerate(candidates):
        H_cand[i] = view_fisher(model, v, seed=_probe_seed(seed, len(train_views) + i), **kw).to(torch.bfloat16)
        bar.update(1)
    bar.close()
    picked, picked_scores = [], []
    available = np.ones(len(candidates), dtype=bool)
    for _ in range(count):
        scores = information_gain(H_cand, H_train, lam)
        scores[~available] = -np.inf
        best = int(np.argmax(scores))
        picked.append(best)
        picked_scores.append(float(scores[best]))
        available[best] = False
        H_train += H_cand[best].double()
    return (picked, picked_scores) if return_scores else picked
