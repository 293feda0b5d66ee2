"""Training of the scene coordinate regression head with the PoI filter (bpy-free, torch).

Plain API: :func:`train_scr` (tests, run.py). Background jobs: :func:`run_job`. Distributed: run
``python -m torch.distributed.run --nproc_per_node=N -m pipeline.scr.train CONFIG.json``; every
rank draws the same global batch and trains on its slice, DistributedDataParallel averages the
gradients (gloo on CPU, nccl on CUDA), so the result matches a single process up to float
summation order.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ..core.atomic import torch_save_atomic
from ..core.capture import views_digest
from ..core.config import check_value, schema_default
from .encoder import cell_centres, encode, load_encoder, resize_for_encoder
from ..core.errors import ConfigError, InputError
from .poi_filter import PoIFilter
from .buffer import BufferConfig, FeatureBuffer, ViewImage, build_buffer, resolved_passes
from .head import SCRHead, head_state
from .loss import ace_loss, circle_tau, novel_weight, reprojection
from .precision import amp_dtype, autocast_context, describe


def _d(name: str):
    return schema_default(f"scr.{name}")


@dataclass
class SCRConfig:
    """SCR training settings: the ``scr`` section of the config; every default comes from
    :data:`pipeline.core.config.SCHEMA` (``scr.*``, docs/config.md)."""

    mode: str = _d("mode")
    encoder: str = _d("encoder")
    encoder_weights: str | None = _d("encoder_weights")
    buffer: BufferConfig = field(default_factory=BufferConfig)
    head_width: int = _d("head_width")
    head_blocks: int = _d("head_blocks")
    iterations: int = _d("iterations")
    batch_size: int = _d("batch_size")
    lr_max: float = _d("lr_max")
    weight_decay: float = _d("weight_decay")
    tau_start: float = _d("tau_start")
    tau_end: float = _d("tau_end")
    w_max: float = _d("w_max")
    w_min: float = _d("w_min")
    w_decay_from: str = _d("w_decay_from")
    tau_r: float = _d("tau_r")
    # set: the gate's threshold is max(tau_r, this quantile of the mapping pixels' errors), a running
    # average over batches, so novel pixels are judged against the mapping pixels at that point
    tau_r_quantile: float | None = _d("tau_r_quantile")
    gate_rule: str = _d("gate_rule")
    # The gate opens at the first iteration past warmup_fraction * iterations at which the mapping
    # pixels' median reprojection error (running average over batches) is below tau_r: before that
    # the head cannot tell a bad novel pixel from its own error, and a gate opened on a fixed
    # iteration rejects every novel pixel on short schedules. It opens at gate_latest_fraction at
    # the latest (and says so) when the mapping error never gets there.
    warmup_fraction: float = _d("warmup_fraction")
    gate_latest_fraction: float = _d("gate_latest_fraction")
    # poi: True keeps novel pixels out of training until the gate opens (they are first judged by a
    # head trained on mapping pixels only); False, the paper's way, trains them from the start
    hold_novel_until_gate: bool = _d("hold_novel_until_gate")
    pseudo_depth: float = _d("pseudo_depth")
    # > 0: mapping pixels with a registered depth map (capture/images/depth/<view>.npy) also learn
    # their depth's 3D point (loss.depth_term); ACE itself is RGB only (0)
    depth_weight: float = _d("depth_weight")
    por_count: int | None = _d("por_count")
    seed: int = _d("seed")
    autocast: bool | None = _d("autocast")  # None: by the hardware (precision.py)
    checkpoint_every: int = _d("checkpoint_every")
    report_every: int = _d("report_every")
    device: str = _d("device")
    threads: int = _d("threads")

    @classmethod
    def from_dict(cls, d: dict | None) -> "SCRConfig":
        d = dict(d or {})
        buf = d.pop("buffer", {}) or {}
        buf = dataclasses.asdict(buf) if isinstance(buf, BufferConfig) else dict(buf)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        bnames = {f.name for f in dataclasses.fields(BufferConfig)}
        if unknown or set(buf) - bnames:
            raise ConfigError("scr", f"unknown settings {sorted(unknown | (set(buf) - bnames))}")
        # types, ranges and choices as the schema has them (a job's params are checked like a config)
        d = {k: check_value(f"scr.{k}", v) for k, v in d.items()}
        buf = {k: check_value(f"scr.buffer.{k}", v) for k, v in buf.items()}
        return cls(buffer=BufferConfig(**buf), **d)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class SCRResult:
    status: str
    head: SCRHead | None
    iterations: int
    history: list
    novel_total: int = 0
    poi_kept: int = 0
    novel_exports: list = field(default_factory=list)  # per novel view: name, mask, error, coords
    buffer_size: int = 0
    seconds: float = 0.0
    gate_opened_at: int | None = None  # iteration at which the PoI gate opened (poi mode)

    @property
    def poi_fraction(self) -> float:
        return self.poi_kept / self.novel_total if self.novel_total else 0.0


class _NullReporter:
    workdir = None

    def progress(self, step, total, **metrics):
        pass

    def log(self, message):
        pass

    def should_stop(self):
        return False


def _config_key(cfg: SCRConfig, views_key: str) -> str:
    """The run key of checkpoints and feature buffers: the settings that change the result and
    ``views_key`` (:func:`pipeline.core.capture.views_digest` of the views it trains on)."""
    d = cfg.to_dict()
    for k in ("checkpoint_every", "report_every", "threads"):
        d.pop(k)
    if not d.get("depth_weight"):
        d.pop("depth_weight", None)  # the RGB-only runs keep the buffers and checkpoints they had
    if d.get("tau_r_quantile") is None:
        d.pop("tau_r_quantile", None)  # the fixed gate's runs keep their keys
    if d.get("gate_rule") == "first":
        d.pop("gate_rule")  # and the paper's rule's
    if d.get("w_decay_from") == "start":
        d.pop("w_decay_from")  # so do the runs of the paper's decay, from before the option
    return hashlib.sha256(json.dumps([d, views_key], sort_keys=True, default=str).encode()).hexdigest()[:16]


@dataclass
class TrainState:
    """What :class:`TrainHook` methods see of a :func:`train_scr` run: its settings, buffer, filter,
    head and optimiser state; ``iteration``: the iterations done (where a checkpoint of now would
    resume); ``start``: where this process began (0, or the resumed checkpoint's iteration)."""

    cfg: SCRConfig
    reporter: object
    rank: int
    mapping_key: str  # views_digest of the mapping views (the key of a base run on them)
    mapping_views: int
    buffer: FeatureBuffer
    filt: PoIFilter
    head: SCRHead
    opt: object
    sched: object
    gen: torch.Generator
    history: list
    start: int
    iteration: int


class TrainHook:
    """Callbacks of :func:`train_scr` outside its loop's work (these do nothing; the base fork,
    :class:`pipeline.scr.base_fork.BaseFork`, is one). ``before_encoding``: the feature buffer is
    about to be encoded (the loop sets ``scr.threads`` again after); ``on_start``: before the first
    iteration; ``on_gate_open``: at the end of the iteration at which the PoI gate opened (its
    report in ``history``, before any checkpoint); ``on_end``: the loop has ended, ``status``
    "finished" or "cancelled"."""

    def before_encoding(self, cfg: SCRConfig) -> None:
        pass

    def on_start(self, state: TrainState) -> None:
        pass

    def on_gate_open(self, state: TrainState) -> None:
        pass

    def on_end(self, state: TrainState, status: str) -> None:
        pass


def _load_resume_file(path: Path, reporter, use=lambda state: state):
    """``use(state)`` of the checkpoint or feature buffer at ``path`` (tensors only: weights_only),
    or None when it does not load: the damaged file is named in a warning and set aside
    (``<name>.damaged``), and the work it held starts afresh."""
    try:
        return use(torch.load(path, weights_only=True))
    except Exception as exc:  # noqa: BLE001 -- a cut or foreign file: whatever torch raises
        aside = path.with_name(path.name + ".damaged")
        try:
            os.replace(path, aside)
            where = f"set aside as {aside.name}"
        except OSError:
            where = "left in place"
        reason = " ".join(str(exc).split())[:160] or type(exc).__name__
        reporter.log(f"warning: {path}: damaged, does not load ({reason}); {where}, starting afresh")
        return None


def _save_resume_file(state, path: Path) -> None:
    """Write a checkpoint or feature buffer atomically; a full disk is an error naming the file
    (the previous file stays as it was)."""
    import errno
    import shutil

    try:
        torch_save_atomic(state, path)
    except (OSError, RuntimeError) as exc:
        try:
            free = shutil.disk_usage(path.parent).free
        except OSError:
            free = None
        full = getattr(exc, "errno", None) == errno.ENOSPC or (free is not None and free < (64 << 20))
        if not full and not isinstance(exc, OSError):
            raise
        what = f"disk full ({free / 2**20:.0f} MiB free)" if full and free is not None else (exc.strerror or str(exc))
        raise InputError(path, f"cannot be written: {what}; the previous file is kept, free space and "
                               "run again to resume") from None


def gate_filter(cfg: SCRConfig, is_novel: torch.Tensor) -> PoIFilter:
    """The run's PoI filter: its gate opens from ``warmup_fraction`` of the run on, once the mapping
    pixels' median error is under the threshold, at ``gate_latest_fraction`` at the latest."""
    earliest = int(cfg.warmup_fraction * cfg.iterations)
    return PoIFilter(is_novel, cfg.mode, cfg.tau_r, earliest, cfg.por_count, cfg.seed,
                     hold_until_gate=cfg.hold_novel_until_gate,
                     latest=max(earliest, int(cfg.gate_latest_fraction * cfg.iterations)),
                     tau_quantile=cfg.tau_r_quantile, rule=cfg.gate_rule)


def decay_start(cfg: SCRConfig, filt: PoIFilter, iteration: int) -> int:
    """The iteration the novel weight's decay starts from (loss.novel_weight's ``start``): 0, or with
    ``w_decay_from = "gate"`` in poi mode the gate's opening (``iteration`` itself while it is shut,
    so the weight stays ``w_max``)."""
    if cfg.w_decay_from != "gate" or not filt.filtering:
        return 0
    return iteration if filt.gate_at is None else min(filt.gate_at, iteration)


def _dist():
    import torch.distributed as dist

    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and dist.is_available():
        if not dist.is_initialized():
            dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
        return dist, dist.get_rank(), dist.get_world_size()
    return None, 0, 1


def train_scr(config, mapping_views, novel_views=(), workdir=None, reporter=None, image_root=None,
              encoder=None, buffer: FeatureBuffer | None = None, observer=None, depths: dict | None = None,
              hooks: Sequence[TrainHook] = (), prune: bool = False) -> SCRResult:
    """Train a head; mapping views are Views with image files (under ``image_root``) or ViewImages;
    novel views are ViewImages (kind "novel"). With ``workdir`` the buffer and checkpoints are
    kept there and a killed run resumes where it stopped. ``observer(iteration, errors, valid,
    is_novel)``, when given, sees every batch's reprojection errors (px, CPU tensors), e.g. to
    measure how novel pixels' errors compare with mapping pixels' (benchmarks/bench_poi_errors.py).
    ``depths``: registered depth maps of mapping views by name, read when ``depth_weight > 0``.
    ``hooks``: :class:`TrainHook` callbacks, e.g. :class:`pipeline.scr.base_fork.BaseFork` (hand a
    base run of the same settings this run's state at the gate).
    Checkpoints and buffers are keyed by the settings and the views' content (names, poses,
    pixels: :func:`pipeline.core.capture.views_digest`); ``prune`` deletes the other keys' files in
    ``workdir`` (a stage's own folder, where they are stale)."""
    cfg = config if isinstance(config, SCRConfig) else SCRConfig.from_dict(config)
    reporter = reporter or _NullReporter()
    workdir = Path(workdir) if workdir is not None else (Path(reporter.workdir) if getattr(reporter, "workdir", None) else None)
    dist, rank, world = _dist()
    torch.set_num_threads(max(1, cfg.threads))
    torch.manual_seed(cfg.seed)
    device = torch.device(cfg.device)
    novel_views = list(novel_views)
    if cfg.mode != "base" and not novel_views:
        raise InputError("novel views", f"mode {cfg.mode!r} needs novel views, none were given")
    mapping_views = list(mapping_views)
    mapping_key = views_digest(mapping_views, image_root)
    key = _config_key(cfg, views_digest(mapping_views + novel_views, image_root))
    t0 = time.time()
    reporter.log(describe(device, cfg.autocast))
    if workdir is not None:
        workdir.mkdir(parents=True, exist_ok=True)
        if prune and rank == 0:
            for old in [*workdir.glob("checkpoint-*.pt"), *workdir.glob("buffer-*.pt")]:
                if old.stem.split("-", 1)[1] != key:
                    old.unlink(missing_ok=True)
                    reporter.log(f"removed {old.name}: from a run of other settings or views")
    buffer_path = workdir / f"buffer-{key}.pt" if workdir is not None else None
    if encoder is None and (buffer is None or novel_views):
        encoder = load_encoder(cfg.encoder, cfg.encoder_weights, cfg.device)
    if buffer is None and buffer_path is not None and buffer_path.is_file():
        buffer = _load_resume_file(buffer_path, reporter, FeatureBuffer.from_state)
        if buffer is not None:
            reporter.log(f"loaded feature buffer {buffer_path.name} ({len(buffer)} entries)")
    if buffer is None:
        from tqdm import tqdm

        for h in hooks:
            h.before_encoding(cfg)

        bar = tqdm(total=len(mapping_views) * resolved_passes(cfg.buffer, len(mapping_views)) + len(novel_views), desc="encoding",
                   disable=rank != 0, leave=False)
        buffer = build_buffer(encoder, mapping_views, novel_views, cfg.buffer, seed=cfg.seed, image_root=image_root,
                              device=cfg.device, progress=lambda d, t: bar.update(1),
                              depths=depths if cfg.depth_weight > 0 else None)
        bar.close()
        torch.set_num_threads(max(1, cfg.threads))
        if buffer_path is not None and rank == 0:
            _save_resume_file(buffer.state(), buffer_path)
        reporter.log(f"feature buffer: {len(buffer)} entries ({int(buffer.is_novel.sum())} novel)"
                     + (f", {int(torch.isfinite(buffer.target[:, 0]).sum())} with a depth point"
                        if buffer.target is not None else ""))
    if cfg.depth_weight > 0 and buffer.target is None:
        reporter.log("scr.depth_weight is set but no mapping view has a registered depth map: RGB only")

    filt = gate_filter(cfg, buffer.is_novel)
    head = SCRHead(buffer.features.shape[1], cfg.head_width, cfg.head_blocks, buffer.mean).to(device)
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr_max / 25, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr_max, total_steps=cfg.iterations + 1,
                                                cycle_momentum=False)
    gen = torch.Generator().manual_seed(cfg.seed)
    history, start = [], 0
    ckpt_path = workdir / f"checkpoint-{key}.pt" if workdir is not None else None
    if ckpt_path is not None and ckpt_path.is_file():
        def resume(ck):
            head.load_state_dict(ck["head"]), opt.load_state_dict(ck["optimizer"]), sched.load_state_dict(ck["scheduler"])
            gen.set_state(ck["generator"])
            # older checkpoints keep the filter's running averages beside its state
            beside = {k: ck[k] for k in ("mapping_median", "mapping_quantile") if k in ck}
            filt.load_state({**beside, **ck["filter"]})
            return ck

        ck = _load_resume_file(ckpt_path, reporter, resume)
        if ck is not None:
            history, start = ck["history"], ck["iteration"]
            reporter.log(f"resumed from iteration {start}")
    model = head
    if dist is not None:
        model = torch.nn.parallel.DistributedDataParallel(head)
    state = TrainState(cfg, reporter, rank, mapping_key, len(mapping_views), buffer, filt, head, opt, sched, gen,
                       history, start, start)
    for h in hooks:
        h.on_start(state)

    def save_checkpoint(it):
        if ckpt_path is not None and rank == 0:
            _save_resume_file({"iteration": it, "head": head.state_dict(), "optimizer": opt.state_dict(),
                                "scheduler": sched.state_dict(), "generator": gen.get_state(),
                                "filter": filt.state(), "history": history}, ckpt_path)

    feats, pixels, frames = buffer.features, buffer.pixels, buffer.frame
    targets = buffer.target if cfg.depth_weight > 0 else None
    K, R, T = buffer.frame_K, buffer.frame_R, buffer.frame_t
    share = cfg.batch_size // world
    dev_type = "cuda" if device.type == "cuda" else "cpu"
    amp = amp_dtype(device, cfg.autocast)  # None: float32 (a CPU without native bfloat16, or autocast off)
    scaler = torch.amp.GradScaler("cuda") if (dev_type == "cuda" and amp is not None) else None
    N = cfg.iterations
    # distributed: the ranks agree on the gate and on the filter's set (the minimum over the ranks),
    # reduced on the training device (NCCL takes no CPU tensors) and handed back on the CPU
    def agree(a):
        on_device = a.to(device)
        dist.all_reduce(on_device, op=dist.ReduceOp.MIN)
        return on_device.cpu()

    agree = None if dist is None else agree
    head.train()
    for it in range(start, N):
        if reporter.should_stop():
            save_checkpoint(it)
            reporter.log(f"cancelled at iteration {it}; checkpoint saved")
            state.iteration = it
            for h in hooks:
                h.on_end(state, "cancelled")
            return SCRResult("cancelled", head, it, history, filt.novel_total, filt.novel_kept,
                             buffer_size=len(buffer), seconds=time.time() - t0)
        active = filt.active_indices(it)
        batch = active[torch.randint(len(active), (cfg.batch_size,), generator=gen)]
        mine = batch[rank * share:(rank + 1) * share]
        fr = frames[mine]
        x = feats[mine].to(device).float()
        with autocast_context(device, cfg.autocast):
            coords = model(x)
        novel = buffer.is_novel[mine].to(device)
        w_novel = novel_weight(it, N, cfg.w_max, cfg.w_min, decay_start(cfg, filt, it))
        weights = torch.where(novel, torch.full_like(novel, w_novel, dtype=torch.float32),
                              torch.ones_like(novel, dtype=torch.float32))
        loss, err, valid = ace_loss(coords.float(), pixels[mine].to(device), K[fr].to(device), R[fr].to(device),
                                    T[fr].to(device), circle_tau(it, N, cfg.tau_start, cfg.tau_end), weights,
                                    cfg.pseudo_depth, None if targets is None else targets[mine].to(device),
                                    cfg.depth_weight)
        if observer is not None:
            observer(it, err.detach().float().cpu(), valid.cpu(), novel.cpu())
        opt.zero_grad(set_to_none=True)
        if scaler is not None:
            scaler.scale(loss).backward(), scaler.step(opt), scaler.update()
        else:
            loss.backward()
            opt.step()
        sched.step()
        tau_gate = filt.step(it, mine, err, valid, log=reporter.log, agree=agree)
        if (it + 1) % cfg.report_every == 0 or it + 1 == N:
            with torch.no_grad():
                m_err = err[~novel]
                stats = dict(loss=float(loss), poi_fraction=filt.poi_fraction, gate_tau_px=tau_gate,
                             median_error_px=float(m_err.median()) if len(m_err) else float("nan"),
                             inlier_fraction=float((m_err < 10).float().mean()) if len(m_err) else float("nan"))
            history.append({"iteration": it + 1, **stats})
            reporter.progress(it + 1, N, **stats)
        if filt.gate_at == it:  # the gate opened at this iteration
            state.iteration = it + 1
            for h in hooks:
                h.on_gate_open(state)
        if cfg.checkpoint_every and (it + 1) % cfg.checkpoint_every == 0 and it + 1 < N:
            save_checkpoint(it + 1)
    state.iteration = N
    for h in hooks:
        h.on_end(state, "finished")
    head.eval()
    exports = export_novel_views(head, encoder, buffer, filt, novel_views, cfg) if novel_views else []
    if workdir is not None and rank == 0:
        torch_save_atomic({**head_state(head), "scr_config": cfg.to_dict()}, workdir / "head.pt")
        save_checkpoint(N)
    return SCRResult("finished", head, N, history, filt.novel_total, filt.novel_kept, exports,
                     len(buffer), time.time() - t0, filt.gate_at)


@torch.no_grad()
def export_novel_views(head, encoder, buffer, filt, novel_views, cfg) -> list:
    """Per novel view at feature resolution: ``mask (h, w)`` bool (final PoI set), ``sampled (h, w)``
    bool (cells that entered training: mask & ~sampled never happens), ``error (h, w)``
    reprojection error in working-resolution px and ``coords (h, w, 3)`` predicted scene
    coordinates (NaN where the view's opacity marks a cell invalid)."""
    from .buffer import cell_validity
    import cv2

    masks = filt.masks(buffer)
    sampled = filt.masks(buffer, only_kept=False)
    first_novel = len(buffer.view_names) - len(novel_views)
    out = []
    for ni, item in enumerate(novel_views):
        view = item.view
        gray, cam = resize_for_encoder(item.rgb, view.camera, cfg.buffer.image_height, source=view.name)
        f = encode(encoder, gray, cfg.device, cfg.autocast, source=view.name)
        coords = head.predict_dense(f.to(next(head.parameters()).device)).float().cpu()
        h, w = coords.shape[:2]
        pix = torch.from_numpy(cell_centres(h, w).reshape(-1, 2).astype(np.float32))
        n = len(pix)
        Kt = torch.tensor(cam.K, dtype=torch.float32).expand(n, 3, 3)
        Rt = torch.tensor(view.R, dtype=torch.float32).expand(n, 3, 3)
        tt = torch.tensor(view.t, dtype=torch.float32).expand(n, 3)
        _, err, valid = reprojection(coords.reshape(-1, 3), pix, Kt, Rt, tt)
        err = torch.where(valid, err, torch.full_like(err, float("inf"))).reshape(h, w).numpy()
        alpha = np.ones(gray.shape, np.float32) if item.valid is None else cv2.resize(
            np.asarray(item.valid, np.float32), (gray.shape[1], gray.shape[0]), interpolation=cv2.INTER_AREA)
        ok = cell_validity(alpha, cfg.buffer.alpha_threshold)
        c = coords.numpy().astype(np.float32)
        c[~ok] = np.nan
        err = err.astype(np.float32)
        err[~ok] = np.nan
        out.append({"name": view.name, "mask": masks.get(first_novel + ni, np.zeros((h, w), bool)),
                    "sampled": sampled.get(first_novel + ni, np.zeros((h, w), bool)),
                    "error": err, "coords": c})
    return out


def run_job(params: dict, reporter) -> dict:
    """Job entry point. ``params``: the mapping capture as ``"capture": capture.json`` (its
    mapping views; see ``capture.write_capture_json``) or ``"dataset_7scenes": folder`` with
    optional ``"mapping_frames": [..]``; ``"config"``: SCRConfig settings. Mapping images only (novel
    views and the PoI filter run through the pipeline's ``train`` stage). Writes ``head.pt`` and
    checkpoints under ``reporter.workdir``."""
    from ..core.capture import read_capture_json
    from ..io.datasets import load_7scenes

    cfg = SCRConfig.from_dict(params.get("config"))
    if params.get("capture"):
        capture = read_capture_json(params["capture"])
        mapping = capture.views_of_kind("mapping")
        if not mapping:
            raise InputError(params["capture"], "no mapping views in this capture")
    elif params.get("dataset_7scenes"):
        capture = load_7scenes(params["dataset_7scenes"], params.get("mapping_frames"))
        mapping = capture.views
    else:
        raise InputError("params", "missing 'capture' (capture.json) or 'dataset_7scenes' (folder)")
    result = train_scr(cfg, mapping, [], workdir=reporter.workdir, reporter=reporter, image_root=capture.image_dir)
    if result.status == "cancelled":
        return {"status": "cancelled", "iteration": result.iterations}
    workdir = Path(reporter.workdir)
    return {"status": "finished", "head": str(workdir / "head.pt"), "iterations": result.iterations,
            "poi_kept": result.poi_kept, "novel_total": result.novel_total, "poi_fraction": result.poi_fraction,
            "final_loss": result.history[-1]["loss"] if result.history else None, "seconds": result.seconds}


def _main(argv=None) -> int:
    """``python -m pipeline.scr.train SPEC.json``: SPEC is ``{"config": .., "mapping": [ViewImage npz..]}``
    used by the distributed test and by torchrun jobs; writes ``head.pt`` to SPEC["workdir"]."""
    import sys

    args = sys.argv[1:] if argv is None else argv
    spec = json.loads(Path(args[0]).read_text())

    class _Rep(_NullReporter):
        workdir = Path(spec["workdir"])

    if "dataset_7scenes" in spec or "capture" in spec:
        run_job(spec, _Rep())
        return 0
    from ..core.camera import PinholeCamera
    from ..core.capture import View

    def load(p, kind):
        z = np.load(p)
        K = z["K"]
        cam = PinholeCamera(z["rgb"].shape[1], z["rgb"].shape[0], float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
        return ViewImage(View(Path(p).stem, cam, z["R"], z["t"], kind=kind), z["rgb"], z["alpha"] if "alpha" in z else None)

    mapping = [load(p, "mapping") for p in spec["mapping"]]
    novel = [load(p, "novel") for p in spec.get("novel", [])]
    train_scr(spec["config"], mapping, novel, workdir=spec["workdir"])
    _, rank, _ = _dist()
    import torch.distributed as dist

    if dist.is_initialized():
        dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
