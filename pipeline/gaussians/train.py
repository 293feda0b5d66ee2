"""3D Gaussian Splatting trainer (bpy-free, torch): the INRIA recipe plus exposure compensation.

* Initialisation from the capture's sparse points (or random points in the camera frusta when the
  capture has none), loss :func:`pipeline.gaussians.losses.training_loss` (L1 + D-SSIM, lambda
  0.2, and the optional depth term), the schedules of :mod:`pipeline.gaussians.config` (position
  learning rate, SH degree steps), densification and pruning by
  :class:`pipeline.gaussians.strategy.DefaultStrategy` fed from each render's ``meta``.
* Per-image exposure: :class:`pipeline.gaussians.exposure.ExposureModel` maps each render through an affine
  colour transform predicted from the training image's luminance histogram.
* Resumable checkpoints (atomic), a job entry point :func:`run_job` for background jobs, and the
  plain API :func:`train_gaussians`.

Renders go through :func:`pipeline.gaussians.render.render`; on the CPU training uses its
``"torch"`` backend (plain-torch projection), which the trainer's figures were set with.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from ..core.atomic import torch_save_atomic
from ..core.camera import PinholeCamera, resize_nearest
from ..core.errors import InputError, StageError
from ..io.images import as_float_image, load_image
from .config import TrainConfig, active_sh_degree, config_from_params, depth_weight, position_lr, schedule
from .exposure import ExposureModel, luminance_histogram, save_exposure_model
from .losses import psnr, training_loss
from .model import GaussianModel, write_ply
from .render import choose_backend, render
from .strategy import PARAM_NAMES, DefaultStrategy, DensifyStats

CHECKPOINT_FORMAT = "poi-3dgs-checkpoint-1"


def training_backend(backend: str) -> str:
    """The render backend a training run uses: gsplat where chosen, else the plain-torch path (the
    fused CPU kernel gives the same images to float rounding, but other training figures)."""
    name = choose_backend(backend)
    return "torch" if name == "cpu" else name


# ============================================================================ images and targets

def training_size(camera: PinholeCamera, config: TrainConfig) -> tuple[int, int]:
    """(width, height) used for training a view with ``camera``."""
    w, h = camera.width / config.downscale, camera.height / config.downscale
    if config.max_side and max(w, h) > config.max_side:
        s = config.max_side / max(w, h)
        w, h = w * s, h * s
    return max(1, int(round(w))), max(1, int(round(h)))


def load_targets(capture, views, config: TrainConfig, images=None) -> tuple[list, list]:
    """Training cameras (scaled to :func:`training_size`) and target images (float32 torch, (H, W, 3))
    of ``views``: ``images`` (dict by name or list in view order) or each view's file."""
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
            img = as_float_image(raw, (w, h), v.name, v.camera)
        targets.append(torch.from_numpy(img))
    return cams, targets


def depth_targets(views, cams, depths, config: TrainConfig) -> list:
    """Per view, its metric depth map (dict by name or list) resized to the training camera, or None."""
    out = [None] * len(views)
    if depths is None or config.lambda_depth <= 0:
        return out
    for i, v in enumerate(views):
        d = depths.get(v.name) if isinstance(depths, dict) else depths[i]
        if d is None:
            continue
        d = np.nan_to_num(np.asarray(d, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        if d.ndim != 2:
            raise InputError(v.name, f"depth map must be (H, W), got shape {d.shape}")
        out[i] = torch.from_numpy(np.ascontiguousarray(resize_nearest(d, cams[i].width, cams[i].height)))
    return out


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


def make_optimizer(params: dict[str, torch.Tensor], config: TrainConfig, extent: float) -> torch.optim.Adam:
    lrs = {"means": config.lr_means * extent, "quats": config.lr_quats, "log_scales": config.lr_scales,
           "opacity_logits": config.lr_opacity, "sh_dc": config.lr_sh_dc, "sh_rest": config.lr_sh_rest}
    groups = [{"params": [params[n]], "lr": lrs[n], "name": n} for n in PARAM_NAMES]
    return torch.optim.Adam(groups, lr=0.0, eps=1e-15)


# ============================================================================ rendering

def render_with_exposure(model: GaussianModel, exposure_model: ExposureModel | None, camera: PinholeCamera,
                         R, t, target_image_for_histogram=None, *, backend: str = "auto",
                         background=(0.0, 0.0, 0.0)) -> dict:
    """Render a view and map it to the exposure of ``target_image_for_histogram``.

    ``target_image_for_histogram``: (H, W, 3) image (uint8 or float in [0, 1], any size) whose
    luminance histogram selects the colour transform, e.g. the query photo to match. Without it
    (or without an exposure model) the plain render is returned. The result has the renderer's
    keys, with ``rgb`` exposure-matched and ``rgb_raw`` the render before the transform.
    """
    gpu = choose_backend(backend) == "gsplat"
    with torch.no_grad():
        # the background as float32, as training renders it (also for a float64 model)
        out = render(model.to("cuda") if gpu else model, camera, R, t, backend=backend,
                     background=torch.tensor(tuple(background), dtype=torch.float32))
        out.pop("meta", None)  # training statistics: not kept with an evaluation's images
        out = {k: v.cpu() if isinstance(v, torch.Tensor) else v for k, v in out.items()}  # images on the CPU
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
        "stats": stats.to_dict(),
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
    backend = training_backend(config.backend)
    device = torch.device("cuda" if backend == "gsplat" else "cpu")
    cams, targets = load_targets(capture, views, config, images)
    hists = [luminance_histogram(img) for img in targets]
    depth_maps = depth_targets(views, cams, depths, config)
    targets = [x.to(device) for x in targets]
    depth_maps = [None if d is None else d.to(device) for d in depth_maps]
    extent = scene_extent(views)
    run = _TrainingRun(config, views, capture, extent, device, hists, checkpoint_path, initial)
    _call(log, f"3DGS: {len(views)} views at {cams[0].width}x{cams[0].height}, init from {run.init_source}, "
               f"extent {extent:.3f}, {config.iterations} iterations")

    bar = _progress_bar(config, run.start) if progress is None else None
    strategy = DefaultStrategy.from_config(config)
    generator = torch.Generator().manual_seed(config.seed)
    history, status, loss_ema = [], "finished", None
    counts = {"cloned": 0, "split": 0, "pruned": 0}
    t0 = time.perf_counter()
    iteration = run.start
    for iteration in range(run.start, config.iterations):
        if should_stop is not None and should_stop():
            status = "cancelled"
            break
        for group in run.optimizer.param_groups:
            if group["name"] == "means":
                group["lr"] = position_lr(config, iteration, extent)
        k = _view_order(len(views), iteration, config.seed)
        out = render(model_from_params(run.params, config.sh_degree), cams[k], views[k].R, views[k].t,
                     backend=backend, background=torch.tensor(config.background, dtype=torch.float32),
                     sh_degree=active_sh_degree(config, iteration))
        strategy.step_pre_backward(out["meta"])
        rgb = out["rgb"] if run.exposure is None else run.exposure(out["rgb"], run.hists[k])
        loss = training_loss(rgb, targets[k], config.lambda_dssim, depth=out["depth"], alpha=out["alpha"],
                             depth_target=depth_maps[k], depth_weight=depth_weight(config, iteration))
        loss.backward()
        with torch.no_grad():
            run.optimizer_step()
            step_counts = strategy.step_post_backward(run.params, run.optimizer, run.stats, iteration, out["meta"],
                                                      extent=extent, generator=generator)
        for key in counts:
            counts[key] += step_counts[key]

        lv = float(loss.detach())
        loss_ema = lv if loss_ema is None else 0.9 * loss_ema + 0.1 * lv
        it1 = iteration + 1
        if it1 % max(1, config.log_every) == 0 or it1 == config.iterations:
            metrics = {"loss": loss_ema, "gaussians": len(run.params["means"]), "psnr": psnr(rgb.detach(), targets[k])}
            history.append({"iteration": it1, **metrics})
            if bar is not None:
                bar.set_postfix(loss=f"{loss_ema:.4f}", n=metrics["gaussians"])
            _call(progress, it1, config.iterations, **metrics)
        if bar is not None:
            bar.update(1)
        if config.checkpoint_every and it1 % config.checkpoint_every == 0 and it1 < config.iterations:
            run.checkpoint(it1, time.perf_counter() - t0)
    else:
        iteration = config.iterations
    if bar is not None:
        bar.close()
    if status == "cancelled":
        run.checkpoint(iteration, time.perf_counter() - t0)
    elif checkpoint_path is not None:
        run.checkpoint(config.iterations, time.perf_counter() - t0)
    seconds = run.elapsed + time.perf_counter() - t0
    model = model_from_params({n: p.detach().cpu() for n, p in run.params.items()}, config.sh_degree)
    exposure = run.exposure
    if exposure is not None:
        exposure = exposure.cpu()
        exposure.freeze_centre()
        exposure.eval()
    stats_out = {"status": status, "iteration": iteration, "iterations": config.iterations,
                 "seconds": seconds, "gaussians": model.num_gaussians, "init": run.init_source,
                 "extent": extent, "resolution": [cams[0].width, cams[0].height], "loss": loss_ema,
                 "history": history, **counts}
    _call(log, f"3DGS {status} at iteration {iteration}: {model.num_gaussians} Gaussians, {seconds:.1f} s")
    return model, exposure, stats_out


class _TrainingRun:
    """A run's state: the parameters and their optimizer, the densification statistics, the
    exposure model and its optimizer, fresh or resumed from ``checkpoint_path``."""

    def __init__(self, config: TrainConfig, views, capture, extent: float, device, hists, checkpoint_path, initial):
        self.config, self.views, self.checkpoint_path = config, views, checkpoint_path
        ckpt = None
        if checkpoint_path is not None and Path(checkpoint_path).exists():
            ckpt = load_checkpoint(checkpoint_path)
            if ckpt["view_names"] != [v.name for v in views]:
                raise InputError(checkpoint_path, "checkpoint belongs to a different set of views")
        if ckpt is not None:
            params = {n: ckpt["params"][n].clone() for n in PARAM_NAMES}
            self.init_source = f"checkpoint at iteration {ckpt['iteration']}"
        else:
            if initial is None:
                initial, self.init_source = initial_model(capture, views, config)
            else:
                self.init_source = f"given model ({initial.num_gaussians} Gaussians)"
            params = params_from_model(initial.with_sh_degree(config.sh_degree))
        self.params = {n: torch.nn.Parameter(params[n].to(device)) for n in PARAM_NAMES}
        self.optimizer = make_optimizer(self.params, config, extent)
        self.stats = DensifyStats.zeros(len(self.params["means"]), device)
        self.hists = [h.to(device) for h in hists]
        self.exposure = self.exposure_opt = None
        if config.exposure:
            with torch.random.fork_rng(devices=[]):  # its MLP's initial weights: seeded (runs repeat to the digit)
                torch.manual_seed(config.seed)
                self.exposure = ExposureModel(hidden=config.exposure_hidden).to(device)
            self.exposure_opt = torch.optim.Adam(self.exposure.parameters(), lr=config.lr_exposure)
            self.exposure.set_reference(self.hists)  # training images' mean transform = identity (exposure.py)
        self.start, self.elapsed = 0, 0.0
        if ckpt is not None:
            self.optimizer.load_state_dict(ckpt["optimizer"])
            self.stats = DensifyStats(**{k: v.clone().to(device) for k, v in ckpt["stats"].items()})
            if self.exposure is not None and ckpt["exposure"] is not None:
                self.exposure.load_state_dict(ckpt["exposure"])
                self.exposure_opt.load_state_dict(ckpt["exposure_optimizer"])
            self.start, self.elapsed = int(ckpt["iteration"]), float(ckpt["elapsed"])

    def optimizer_step(self) -> None:
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        if self.exposure_opt is not None:
            self.exposure_opt.step()
            self.exposure_opt.zero_grad(set_to_none=True)

    def checkpoint(self, iteration: int, seconds: float) -> None:
        """Save the run at ``iteration`` (``seconds``: time spent since this process started it)."""
        if self.checkpoint_path is not None:
            save_checkpoint(self.checkpoint_path, iteration=iteration, params=self.params, optimizer=self.optimizer,
                            stats=self.stats, exposure=self.exposure, exposure_optimizer=self.exposure_opt,
                            config=self.config, view_names=[v.name for v in self.views],
                            elapsed=self.elapsed + seconds)


def _progress_bar(config: TrainConfig, start: int):
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=config.iterations, initial=start, desc="3DGS training", unit="it", disable=None)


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
        target = as_float_image(src, (w, h), v.name, v.camera)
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
