"""3D Gaussian Splatting trainer (bpy-free, torch): the INRIA recipe plus exposure compensation.

* Initialisation from the capture's sparse points (or random points in the camera frusta when the
  capture has none), L1 + D-SSIM loss (lambda 0.2), SH degree raised step by step, adaptive
  densification (clone small / split large Gaussians whose view-space positional gradient is
  large) and pruning (transparent, huge on screen or in the world), periodic opacity reset.
* Per-image exposure: :class:`pipeline.gaussians.exposure.ExposureModel` maps each render through an affine
  colour transform predicted from the training image's luminance histogram.
* Resumable checkpoints (atomic), a job entry point :func:`run_job` for background jobs, and the
  plain API :func:`train_gaussians`.

The schedule is INRIA's for 30k iterations scaled to the run (:func:`schedule`, CPU training of a
small scene at reduced resolution); the settings that are config keys default to the schema's.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..core.atomic import torch_save_atomic
from ..core.camera import PinholeCamera, resize_nearest
from ..core.config import check_value, schema_default
from ..core.errors import ConfigError, InputError, StageError
from .exposure import ExposureModel, luminance_histogram, save_exposure_model
from .model import GaussianModel, write_ply

SH_C0 = 0.28209479177387814
PARAM_NAMES = ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest")
CHECKPOINT_FORMAT = "poi-3dgs-checkpoint-1"


# ============================================================================ configuration

# TrainConfig fields that are config keys (``[gaussians]``): their defaults and ranges are the schema's.
SCHEMA_FIELDS = {"iterations": "gaussians.iterations", "max_side": "gaussians.max_side",
                 "sh_degree": "gaussians.sh_degree", "max_gaussians": "gaussians.max_gaussians",
                 "backend": "gaussians.backend", "seed": "gaussians.seed", "lambda_depth": "gaussians.depth_weight"}
INRIA_ITERATIONS = 30_000  # the run INRIA's schedule below is written for
# The schedule: INRIA's values at 30k iterations, scaled to the run (same fractions), with floors
# for short runs: densification starts after and is spaced by at least 50 steps (statistics over
# enough renders; more often, a 300-step run grew its model 80x), and opacity is reset at most every
# 500 iterations (it needs that long to recover), so runs shorter than that never reset.
SCHEDULE = {"sh_increase_every": (1000, 1), "densify_from": (500, 50), "densify_until": (15_000, 2),
            "densify_every": (100, 50), "opacity_reset_every": (3000, 500)}


def _d(name: str):
    return schema_default(SCHEMA_FIELDS[name])


def schedule(iterations: int) -> dict:
    """:data:`SCHEDULE` scaled to ``iterations``: INRIA's values at 30k, each at least its floor."""
    f = int(iterations) / INRIA_ITERATIONS
    return {name: max(floor, round(value * f)) for name, (value, floor) in SCHEDULE.items()}


@dataclass
class TrainConfig:
    """Settings of one training run. The fields that are ``gaussians.*`` config keys
    (:data:`SCHEMA_FIELDS`) default to the schema's values; the schedule fields left unset (None)
    follow :func:`schedule` for ``iterations``; the rest are INRIA's 3DGS recipe."""

    iterations: int = _d("iterations")
    # Resolution: images are divided by ``downscale``, then capped so the longest side <= max_side (0: no cap).
    downscale: float = 1.0
    max_side: int = _d("max_side")
    sh_degree: int = _d("sh_degree")
    sh_increase_every: int | None = None
    lambda_dssim: float = 0.2
    # Learning rates (means: times the scene extent, decayed exponentially to the final value).
    lr_means: float = 1.6e-4
    lr_means_final: float = 1.6e-6
    lr_sh_dc: float = 2.5e-3
    lr_sh_rest: float = 2.5e-3 / 20
    lr_opacity: float = 0.05
    lr_scales: float = 5e-3
    lr_quats: float = 1e-3
    # Densification and pruning (the schedule fields: None follows :func:`schedule`).
    densify_from: int | None = None
    densify_until: int | None = None
    densify_every: int | None = None
    densify_grad_threshold: float = 2e-4  # norm of the mean-position gradient in NDC units
    percent_dense: float = 0.01  # clone below, split above this fraction of the scene extent
    opacity_reset_every: int | None = None
    prune_opacity: float = 0.005
    max_screen_size: float = 20.0  # pixels (at training resolution); applied after the first reset
    max_world_size: float = 0.1  # fraction of the scene extent
    max_gaussians: int = _d("max_gaussians")  # 0: no cap; otherwise densification keeps the count below it
    init_opacity: float = 0.1
    # Initialisation when the capture has no sparse points.
    random_init_points: int = 20_000
    # Depth supervision (when the trainer is given depth maps registered to the images): relative
    # L1 error of the rendered expected depth where the render covers the pixel, weighted from
    # lambda_depth down to lambda_depth * lambda_depth_final_ratio (exponential, as INRIA's depth
    # regularisation); 0 turns it off.
    lambda_depth: float = _d("lambda_depth")
    lambda_depth_final_ratio: float = 0.01
    # Exposure compensation.
    exposure: bool = True
    exposure_hidden: int = 64
    lr_exposure: float = 1e-3
    # Rendering.
    background: tuple = (0.0, 0.0, 0.0)
    backend: str = _d("backend")
    # Run control.
    seed: int = _d("seed")
    checkpoint_every: int = 0  # 0: only on cancel and at the end
    num_threads: int = 0  # torch CPU threads; 0 leaves torch's setting alone
    log_every: int = 10

    def __post_init__(self):
        for name, value in schedule(self.iterations).items():
            if getattr(self, name) is None:
                setattr(self, name, value)

    @classmethod
    def for_iterations(cls, iterations: int, **overrides) -> "TrainConfig":
        """The config of a run of ``iterations`` (:func:`schedule`), with ``overrides``."""
        return cls(iterations=int(iterations), **overrides)

    @classmethod
    def from_config(cls, gaussians: dict, **overrides) -> "TrainConfig":
        """The config of a ``[gaussians]`` section (checked by the schema; keys it leaves out keep
        the schema's defaults), with ``overrides`` of the other fields."""
        keys = {f: k.split(".", 1)[1] for f, k in SCHEMA_FIELDS.items()}
        return cls.from_dict({**{f: gaussians[k] for f, k in keys.items() if k in gaussians}, **overrides})

    @classmethod
    def from_dict(cls, data: dict) -> "TrainConfig":
        """A config from its fields; an unknown one, or a config key's value outside the schema's
        type and range, is a ConfigError naming it."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError("gaussians", f"unknown training settings: {', '.join(unknown)}")
        data = {k: check_value(SCHEMA_FIELDS[k], v) if k in SCHEMA_FIELDS else v for k, v in data.items()}
        if "background" in data:
            data["background"] = tuple(float(x) for x in data["background"])
        return cls(**data)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["background"] = list(self.background)
        return d


def position_lr(config: TrainConfig, iteration: int, extent: float) -> float:
    """Exponential decay from ``lr_means`` to ``lr_means_final`` (times the extent) over the run."""
    t = min(max(iteration / max(1, config.iterations), 0.0), 1.0)
    lr = math.exp(math.log(config.lr_means) * (1 - t) + math.log(config.lr_means_final) * t)
    return lr * extent


def active_sh_degree(config: TrainConfig, iteration: int) -> int:
    """SH degree used at ``iteration``: starts at 0, +1 every ``sh_increase_every`` iterations."""
    return min(config.sh_degree, iteration // max(1, config.sh_increase_every))


# ============================================================================ losses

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


def depth_weight(config: "TrainConfig", iteration: int) -> float:
    """``lambda_depth`` decayed exponentially to ``lambda_depth * lambda_depth_final_ratio``."""
    if config.lambda_depth <= 0:
        return 0.0
    t = min(max(iteration / max(1, config.iterations), 0.0), 1.0)
    return float(config.lambda_depth * config.lambda_depth_final_ratio ** t)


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


# ============================================================================ images

def training_size(camera: PinholeCamera, config: TrainConfig) -> tuple[int, int]:
    """(width, height) used for training a view with ``camera``."""
    w, h = camera.width / config.downscale, camera.height / config.downscale
    if config.max_side and max(w, h) > config.max_side:
        s = config.max_side / max(w, h)
        w, h = w * s, h * s
    return max(1, int(round(w))), max(1, int(round(h)))


def load_image(path, size: tuple[int, int] | None = None, camera: PinholeCamera | None = None,
               camera_id=None) -> np.ndarray:
    """An RGB image as float32 (H, W, 3) in [0, 1], resized (area filter) to ``size = (W, H)``.
    With ``camera``, the file must be the camera's size or a uniform scaling of it
    (:func:`pipeline.io.datasets.check_image_size`): resizing another one would stretch it."""
    import cv2

    from ..io.datasets import check_image_size

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "image file not found")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(path, "cannot decode image (not a supported image file)")
    if camera is not None:
        check_image_size(path, bgr.shape[1], bgr.shape[0], camera, camera_id)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if size is not None and (rgb.shape[1], rgb.shape[0]) != tuple(size):
        rgb = cv2.resize(rgb, tuple(int(s) for s in size), interpolation=cv2.INTER_AREA)
    return rgb.astype(np.float32) / 255.0


def _as_float_image(img, size: tuple[int, int], name: str, camera: PinholeCamera | None = None) -> np.ndarray:
    import cv2

    from ..io.datasets import check_image_size

    a = np.asarray(img)
    if a.ndim != 3 or a.shape[2] < 3:
        raise InputError(name, f"image must be (H, W, 3), got shape {a.shape}")
    if camera is not None:
        check_image_size(name, a.shape[1], a.shape[0], camera)
    a = a[..., :3]
    a = a.astype(np.float32) / 255.0 if a.dtype == np.uint8 else a.astype(np.float32)
    if (a.shape[1], a.shape[0]) != tuple(size):
        a = cv2.resize(a, tuple(size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(a)


# ============================================================================ scene set-up

def scene_extent(views) -> float:
    """INRIA's normalisation radius: 1.1 x the largest camera distance from the cameras' mean."""
    c = np.array([v.centre for v in views]).reshape(-1, 3)
    r = float(np.linalg.norm(c - c.mean(axis=0), axis=1).max()) * 1.1 if len(c) else 0.0
    return r if r > 1e-6 else 1.0


def random_points_in_frusta(views, n_points: int, near: float = 0.1, far: float = 5.0,
                            seed: int = 0) -> np.ndarray:
    """Uniform random points inside the views' frusta between ``near`` and ``far`` (world frame)."""
    rng = np.random.default_rng(seed)
    per = np.full(len(views), n_points // max(1, len(views)))
    per[: n_points - per.sum()] += 1
    pts = []
    for v, n in zip(views, per):
        cam = v.camera
        u = rng.uniform(0, cam.width, n)
        w = rng.uniform(0, cam.height, n)
        z = rng.uniform(near, far, n)
        Xc = np.stack([(u - cam.cx) / cam.fx * z, (w - cam.cy) / cam.fy * z, z], axis=1)
        pts.append((Xc - v.t) @ v.R)
    return np.concatenate(pts) if pts else np.zeros((0, 3))


def params_from_model(model: GaussianModel) -> dict[str, torch.Tensor]:
    """Trainable leaf tensors of a model; the SH DC term and the higher bands are separate."""
    d = model.detach()
    return {"means": d.means.float().clone(), "quats": d.quats.float().clone(),
            "log_scales": d.log_scales.float().clone(), "opacity_logits": d.opacity_logits.float().clone(),
            "sh_dc": d.sh[:, :1].float().clone(), "sh_rest": d.sh[:, 1:].float().clone()}


def model_from_params(params: dict[str, torch.Tensor], sh_degree: int) -> GaussianModel:
    """A :class:`GaussianModel` view of the parameters (keeps autograd links)."""
    return GaussianModel(params["means"], params["quats"], params["log_scales"], params["opacity_logits"],
                         torch.cat([params["sh_dc"], params["sh_rest"]], dim=1), int(sh_degree))


def initial_model(capture, views, config: TrainConfig) -> tuple[GaussianModel, str]:
    """The starting model and how it was made: sparse points, else random points in the frusta."""
    points = np.asarray(getattr(capture, "points", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)
    colors = getattr(capture, "colors", None)
    if len(points) >= 4:
        cols = np.asarray(colors) if colors is not None and len(colors) == len(points) else np.full((len(points), 3), 0.5)
        source = f"{len(points)} sparse points"
    else:
        extent = scene_extent(views)
        points = random_points_in_frusta(views, config.random_init_points, near=0.05 * extent,
                                         far=2.0 * extent, seed=config.seed)
        cols = np.random.default_rng(config.seed).uniform(0.0, 1.0, (len(points), 3))
        source = f"{len(points)} random points in the camera frusta"
    model = GaussianModel.from_points(points, cols, sh_degree=config.sh_degree, opacity=config.init_opacity)
    return model, source


# ============================================================================ densification

def quats_to_rotmats(q: torch.Tensor) -> torch.Tensor:
    """(N, 4) wxyz quaternions (any norm) to (N, 3, 3) rotation matrices."""
    q = q / q.norm(dim=1, keepdim=True).clamp(min=1e-12)
    w, x, y, z = q.unbind(1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=1).reshape(-1, 3, 3)


@dataclass
class DensifyStats:
    """Per-Gaussian statistics accumulated between densification steps."""

    grad_accum: torch.Tensor  # sum of view-space gradient norms (NDC units)
    denom: torch.Tensor  # number of renders in which the Gaussian was visible
    max_radii: torch.Tensor  # largest screen radius seen (pixels)

    @classmethod
    def zeros(cls, n: int) -> "DensifyStats":
        return cls(torch.zeros(n), torch.zeros(n), torch.zeros(n))

    def add(self, grad_norm: torch.Tensor, visible: torch.Tensor, radii: torch.Tensor) -> None:
        self.grad_accum[visible] += grad_norm[visible]
        self.denom[visible] += 1
        self.max_radii[visible] = torch.maximum(self.max_radii[visible], radii[visible].to(self.max_radii.dtype))

    def mean_grad(self) -> torch.Tensor:
        g = self.grad_accum / self.denom.clamp(min=1)
        g[self.denom == 0] = 0.0
        return g


def make_optimizer(params: dict[str, torch.Tensor], config: TrainConfig, extent: float) -> torch.optim.Adam:
    lrs = {"means": config.lr_means * extent, "quats": config.lr_quats, "log_scales": config.lr_scales,
           "opacity_logits": config.lr_opacity, "sh_dc": config.lr_sh_dc, "sh_rest": config.lr_sh_rest}
    groups = [{"params": [params[n]], "lr": lrs[n], "name": n} for n in PARAM_NAMES]
    return torch.optim.Adam(groups, lr=0.0, eps=1e-15)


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
        lambda s: torch.cat([s, torch.zeros((m,) + s.shape[1:], dtype=s.dtype)]),
    )


def keep_gaussians(optimizer, params, keep: torch.Tensor) -> None:
    """Keep only the Gaussians where the boolean mask ``keep`` is true."""
    _replace_in_optimizer(optimizer, params, lambda name, old: old[keep], lambda s: s[keep])


def densify_and_prune(params, optimizer, stats: DensifyStats, config: TrainConfig, extent: float, *,
                      prune_screen: bool, generator: torch.Generator | None = None) -> dict:
    """Clone / split / prune as INRIA 3DGS does; returns counts and fresh statistics.

    Gaussians with mean view-space gradient >= threshold are cloned when small (max scale <=
    ``percent_dense * extent``) and split into two samples of 1/1.6 the scale when large. Then
    transparent ones (opacity < ``prune_opacity``) are removed, and, with ``prune_screen``, those
    larger than ``max_screen_size`` pixels on screen or ``max_world_size * extent`` in the world.
    """
    with torch.no_grad():
        grads = stats.mean_grad()
        n0 = len(grads)
        scales = params["log_scales"].exp().max(dim=1).values
        candidates = grads >= config.densify_grad_threshold
        if config.max_gaussians:
            room = max(0, config.max_gaussians - n0)
            idx = torch.nonzero(candidates).squeeze(1)
            if len(idx) > room:  # keep the largest gradients (a split adds one, a clone one)
                top = grads[idx].topk(room).indices
                candidates = torch.zeros_like(candidates)
                candidates[idx[top]] = True
        small = scales <= config.percent_dense * extent
        clone = candidates & small
        split = candidates & ~small
        # clone: exact copies
        new = {n: params[n].detach()[clone].clone() for n in PARAM_NAMES}
        # split: two samples from the Gaussian, scale / 1.6; the original is removed below
        n_split = int(split.sum())
        if n_split:
            s = params["log_scales"].detach()[split].exp().repeat(2, 1)
            rot = quats_to_rotmats(params["quats"].detach()[split]).repeat(2, 1, 1)
            noise = torch.randn(s.shape, generator=generator) * s
            samples = {n: params[n].detach()[split].repeat((2,) + (1,) * (params[n].dim() - 1)) for n in PARAM_NAMES}
            samples["means"] = samples["means"] + torch.bmm(rot, noise.unsqueeze(-1)).squeeze(-1)
            samples["log_scales"] = torch.log(s / 1.6)
            new = {n: torch.cat([new[n], samples[n]]) for n in PARAM_NAMES}
        n_new = len(new["means"])
        if n_new:
            append_gaussians(optimizer, params, new)
        # prune
        drop = torch.cat([split, torch.zeros(n_new, dtype=torch.bool)])
        drop |= torch.sigmoid(params["opacity_logits"].detach()) < config.prune_opacity
        if prune_screen:
            radii = torch.cat([stats.max_radii, torch.zeros(n_new)])
            drop |= radii > config.max_screen_size
            drop |= params["log_scales"].detach().exp().max(dim=1).values > config.max_world_size * extent
        if bool(drop.all()):  # never prune everything: keep the most opaque one
            drop[torch.argmax(params["opacity_logits"].detach())] = False
        keep_gaussians(optimizer, params, ~drop)
        n_clone, n_pruned = int(clone.sum()), int(drop.sum()) - n_split
    new_stats = DensifyStats.zeros(len(params["means"]))
    return {"cloned": n_clone, "split": n_split, "pruned": n_pruned, "count": len(params["means"]),
            "stats": new_stats}


def reset_opacity(params, optimizer, ceiling: float = 0.01) -> None:
    """Clamp every opacity to at most ``ceiling`` and clear its Adam moments (INRIA's reset)."""
    with torch.no_grad():
        capped = torch.minimum(params["opacity_logits"].detach(), torch.logit(torch.tensor(ceiling)))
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


# ============================================================================ screen-space statistics

def screen_footprint(params, camera: PinholeCamera, R, t, near: float = 0.01):
    """Projected centres (N, 2) px, 3-sigma screen radii (N,) px and visibility (N,) of the Gaussians.

    Used when the renderer does not report its own ``radii``: the same EWA projection
    (``J W Sigma W^T J^T`` plus INRIA's 0.3 px low-pass) evaluated without gradients.
    """
    with torch.no_grad():
        Rm = torch.as_tensor(np.asarray(R), dtype=torch.float32)
        tv = torch.as_tensor(np.asarray(t), dtype=torch.float32).reshape(3)
        Xc = params["means"].detach() @ Rm.T + tv
        z = Xc[:, 2]
        zs = z.clamp(min=near)
        x, y = Xc[:, 0], Xc[:, 1]
        uv = torch.stack([camera.fx * x / zs + camera.cx, camera.fy * y / zs + camera.cy], dim=1)
        J = torch.zeros(len(z), 2, 3)
        J[:, 0, 0] = camera.fx / zs
        J[:, 0, 2] = -camera.fx * x / zs ** 2
        J[:, 1, 1] = camera.fy / zs
        J[:, 1, 2] = -camera.fy * y / zs ** 2
        rot = quats_to_rotmats(params["quats"].detach())
        M = rot * params["log_scales"].detach().exp()[:, None, :]  # R S
        T = J @ Rm @ M
        cov = T @ T.transpose(1, 2) + 0.3 * torch.eye(2)
        a, b, c = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
        mid = 0.5 * (a + c)
        lam = mid + torch.sqrt((mid * mid - (a * c - b * b)).clamp(min=0.1))
        radii = torch.ceil(3.0 * torch.sqrt(lam))
        visible = (z > near) & (uv[:, 0] + radii > 0) & (uv[:, 0] - radii < camera.width) \
            & (uv[:, 1] + radii > 0) & (uv[:, 1] - radii < camera.height)
        radii = torch.where(visible, radii, torch.zeros_like(radii))
    return uv, radii, visible


def view_space_gradient_norm(grad_means: torch.Tensor, params, camera: PinholeCamera, R, t,
                             near: float = 0.01) -> torch.Tensor:
    """Norm of the loss gradient w.r.t. each projected centre, in NDC units, from 3D mean gradients.

    Fallback when the renderer does not expose its 2D means: with ``J_w`` the 2x3 Jacobian of the
    projection w.r.t. the world position, ``g3 = J_w^T g2`` (the path through the projected
    centre), so ``g2 = (J_w J_w^T)^-1 J_w g3``; NDC units multiply pixels by (W/2, H/2), as INRIA.
    """
    with torch.no_grad():
        Rm = torch.as_tensor(np.asarray(R), dtype=torch.float32)
        tv = torch.as_tensor(np.asarray(t), dtype=torch.float32).reshape(3)
        Xc = params["means"].detach() @ Rm.T + tv
        zs = Xc[:, 2].clamp(min=near)
        J = torch.zeros(len(zs), 2, 3)
        J[:, 0, 0] = camera.fx / zs
        J[:, 0, 2] = -camera.fx * Xc[:, 0] / zs ** 2
        J[:, 1, 1] = camera.fy / zs
        J[:, 1, 2] = -camera.fy * Xc[:, 1] / zs ** 2
        Jw = J @ Rm
        g2 = torch.linalg.solve(Jw @ Jw.transpose(1, 2), (Jw @ grad_means.unsqueeze(-1))).squeeze(-1)
        g2 = g2 * torch.tensor([camera.width / 2.0, camera.height / 2.0])
    return g2.norm(dim=1)


# ============================================================================ rendering helpers

def _render_for_training(model: GaussianModel, camera: PinholeCamera, R, t, config: TrainConfig,
                         sh_degree=None) -> dict:
    """A render that also exposes the view-space means for the densification statistic.

    CPU backend: the renderer's own projection and rasterizer (``project_gaussians`` +
    ``rasterize``, exactly what ``render`` does) with the projected means kept, so their gradient
    is the exact screen-space statistic; adds ``means2d`` (M, 2), ``index`` (M,) of the projected
    Gaussians and ``radii`` (M,) = the larger half-width of their alpha support (px). Other
    backends: plain ``render`` (the trainer then derives the statistic from 3D mean gradients).
    """
    from .render import choose_backend, normalise_depth, project_gaussians

    if choose_backend(config.backend) != "cpu":
        return _render(model, camera, R, t, config, sh_degree)
    from .render_cpu import rasterize

    bg = torch.tensor(config.background, dtype=model.means.dtype)
    proj = project_gaussians(model, camera, R, t, sh_degree=sh_degree)
    means2d = proj["means2d"]
    if means2d.requires_grad:
        means2d.retain_grad()
    rgb, alpha, depth_sum, _ = rasterize(means2d, proj["conics"], proj["colors"], proj["opacities"],
                                         proj["depths"], bg, proj["extents"], camera.width, camera.height, False)
    return dict(rgb=rgb, alpha=alpha, depth=normalise_depth(depth_sum, alpha), means2d=means2d,
                index=proj["index"], radii=proj["extents"].detach().max(dim=1).values)


def _render(model: GaussianModel, camera: PinholeCamera, R, t, config: TrainConfig, sh_degree=None) -> dict:
    from .render import render

    return render(model, camera, R, t, backend=config.backend,
                  background=torch.tensor(config.background, dtype=torch.float32), sh_degree=sh_degree)


def render_with_exposure(model: GaussianModel, exposure_model: ExposureModel | None, camera: PinholeCamera,
                         R, t, target_image_for_histogram=None, *, backend: str = "auto",
                         background=(0.0, 0.0, 0.0)) -> dict:
    """Render a view and map it to the exposure of ``target_image_for_histogram``.

    ``target_image_for_histogram``: (H, W, 3) image (uint8 or float in [0, 1], any size) whose
    luminance histogram selects the colour transform, e.g. the query photo to match. Without it
    (or without an exposure model) the plain render is returned. The result has the renderer's
    keys, with ``rgb`` exposure-matched and ``rgb_raw`` the render before the transform.
    """
    cfg = TrainConfig(backend=backend, background=tuple(background))
    with torch.no_grad():
        out = dict(_render(model, camera, R, t, cfg))
        out["rgb_raw"] = out["rgb"]
        if exposure_model is not None and target_image_for_histogram is not None:
            img = np.asarray(target_image_for_histogram)
            img = img.astype(np.float32) / 255.0 if img.dtype == np.uint8 else img.astype(np.float32)
            hist = luminance_histogram(img[..., :3])
            out["rgb"] = exposure_model(out["rgb"], hist.to(out["rgb"].device)).clamp(0.0, 1.0)
    return out


# ============================================================================ checkpoints

def save_checkpoint(path, *, iteration, params, optimizer, stats, exposure, exposure_optimizer,
                    config: TrainConfig, view_names, elapsed: float) -> Path:
    """Everything needed to continue a run, written atomically."""
    return torch_save_atomic({
        "format": CHECKPOINT_FORMAT,
        "iteration": int(iteration),
        "params": {n: params[n].detach().clone() for n in PARAM_NAMES},
        "optimizer": optimizer.state_dict(),
        "stats": {"grad_accum": stats.grad_accum, "denom": stats.denom, "max_radii": stats.max_radii},
        "exposure": exposure.state_dict() if exposure is not None else None,
        "exposure_optimizer": exposure_optimizer.state_dict() if exposure_optimizer is not None else None,
        "config": config.to_dict(),
        "view_names": list(view_names),
        "elapsed": float(elapsed),
    }, path)


def load_checkpoint(path) -> dict:
    path = Path(path)
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise InputError(path, "checkpoint not found") from None
    except Exception as exc:
        raise InputError(path, f"not a readable checkpoint ({exc.__class__.__name__})") from None
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise InputError(path, f"not a PoI 3DGS checkpoint (missing format tag {CHECKPOINT_FORMAT!r})")
    return data


# ============================================================================ training

def _view_order(n_views: int, iteration: int, seed: int) -> int:
    """Index of the view trained at ``iteration``: a fresh permutation per epoch (resumable)."""
    epoch, k = divmod(iteration, n_views)
    return int(np.random.default_rng((seed, epoch)).permutation(n_views)[k])


def _call(fn, *args, **kwargs):
    if fn is not None:
        return fn(*args, **kwargs)
    return None


def train_gaussians(capture, config: TrainConfig | None = None, images=None, progress=None, *,
                    views=None, should_stop=None, log=None, checkpoint_path=None,
                    initial: GaussianModel | None = None, depths=None):
    """Train a 3DGS model (and its exposure model) on posed images.

    ``capture``: a :class:`~pipeline.core.capture.Capture` (its mapping views and sparse points), or a
    list of views. ``views``: train on these views instead of the capture's mapping views.
    ``images``: dict name -> (H, W, 3) array or a list aligned with the views; default: read each
    view's file (``capture.image_path``). ``progress(step, total, **metrics)``,
    ``should_stop() -> bool`` (checked every iteration; the run then saves a checkpoint and
    returns with ``stats["status"] == "cancelled"``), ``log(msg)``. ``checkpoint_path``: where
    checkpoints go; an existing one there is resumed.
    ``depths``: dict name -> (H, W) metric depth (camera z, 0 = unknown) registered to the images,
    for the depth loss (``config.lambda_depth``); views without one get none.

    Returns ``(model, exposure_model or None, stats)``.
    """
    config = config or TrainConfig()
    if config.num_threads:
        torch.set_num_threads(int(config.num_threads))
    if isinstance(capture, (list, tuple)):
        views = list(views or capture)
        capture = None
    elif views is None:
        views = capture.views_of_kind("mapping") or list(capture.views)
    views = list(views)
    if not views:
        raise StageError("no views to train on")

    # images at training resolution, cameras to match
    cams, targets = [], []
    for i, v in enumerate(views):
        w, h = training_size(v.camera, config)
        cams.append(v.camera.scaled(w, h))
        if images is None:
            path = capture.image_path(v) if capture is not None else (Path(v.image_path) if v.image_path else None)
            if path is None:
                raise InputError(v.name, "view has no image file")
            img = load_image(path, (w, h), v.camera, v.camera_id)
        else:
            raw = images[v.name] if isinstance(images, dict) else images[i]
            img = _as_float_image(raw, (w, h), v.name, v.camera)
        targets.append(torch.from_numpy(img))
    hists = [luminance_histogram(img) for img in targets]
    depth_targets = [None] * len(views)
    if depths is not None and config.lambda_depth > 0:
        for i, v in enumerate(views):
            d = depths.get(v.name) if isinstance(depths, dict) else depths[i]
            if d is None:
                continue
            d = np.nan_to_num(np.asarray(d, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
            if d.ndim != 2:
                raise InputError(v.name, f"depth map must be (H, W), got shape {d.shape}")
            depth_targets[i] = torch.from_numpy(np.ascontiguousarray(resize_nearest(d, cams[i].width, cams[i].height)))
    extent = scene_extent(views)

    ckpt = None
    if checkpoint_path is not None and Path(checkpoint_path).exists():
        ckpt = load_checkpoint(checkpoint_path)
        if ckpt["view_names"] != [v.name for v in views]:
            raise InputError(checkpoint_path, "checkpoint belongs to a different set of views")
    if ckpt is not None:
        params = {n: ckpt["params"][n].clone() for n in PARAM_NAMES}
        init_source = f"checkpoint at iteration {ckpt['iteration']}"
    else:
        if initial is None:
            initial, init_source = initial_model(capture, views, config)
        else:
            init_source = f"given model ({initial.num_gaussians} Gaussians)"
        params = params_from_model(initial.with_sh_degree(config.sh_degree))
    for n in PARAM_NAMES:
        params[n] = torch.nn.Parameter(params[n])
    optimizer = make_optimizer(params, config, extent)
    stats = DensifyStats.zeros(len(params["means"]))
    exposure = exposure_opt = None
    if config.exposure:
        with torch.random.fork_rng(devices=[]):  # its MLP's initial weights: seeded (runs repeat to the digit)
            torch.manual_seed(config.seed)
            exposure = ExposureModel(hidden=config.exposure_hidden)
        exposure_opt = torch.optim.Adam(exposure.parameters(), lr=config.lr_exposure)
        exposure.set_reference(hists)  # training images' mean transform = identity (exposure.py)
    start, elapsed = 0, 0.0
    if ckpt is not None:
        optimizer.load_state_dict(ckpt["optimizer"])
        stats = DensifyStats(**{k: v.clone() for k, v in ckpt["stats"].items()})
        if exposure is not None and ckpt["exposure"] is not None:
            exposure.load_state_dict(ckpt["exposure"])
            exposure_opt.load_state_dict(ckpt["exposure_optimizer"])
        start, elapsed = int(ckpt["iteration"]), float(ckpt["elapsed"])
    _call(log, f"3DGS: {len(views)} views at {cams[0].width}x{cams[0].height}, init from {init_source}, "
               f"extent {extent:.3f}, {config.iterations} iterations")

    def checkpoint(iteration):
        if checkpoint_path is not None:
            save_checkpoint(checkpoint_path, iteration=iteration, params=params, optimizer=optimizer,
                            stats=stats, exposure=exposure, exposure_optimizer=exposure_opt, config=config,
                            view_names=[v.name for v in views], elapsed=elapsed + time.perf_counter() - t0)

    bar = None
    if progress is None:
        try:
            from tqdm import tqdm

            bar = tqdm(total=config.iterations, initial=start, desc="3DGS training", unit="it", disable=None)
        except ImportError:
            bar = None
    generator = torch.Generator().manual_seed(config.seed)
    history = []
    status = "finished"
    t0 = time.perf_counter()
    loss_ema = None
    iteration = start
    densify_counts = {"cloned": 0, "split": 0, "pruned": 0}
    for iteration in range(start, config.iterations):
        if should_stop is not None and should_stop():
            status = "cancelled"
            break
        for group in optimizer.param_groups:
            if group["name"] == "means":
                group["lr"] = position_lr(config, iteration, extent)
        k = _view_order(len(views), iteration, config.seed)
        cam, view = cams[k], views[k]
        model = model_from_params(params, config.sh_degree)
        out = _render_for_training(model, cam, view.R, view.t, config, sh_degree=active_sh_degree(config, iteration))
        rgb = out["rgb"]
        means2d = out.get("means2d")
        if exposure is not None:
            rgb = exposure(rgb, hists[k])
        loss = photometric_loss(rgb, targets[k], config.lambda_dssim)
        if depth_targets[k] is not None:
            loss = loss + depth_weight(config, iteration) * depth_loss(out["depth"], out["alpha"], depth_targets[k])
        loss.backward()

        with torch.no_grad():
            if iteration < config.densify_until:
                n = len(params["means"])
                if isinstance(means2d, torch.Tensor) and means2d.grad is not None:
                    index = out["index"]
                    ndc = means2d.grad[:, :2] * torch.tensor([cam.width / 2.0, cam.height / 2.0])
                    grad_norm = torch.zeros(n).index_copy_(0, index, ndc.norm(dim=1).float())
                    radii = torch.zeros(n).index_copy_(0, index, out["radii"].float())
                    visible = torch.zeros(n, dtype=torch.bool)
                    visible[index] = True
                else:
                    _, radii, visible = screen_footprint(params, cam, view.R, view.t)
                    grad_norm = view_space_gradient_norm(params["means"].grad, params, cam, view.R, view.t)
                stats.add(grad_norm, visible, radii)
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            if exposure_opt is not None:
                exposure_opt.step()
                exposure_opt.zero_grad(set_to_none=True)

            it1 = iteration + 1
            if it1 < config.densify_until and it1 > config.densify_from and it1 % config.densify_every == 0:
                res = densify_and_prune(params, optimizer, stats, config, extent,
                                        prune_screen=it1 > config.opacity_reset_every, generator=generator)
                stats = res.pop("stats")
                for key in densify_counts:
                    densify_counts[key] += res[key]
            if it1 < config.densify_until and it1 % config.opacity_reset_every == 0:
                reset_opacity(params, optimizer)

        lv = float(loss.detach())
        loss_ema = lv if loss_ema is None else 0.9 * loss_ema + 0.1 * lv
        it1 = iteration + 1
        if it1 % max(1, config.log_every) == 0 or it1 == config.iterations:
            metrics = {"loss": loss_ema, "gaussians": len(params["means"]),
                       "psnr": psnr(rgb.detach(), targets[k])}
            history.append({"iteration": it1, **metrics})
            if bar is not None:
                bar.set_postfix(loss=f"{loss_ema:.4f}", n=metrics["gaussians"])
            _call(progress, it1, config.iterations, **metrics)
        if bar is not None:
            bar.update(1)
        if config.checkpoint_every and it1 % config.checkpoint_every == 0 and it1 < config.iterations:
            checkpoint(it1)
    else:
        iteration = config.iterations
    if bar is not None:
        bar.close()
    if status == "cancelled":
        checkpoint(iteration)
    elif checkpoint_path is not None:
        checkpoint(config.iterations)
    seconds = elapsed + time.perf_counter() - t0
    model = model_from_params({n: p.detach() for n, p in params.items()}, config.sh_degree)
    if exposure is not None:
        exposure.freeze_centre()
        exposure.eval()
    stats_out = {"status": status, "iteration": iteration, "iterations": config.iterations,
                 "seconds": seconds, "gaussians": model.num_gaussians, "init": init_source,
                 "extent": extent, "resolution": [cams[0].width, cams[0].height], "loss": loss_ema,
                 "history": history, **densify_counts}
    _call(log, f"3DGS {status} at iteration {iteration}: {model.num_gaussians} Gaussians, {seconds:.1f} s")
    return model, exposure, stats_out


def evaluate_views(model: GaussianModel, exposure: ExposureModel | None, views, images, config: TrainConfig,
                   masks=None) -> dict:
    """Mean PSNR over views at training resolution: raw renders and exposure-matched renders.
    With ``masks`` (by view name or in view order; boolean, any resolution: resized by nearest
    neighbour), also the raw PSNR over the masked pixels (``psnr_masked``) and the masked fraction."""
    raw, matched, masked, fraction = [], [], [], []
    for i, v in enumerate(views):
        w, h = training_size(v.camera, config)
        cam = v.camera.scaled(w, h)
        src = images[v.name] if isinstance(images, dict) else images[i]
        target = _as_float_image(src, (w, h), v.name, v.camera)
        out = render_with_exposure(model, exposure, cam, v.R, v.t, target, backend=config.backend,
                                   background=config.background)
        raw.append(psnr(out["rgb_raw"], target))
        matched.append(psnr(out["rgb"], target))
        if masks is not None:
            m = resize_nearest(np.asarray(masks[v.name] if isinstance(masks, dict) else masks[i], dtype=np.uint8), w, h)
            masked.append(psnr(out["rgb_raw"], target, m.astype(bool)))
            fraction.append(float(m.mean()))
    result = {"psnr": float(np.mean(raw)), "psnr_exposure": float(np.mean(matched)),
              "psnr_per_view": raw, "views": len(views)}
    if masks is not None:
        result.update(psnr_masked=float(np.nanmean(masked)), masked_fraction=float(np.mean(fraction)),
                      psnr_masked_per_view=masked)
    return result


# ============================================================================ job entry point

def config_from_params(data: dict | None) -> TrainConfig:
    """A config from job parameters: the schedule scaled to ``iterations`` (:func:`schedule`)
    unless ``scale_schedule`` is false (INRIA's 30k schedule as it is); every other key is a
    :class:`TrainConfig` field (:meth:`TrainConfig.from_dict`)."""
    data = dict(data or {})
    if not bool(data.pop("scale_schedule", True)):
        data = {**schedule(INRIA_ITERATIONS), **data}
    return TrainConfig.from_dict(data)


def _load_job_capture(params: dict):
    if params.get("colmap"):
        from ..io.colmap import read_model

        capture, warnings = read_model(params["colmap"], image_dir=params.get("image_dir"))
        return capture, warnings
    if params.get("capture_json"):
        from ..core.capture import read_capture_json

        capture = read_capture_json(params["capture_json"])
        if params.get("image_dir"):
            capture.image_dir = str(params["image_dir"])
        return capture, []
    raise StageError("gaussian_train job needs 'colmap' (a COLMAP model folder) or 'capture_json'")


def run_job(params: dict, reporter) -> dict:
    """Background-job entry (kind ``gaussian_train``).

    ``params``: ``colmap`` (COLMAP model folder; ``image_dir`` optional) or ``capture_json``;
    ``config`` (TrainConfig fields; ``iterations`` scales INRIA's schedule); ``output_dir``
    (default: the job's workdir); ``holdout_every`` (n > 0: every n-th mapping view is held out
    and its PSNR reported). Writes ``model.ply`` (INRIA layout), ``exposure.pt`` and
    ``checkpoint.pt`` (resumed when the job runs again). On cancel: checkpoint saved and
    ``{"status": "cancelled", ...}`` returned.
    """
    config = config_from_params(params.get("config"))
    out_dir = Path(params.get("output_dir") or reporter.workdir)
    out_dir.mkdir(parents=True, exist_ok=True)
    capture, warnings = _load_job_capture(params)
    for w in warnings:
        reporter.log(f"warning: {w}")
    views = capture.views_of_kind("mapping") or list(capture.views)
    held = []
    every = int(params.get("holdout_every", 0) or 0)
    if every > 0:
        held = [v for i, v in enumerate(views) if i % every == every - 1]
        views = [v for i, v in enumerate(views) if i % every != every - 1]
    model, exposure, stats = train_gaussians(
        capture, config, views=views, progress=reporter.progress, should_stop=reporter.should_stop,
        log=reporter.log, checkpoint_path=out_dir / "checkpoint.pt")
    result = {k: stats[k] for k in ("iteration", "iterations", "seconds", "gaussians", "init", "resolution")}
    result["checkpoint"] = str(out_dir / "checkpoint.pt")
    if stats["status"] == "cancelled":
        return {"status": "cancelled", **result}
    result["ply"] = str(write_ply(out_dir / "model.ply", model))
    if exposure is not None:
        result["exposure"] = str(save_exposure_model(exposure, out_dir / "exposure.pt"))
    if held:
        images = [load_image(capture.image_path(v), camera=v.camera, camera_id=v.camera_id) for v in held]
        ev = evaluate_views(model, exposure, held, images, config)
        result["heldout"] = {k: ev[k] for k in ("psnr", "psnr_exposure", "views")}
        reporter.log(f"held-out PSNR {ev['psnr']:.2f} dB ({ev['psnr_exposure']:.2f} dB exposure-matched), "
                     f"{len(held)} views")
    return {"status": "finished", **result}
