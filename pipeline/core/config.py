"""Pipeline configuration: one nested dict of sections, from defaults, a TOML/JSON file and overrides.

:data:`SCHEMA` is the one place every key is defined: its type, allowed values, default and meaning
(docs/config.md is generated from it: ``python -m pipeline.core.config --markdown > docs/config.md``).
:data:`DEFAULTS`, the SCR dataclasses' defaults (``SCRConfig``, ``BufferConfig``) and the loss
constants (:data:`CONSTANTS`) come from it. :func:`build_config` layers defaults, a workspace's
saved config, a config file, explicit options and ``--set section.key=value`` overrides (value
parsed as JSON when it parses, else kept as a string) and returns a validated config
(:func:`validate_config`); a bad value or an unknown key is a one-line :class:`ConfigError`.
"""
from __future__ import annotations

import copy
import json
import math
import re
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

from .errors import ConfigError


@dataclass(frozen=True)
class Key:
    """One config key. ``default`` is the value used when the key is absent. ``optional`` keys are
    not written into configs (DEFAULTS, config.json): the code that reads them applies ``default``
    when they are unset (or computes a value, as the meaning says)."""

    type: type  # int, float, bool, str or dict (dict: a free-form table passed on as it is)
    default: object
    meaning: str
    min: float | None = None  # inclusive bounds
    max: float | None = None
    gt: float | None = None  # exclusive lower bound
    choices: tuple = ()
    pattern: str = ""  # str keys: a regular expression the whole value must match
    nullable: bool = False  # null (None) is allowed too
    optional: bool = False


@dataclass(frozen=True)
class Constant:
    """A fixed number the code uses, documented beside the keys (not settable)."""

    value: float
    meaning: str


SECTIONS = ("scene", "demo", "gaussians", "novel", "render", "scr", "evaluate", "job")

SCHEMA: dict[str, Key] = {
    # ------------------------------------------------------------------ scene: where the capture comes from
    "scene.source": Key(str, "demo", "demo: render the embedded demo room; colmap: a COLMAP model folder (+ images); "
                        "7scenes: a 7-Scenes style folder (frame-XXXXXX.color.jpg / .pose.txt)",
                        choices=("demo", "colmap", "7scenes")),
    "scene.path": Key(str, "", "colmap / 7scenes: the COLMAP model folder or the 7-Scenes folder"),
    "scene.images": Key(str, "", "colmap: the folder of the photos (empty: found from the model folder)"),
    "scene.query_every": Key(int, 8, "colmap / 7scenes: every n-th frame is a query, the rest are mapping frames "
                             "(0 or 1: no queries)", min=0),
    "scene.query_block": Key(int, 1, "hold out runs of this many consecutive frames instead (every n-th run), leaving "
                             "gaps in the mapping trajectory (benchmarks/redkitchen_gaps.toml)", min=1, optional=True),
    "scene.max_frames": Key(int, 0, "7scenes: use at most this many frames, evenly spread (0: all)", min=0),
    "scene.depth_points": Key(int, 20000, "7scenes: 3DGS start points back-projected from the depth maps", min=0),
    "scene.max_mapping": Key(int, 0, "7scenes: keep only this many mapping frames, evenly spread (0: all; the sparse "
                             "setting)", min=0),
    # ------------------------------------------------------------------ demo: the demo room's capture
    # SCR needs the 320x240 (its features are 8x8 cells; at 160x120 it did not localise at all); 48
    # mapping views keep the 3DGS model's held-out views covered.
    "demo.n_mapping": Key(int, 96, "demo room: number of mapping views (fewer leave the gap queries unseen: "
                          "docs/results.md)", min=1),
    "demo.n_query": Key(int, 8, "demo room: number of query views", min=0),
    "demo.width": Key(int, 320, "demo room: image width (px); SCR needs 320x240, its features are 8x8 cells", min=8),
    "demo.height": Key(int, 240, "demo room: image height (px)", min=8),
    "demo.samples": Key(int, 4, "demo room: Cycles samples per pixel (they only anti-alias)", min=1),
    "demo.seed": Key(int, 0, "demo room: random seed of the camera placement", min=0),
    "demo.sparse_points": Key(int, 4000, "demo room: sparse points of its COLMAP model", min=0),
    "demo.fov_deg": Key(float, 75.0, "demo room: horizontal field of view of the capture's lens (degrees)",
                        gt=0, max=170, optional=True),
    "demo.gap_views": Key(int, 3, "demo room: mapping positions left out around each query (the queries sit in gaps "
                          "of the mapping trajectory, which novel views fill; 0: queries between mapping views)",
                          min=0),
    "demo.n_mapping_up": Key(int, 0, "demo room: extra mapping views looking up (pitch +0.3 rad, headings between "
                             "the ring's), which observe the tops of the walls", min=0, optional=True),
    "demo.query_offset": Key(float, 0.0, "demo room: the queries' distance off the mapping path (m; alternately "
                             "nearer the walls and farther from them than any mapping camera)", min=0, max=0.3,
                             optional=True),
    # ------------------------------------------------------------------ gaussians: the 3DGS model
    "gaussians.ply": Key(str, "", "an existing .ply to import instead of training"),
    "gaussians.depth_weight": Key(float, 0.0, "depth loss weight where the capture has depth registered to its images "
                                  "(the demo room); 0 / unset: off (docs/gaussian_train.md)", min=0, optional=True),
    "gaussians.iterations": Key(int, 1500, "3DGS training iterations", min=1),
    "gaussians.max_side": Key(int, 160, "training images are scaled down so their longest side is at most this (px; "
                              "0: native size; the CPU budget). Formerly gaussians.image_width", min=0),
    "gaussians.sh_degree": Key(int, 1, "spherical-harmonics degree of the colours", min=0, max=3),
    "gaussians.max_gaussians": Key(int, 40000, "cap on the number of Gaussians densification may reach (0: no cap)",
                                   min=0),
    "gaussians.backend": Key(str, "auto", "rasteriser: gsplat (CUDA) or the CPU renderer; auto: gsplat when CUDA and "
                             "gsplat are available", choices=("auto", "cpu", "gsplat")),
    "gaussians.seed": Key(int, 0, "random seed of the training", min=0),
    # ------------------------------------------------------------------ novel: novel-view sampling
    "novel.strategy": Key(str, "neighbourhood", "neighbourhood: perturbed interpolations between nearby anchors; "
                          "gaps: along the longest jumps of the anchors' path (capture order), where it left a "
                          "gap; gaps+neighbourhood: half of each; fisher: the candidates that add the most "
                          "information; auto: fisher for fewer than 20 anchors, gaps where the path's gaps make up "
                          "a tenth of its length, neighbourhood otherwise, as on the measured settings "
                          "(docs/novel_views.md)",
                          choices=("auto", "neighbourhood", "gaps", "gaps+neighbourhood", "fisher")),
    "novel.anchors": Key(str, "mapping", "poses to sample around: mapping; query (the paper's dense protocol, which "
                         "starts from the evaluation poses: for benchmarks only); or a views.json / COLMAP model "
                         "folder of user poses"),
    "novel.count": Key(int, 24, "number of novel views", min=1),
    "novel.max_translation": Key(float, 0.15, "perturbation bound of the camera centre (scene units: metres for "
                                 "7-Scenes)", min=0),
    "novel.max_rotation_deg": Key(float, 10.0, "perturbation bound of the rotation (degrees)", min=0, max=180),
    "novel.gap_factor": Key(float, 3.0, "strategy gaps: a step between consecutive anchors is a gap when it is "
                            "longer than this many times the median step (pose distance)", gt=1.0),
    "novel.min_coverage": Key(float, 0.7, "keep a view only when the scene covers at least this share of the image "
                              "(mean accumulated opacity of the model). Formerly novel.min_opacity", min=0, max=1),
    "novel.seed": Key(int, 0, "random seed of the sampling", min=0),
    "novel.neighbours": Key(int, 4, "neighbourhood: nearest poses each anchor is interpolated towards (pose distance; "
                            "0: perturb the anchors themselves)", min=0, optional=True),
    "novel.rotation_weight": Key(float, 0.5, "pose distance between two cameras: centre distance plus this times "
                                 "their rotation angle (radians)", min=0, optional=True),
    "novel.margin": Key(float, 0.25, "growth of the anchors' camera-centre box the novel cameras stay in (scene "
                        "units)", min=0, optional=True),
    "novel.min_distance": Key(float, 0.10, "nearest geometry in view at least this far (scene units)", min=0,
                              optional=True),
    "novel.candidates": Key(int, 200, "fisher: candidate poses scored", min=1, optional=True),
    # ------------------------------------------------------------------ render: novel views into EXRs
    "render.refiner": Key(str, "warp", "refinement of the renders: warp (mapping photos through the model's depth; "
                          "the default: at least level with raw renders on every measured capture, better with "
                          "gaps, sparse views and photos, docs/results.md), none (raw renders), difix (diffusion) "
                          "or another registered backend (docs/refine.md)"),
    "render.reference_depth_scale": Key(int, 1, "refiners that need geometry (warp): render the mapping views' depth "
                                        "at 1/scale of their resolution (faster; the warp samples it nearest)",
                                        min=1, max=8, optional=True),
    "render.reference_pool": Key(str, "shared", "refiners that need geometry (warp): which mapping views a novel "
                                 "view may take its k references from: shared (the k nearest among the views that "
                                 "are some novel view's nearest: at most one reference depth per novel view to "
                                 "render, and more diverse references; measured better, docs/refine.md) or nearest "
                                 "(the k nearest of all)",
                                 choices=("nearest", "shared"), optional=True),
    "render.refiner_model": Key(str, "", "the refiner's model (name or path; empty: the backend's default)"),
    "render.refiner_options": Key(dict, {}, "free-form options passed to the refiner backend, e.g. "
                                  "{allow_download = false, device = \"cuda\", batch_size = 4, size_mode = \"pad\"} "
                                  "(docs/refine.md)"),
    "render.backend": Key(str, "auto", "rasteriser of the novel views (as gaussians.backend)",
                          choices=("auto", "cpu", "gsplat")),
    # ------------------------------------------------------------------ scr: scene coordinate regression
    # (SCRConfig and BufferConfig in pipeline/scr take their defaults from here)
    "scr.mode": Key(str, "poi", "base: mapping pixels only; poa: every novel pixel too; por: por_count random novel "
                    "pixels; poi: the novel pixels the PoI filter keeps", choices=("base", "poa", "por", "poi")),
    "scr.seed": Key(int, 0, "random seed of the buffer and the training", min=0),
    # 6000 beat 2000 on redkitchen for every mode and lets the PoI gate open on a trained head (docs/scr.md)
    "scr.iterations": Key(int, 6000, "training iterations (each batch_size pixels); 6000 beat 2000 on redkitchen for "
                          "every mode (docs/scr.md)", min=1),
    "scr.encoder": Key(str, "xfeat", "frozen feature encoder: xfeat (weights shipped) or ace (weights supplied by "
                       "you)", choices=("xfeat", "ace"), optional=True),
    "scr.encoder_weights": Key(str, None, "encoder weights file (required for ace; null: xfeat's shipped weights)",
                               nullable=True, optional=True),
    "scr.head_width": Key(int, 256, "width of the regression head's layers", min=1, optional=True),
    "scr.head_blocks": Key(int, 1, "residual blocks (of three layers) in the head", min=0, optional=True),
    "scr.batch_size": Key(int, 5120, "pixels per training iteration", min=1, optional=True),
    "scr.lr_max": Key(float, 0.005, "peak learning rate of the one-cycle schedule (AdamW)", gt=0, optional=True),
    "scr.weight_decay": Key(float, 0.01, "AdamW weight decay", min=0, optional=True),
    "scr.tau_start": Key(float, 50.0, "ACE's circle schedule of the loss threshold: tau_start + tau_end px at the "
                         "start", gt=0, optional=True),
    "scr.tau_end": Key(float, 1.0, "... falling to tau_end px at the end", gt=0, optional=True),
    "scr.w_max": Key(float, 1.0, "novel pixels' loss weight at the start (PoI's linear decay)", min=0, optional=True),
    "scr.w_min": Key(float, 0.01, "novel pixels' loss weight at the end", min=0, optional=True),
    "scr.w_decay_from": Key(str, "start", "where the novel weight's linear decay w_max -> w_min begins: start (the "
                            "paper's: the run's first iteration) or gate (poi: the iteration the PoI gate opens; "
                            "w_max until then; other modes: as start)", choices=("start", "gate"), optional=True),
    "scr.tau_r": Key(float, 10.0, "PoI: reprojection error (px) below which a novel pixel is kept; the gate opens "
                     "when the mapping pixels' median error is below it", gt=0, optional=True),
    "scr.tau_r_quantile": Key(float, None, "PoI: when set, the gate follows the mapping pixels: a novel pixel is "
                              "kept while its error is below the larger of tau_r and this quantile of the mapping "
                              "pixels' errors at that iteration (running average over batches), and the gate opens "
                              "at warmup_fraction; null: the fixed tau_r", gt=0, max=1, nullable=True,
                              optional=True),
    "scr.gate_rule": Key(str, "first", "PoI: when a novel pixel leaves the set: first (the paper's: at its first "
                         "failed check once the gate is open) or majority (once its failed checks outnumber its "
                         "passed ones by two: a pixel as consistent as a median mapping pixel stays however long "
                         "it trains; docs/scr.md)", choices=("first", "majority"), optional=True),
    "scr.warmup_fraction": Key(float, 0.3, "PoI gate: opens at the first iteration past this share of the run at "
                               "which the mapping median error is below tau_r", min=0, max=1, optional=True),
    "scr.gate_latest_fraction": Key(float, 0.8, "PoI gate: opens at this share of the run at the latest (and says "
                                    "so)", min=0, max=1, optional=True),
    "scr.pseudo_depth": Key(float, 10.0, "ACE's loss pulls an invalid predicted point (behind the camera, nearer "
                            "than 0.1 m, farther than 1000 m, or 1000 px off) to the point of its pixel's ray at "
                            "this depth (m); ACE's 10 m suits rooms to buildings", gt=0, optional=True),
    "scr.depth_weight": Key(float, 0.0, "weight of a 3D term on mapping pixels whose capture has registered depth "
                            "(the demo room's exact depth): the distance of the predicted point to the depth's point, "
                            "in px at that depth, robust like the reprojection term; 0 (ACE): RGB only", min=0,
                            optional=True),
    "scr.hold_novel_until_gate": Key(bool, False, "poi: keep novel pixels out of training until the gate opens; "
                                     "false (the paper's way): train them from the start", optional=True),
    "scr.por_count": Key(int, None, "por: the number of random novel pixels to keep (required for por)", min=0,
                         nullable=True, optional=True),
    "scr.autocast": Key(bool, None, "mixed precision: float16 on CUDA, bfloat16 on CPU; null / unset: by the hardware, on "
                        "CUDA and on a CPU that computes bfloat16 natively (AVX512-BF16, AMX), float32 on other "
                        "CPUs (emulated bfloat16 is far slower than float32, docs/scr.md)", nullable=True, optional=True),
    "scr.checkpoint_every": Key(int, 500, "iterations between checkpoints (0: none); the train stage uses a tenth "
                                "of the run (at least 50) when unset", min=0, optional=True),
    "scr.report_every": Key(int, 50, "iterations between progress reports", min=1, optional=True),
    "scr.device": Key(str, "cpu", "torch device: cpu, cuda, cuda:N or mps", pattern=r"cpu|cuda(:\d+)?|mps",
                      optional=True),
    "scr.threads": Key(int, 2, "CPU threads of torch", min=1, optional=True),
    "scr.export_layers": Key(bool, True, "write the PoI layers into the novel views' EXRs (and mask pictures)",
                             optional=True),
    "scr.use_refined": Key(bool, True, "train on the Refined layer when an EXR has one; false: on the raw Gaussian "
                           "render (the ablation's 3dgs+poi)", optional=True),
    "scr.warped_only": Key(bool, False, "novel pixels that the warp refiner left as the Gaussian render (WarpWeight 0) "
                           "count as invalid, like transparent ones: a novel cell enters SCR when at least "
                           "scr.buffer.alpha_threshold of it is opaque and warped (off: measured in docs/refine.md)",
                           optional=True),
    # scr.buffer: the training buffer of frozen features (pipeline/scr/buffer.py)
    "scr.buffer.image_height": Key(int, 480, "SCR's working image height (px; ACE's 480); the pipeline uses the "
                                   "mapping images' height when smaller and this is unset", min=8, optional=True),
    "scr.buffer.samples_per_image": Key(int, 1024, "cells drawn per augmented mapping image", min=1, optional=True),
    "scr.buffer.passes": Key(int, 0, "augmented copies of each mapping image (0: auto, enough for target_entries, "
                             "between 1 and max_passes)", min=0, optional=True),
    "scr.buffer.target_entries": Key(int, 300_000, "auto passes: mapping entries to aim for", min=1, optional=True),
    "scr.buffer.max_passes": Key(int, 16, "auto passes: at most this many", min=1, optional=True),
    "scr.buffer.aug_scale": Key(float, 1.5, "augmentation: image scale drawn from U[1/s, s] (1: none)", min=1,
                                optional=True),
    "scr.buffer.aug_rotation_deg": Key(float, 15.0, "augmentation: in-plane rotation drawn from U[-r, r] (degrees)",
                                       min=0, max=180, optional=True),
    "scr.buffer.aug_brightness": Key(float, 0.1, "augmentation: brightness jitter", min=0, optional=True),
    "scr.buffer.aug_contrast": Key(float, 0.1, "augmentation: contrast jitter", min=0, optional=True),
    "scr.buffer.novel_keep_probability": Key(float, 0.5, "each valid novel cell enters the buffer with this "
                                             "probability (at most once)", min=0, max=1, optional=True),
    "scr.buffer.alpha_threshold": Key(float, 0.5, "novel cells whose mean accumulated opacity is below this are "
                                      "invalid", min=0, max=1, optional=True),
    "scr.buffer.autocast": Key(bool, None, "mixed precision while encoding (unset: as scr.autocast unset)",
                               nullable=True, optional=True),
    # ------------------------------------------------------------------ evaluate, job
    "evaluate.ransac": Key(str, "poselib", "PnP RANSAC solver of the localisation; poselib measured more accurate "
                           "than cv2 USAC (docs/scr.md)", choices=("cv2", "poselib")),
    # evaluate.refine*: test-time pose refinement against a view made at the SCR pose (pipeline/scr/pose_refine.py)
    "evaluate.refine": Key(str, "render", "after SCR + PnP, refine each query's pose: render (a view with depth made "
                           "at the SCR pose, matched with XFeat, PnP-RANSAC again; measured 2-10x lower median error "
                           "on every setting, docs/refine.md) or none (SCR's pose)", choices=("none", "render"),
                           optional=True),
    "evaluate.refine_reference": Key(str, "warp", "refinement's reference view: warp (the nearest mapping photos through "
                                     "the Gaussian depth, the Gaussian render where no photo sees; the warp refiner's "
                                     "default options) or gaussian (the Gaussian render alone)",
                                     choices=("warp", "gaussian"), optional=True),
    "evaluate.refine_passes": Key(int, 1, "refinement passes (each renders a new reference at the last accepted pose)",
                                  min=1, max=3, optional=True),
    "evaluate.refine_min_inliers": Key(int, 50, "a refined pose is accepted only with more PnP inliers than this",
                                       min=4, optional=True),
    "evaluate.refine_max_shift": Key(float, 0.5, "... and a camera centre at most this far from the SCR pose's, as a "
                                     "share of the matched surface's median depth (scale-free: 0.5 m at 1 m); wide "
                                     "enough for the SCR poses refinement measurably rescues (docs/refine.md)",
                                     gt=0, optional=True),
    "evaluate.refine_max_shift_deg": Key(float, 20.0, "... and a rotation at most this far from the SCR pose's (deg; "
                                         "as wide, for the same reason)", gt=0, optional=True),
    "evaluate.refine_threshold": Key(float, 3.0, "refinement's PnP-RANSAC inlier threshold (px at the working height)",
                                     gt=0, optional=True),
    "evaluate.refine_height": Key(int, 480, "refinement's working image height (px; the query's when smaller), "
                                  "rounded down to a multiple of 32 as XFeat wants", min=32, optional=True),
    "evaluate.refine_keypoints": Key(int, 4096, "XFeat keypoints per image (its detector's top k)", min=16,
                                     optional=True),
    "evaluate.refine_min_similarity": Key(float, 0.82, "mutual nearest-neighbour matches of XFeat descriptors need more "
                                          "than this cosine similarity (XFeat's own matcher's default; 0 or less: no "
                                          "floor)",
                                          min=-1, max=1, optional=True),
    "job.python": Key(str, "", "Python interpreter of the background jobs (empty: $POI_PYTHON, a .venv beside the "
                      "add-on, else this one)"),
}

# Fixed constants of ACE's loss (pipeline/scr/loss.py reads them from here).
CONSTANTS: dict[str, Constant] = {
    "scr.loss.min_depth": Constant(0.1, "a predicted point nearer the camera than this (m) is invalid"),
    "scr.loss.max_depth": Constant(1000.0, "... or farther than this (m)"),
    "scr.loss.max_reprojection": Constant(1000.0, "... or reprojected farther than this (px); also the error "
                                          "stored for invalid predictions"),
}

# Options of a refiner backend (``render.refiner_options`` when ``render.refiner`` names it), checked
# like keys (pipeline/views/warp.py's WarpSettings and the add-on's Refine panel read them from here).
REFINER_OPTIONS: dict[str, dict[str, Key]] = {
    "warp": {
        "k": Key(int, 4, "how many nearest mapping photos each novel view is warped from", min=1),
        "depth_tolerance": Key(float, 0.05, "a photo sees the point when its depth agrees within this share "
                               "(relative tolerance of the visibility test)", gt=0),
        "blend": Key(str, "angle", "how the photos that see a point are combined; angle: a blend, the closer "
                     "viewing angle weighing more; best: the photo with the closest viewing angle",
                     choices=("angle", "best")),
        "min_depth": Key(float, 0.05, "depths (novel and reference camera z, m) at or below this count as no depth "
                         "or behind the camera", min=0),
        "depth": Key(str, "median", "which rendered depth the warp uses; median keeps edges, mean is the "
                     "alpha-weighted expected depth", choices=("median", "mean")),
    },
}

# Old names: mapped to the new key with a one-line warning (printed once per key and process).
RENAMED = {"novel.min_opacity": "novel.min_coverage", "gaussians.image_width": "gaussians.max_side"}
# Keys nothing reads any more: dropped with a one-line warning (old workspaces' config.json has them).
REMOVED = ("scene.name", "scene.image_width", "capture.align_up", "capture.background_images")
REMOVED_SECTIONS = ("capture",)
_WARNED: set = set()


def schema_default(key: str):
    """The default of ``key`` (a copy), for the code that reads the key (SCRConfig, BufferConfig)."""
    return copy.deepcopy(SCHEMA[key].default)


def setting_spec(name: str) -> Key:
    """The :class:`Key` of a config key, or of a refiner's option named
    ``refiner_options.<backend>.<option>`` (:data:`REFINER_OPTIONS`)."""
    if name.startswith("refiner_options."):
        _, backend, option = name.split(".", 2)
        return REFINER_OPTIONS[backend][option]
    return SCHEMA[name]


def _defaults() -> dict:
    out: dict = {s: {} for s in SECTIONS}
    for key, spec in SCHEMA.items():
        if spec.optional:
            continue
        *parents, leaf = key.split(".")
        node = out
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = copy.deepcopy(spec.default)
    return out


# Every non-optional key with its default, by section (the add-on's panels read it).
DEFAULTS: dict = _defaults()


def deep_merge(base: dict, override: dict, _prefix: str = "") -> dict:
    """``base`` with ``override`` laid over it: sections merge key by key, values replace. A
    free-form table (a ``Key(dict)`` such as ``render.refiner_options``) is one value, so a later
    layer replaces it whole: ``refiner_options = {}`` in a config file clears the options a
    workspace's saved config.json had, instead of keeping them under the new settings."""
    out = copy.deepcopy(base)
    for key, value in override.items():
        spec = SCHEMA.get(_prefix + key)
        if isinstance(value, dict) and isinstance(out.get(key), dict) and not (spec and spec.type is dict):
            out[key] = deep_merge(out[key], value, f"{_prefix}{key}.")
        else:
            out[key] = copy.deepcopy(value)
    return out


def with_threads(cfg: dict, threads: int | None) -> dict:
    """``cfg`` with ``scr.threads`` set to ``threads`` (a job's share of the machine), or ``cfg``
    itself when ``threads`` is None. The share is what a run may use, not what it computes
    (threads change results by float rounding only): callers keep it out of keys."""
    return cfg if threads is None else deep_merge(cfg, {"scr": {"threads": int(threads)}})


def _warn_once(tag: str, message: str) -> None:
    if tag not in _WARNED:
        _WARNED.add(tag)
        print(f"warning: {message}", file=sys.stderr)


def _get(cfg: dict, dotted: str):
    node = cfg
    for k in dotted.split("."):
        if not isinstance(node, dict) or k not in node:
            return _MISSING
        node = node[k]
    return node


def _pop(cfg: dict, dotted: str):
    *parents, leaf = dotted.split(".")
    node = cfg
    for k in parents:
        node = node.get(k) if isinstance(node, dict) else None
    return node.pop(leaf) if isinstance(node, dict) and leaf in node else _MISSING


def _put(cfg: dict, dotted: str, value) -> None:
    *parents, leaf = dotted.split(".")
    node = cfg
    for k in parents:
        node = node.setdefault(k, {})
    node[leaf] = value


_MISSING = object()


def migrate_config(cfg: dict, path=None) -> dict:
    """A copy of ``cfg`` (one layer: a file, a saved config.json, options) with old key names
    mapped to the new ones (:data:`RENAMED`) and unused keys dropped (:data:`REMOVED`), each with a
    one-line warning printed once. Both an old and its new name set: ConfigError."""
    cfg = copy.deepcopy(cfg)
    where = f"{path}: " if path else ""
    for old, new in RENAMED.items():
        value = _pop(cfg, old)
        if value is _MISSING:
            continue
        if _get(cfg, new) is not _MISSING:
            raise ConfigError(old, f"renamed to {new}, which is set too: keep only {new}", path)
        _put(cfg, new, value)
        _warn_once(f"renamed {old}", f"{where}config key {old} is now {new} (read as {new}; rename it there)")
    for old in REMOVED:
        if _pop(cfg, old) is not _MISSING:
            _warn_once(f"removed {old}", f"{where}config key {old} is no longer used (ignored)")
    for section in REMOVED_SECTIONS:
        if cfg.get(section) == {}:
            del cfg[section]
    return cfg


def _describe(spec: Key) -> str:
    """What a key accepts, as the error messages and docs/config.md say it."""
    if spec.choices:
        text = "one of " + ", ".join(map(str, spec.choices))
    else:
        text = {int: "a whole number", float: "a number", bool: "true or false", str: "a string",
                dict: "a table"}[spec.type]
        if spec.min is not None and spec.max is not None:
            text += f" in [{spec.min:g}, {spec.max:g}]"
        elif spec.min is not None:
            text += f" >= {spec.min:g}"
        elif spec.max is not None:
            text += f" <= {spec.max:g}"
        if spec.gt is not None:
            text += f" > {spec.gt:g}"
        if spec.pattern:
            text += f" matching {spec.pattern}"
    return text + (" or null" if spec.nullable else "")


def check_value(key: str, value, path=None):
    """``value`` of ``key`` normalised (an int for a float key becomes a float; a float with no
    fraction for an int key an int); ConfigError when the schema does not allow it. Strings are
    never converted to numbers or booleans."""
    return check_setting(key, SCHEMA[key], value, path)


def check_setting(name: str, spec: Key, value, path=None):
    """:func:`check_value` for any :class:`Key` (a refiner option, a schema key): the value
    normalised, or a ConfigError naming ``name``. A numpy scalar counts as its Python value."""
    if type(value).__module__ == "numpy" and hasattr(value, "item") and getattr(value, "ndim", None) == 0:
        value = value.item()
    key = name
    if value is None and spec.nullable:
        return None

    def bad():
        shown = "null" if value is None else repr(value)
        if spec.choices and isinstance(value, str):
            return ConfigError(key, f"must be {_describe(spec)} (got {shown})", path)
        return ConfigError(key, f"expected {_describe(spec)}, got {shown}", path)

    if spec.type is bool:
        if not isinstance(value, bool):
            raise bad()
        return value
    if spec.type is int:
        if isinstance(value, float) and math.isfinite(value) and value.is_integer():
            value = int(value)
        if not isinstance(value, int) or isinstance(value, bool):
            raise bad()
    elif spec.type is float:
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
            raise bad()
        value = float(value)
    elif spec.type is str:
        if not isinstance(value, str):
            raise bad()
        if spec.pattern and not re.fullmatch(spec.pattern, value):
            raise bad()
    elif spec.type is dict:
        if not isinstance(value, dict):
            raise bad()
        return copy.deepcopy(value)
    if spec.choices and value not in spec.choices:
        raise bad()
    if spec.type in (int, float):
        if ((spec.min is not None and value < spec.min) or (spec.max is not None and value > spec.max)
                or (spec.gt is not None and value <= spec.gt)):
            raise bad()
    return value


def _children(prefix: str) -> list[str]:
    """The names directly under ``prefix`` ("scr" -> mode, seed, ..., buffer)."""
    out = []
    for key in SCHEMA:
        if key.startswith(prefix + "."):
            name = key[len(prefix) + 1:].split(".")[0]
            if name not in out:
                out.append(name)
    return out


def _check_table(prefix: str, table: dict, path) -> dict:
    out = {}
    for name, value in table.items():
        key = f"{prefix}.{name}"
        if key in SCHEMA:
            out[name] = check_value(key, value, path)
        elif name in _children(prefix):  # a sub-table, e.g. scr.buffer
            if not isinstance(value, dict):
                raise ConfigError(key, f"expected a table ({', '.join(_children(key))}), got {value!r}", path)
            out[name] = _check_table(key, value, path)
        else:
            raise ConfigError("", f"unknown key {key} (known: {', '.join(_children(prefix))})", path)
    return out


def validate_config(cfg: dict, path=None, *, partial: bool = False) -> dict:
    """The config ``cfg`` checked against :data:`SCHEMA` and normalised: old key names mapped,
    values coerced where that is safe (see :func:`check_value`) and, unless ``partial`` (one
    layer, e.g. a file), the defaults filled in. Raises ConfigError naming the key (and ``path``,
    the file the values came from)."""
    if not isinstance(cfg, dict):
        raise ConfigError("", "a config must be a table of sections", path)
    cfg = migrate_config(cfg, path)
    out = {}
    for section, table in cfg.items():
        if section not in SECTIONS:
            raise ConfigError("", f"unknown section {section} (known: {', '.join(SECTIONS)})", path)
        if not isinstance(table, dict):
            raise ConfigError(section, f"expected a table of keys ({', '.join(_children(section))}), got {table!r}",
                              path)
        out[section] = _check_table(section, table, path)
    return out if partial else deep_merge(DEFAULTS, out)


def load_config_file(path) -> dict:
    """One config layer from a TOML or JSON file, checked (:func:`validate_config`, partial):
    errors name the file."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError("", "config file not found", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError("", f"cannot read config ({exc})", path) from None
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            data = tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError("", f"cannot parse config: {exc}", path) from None
    if not isinstance(data, dict):
        raise ConfigError("", "config must be a table of sections", path)
    return validate_config(data, path, partial=True)


def parse_override(text: str) -> tuple[list[str], object]:
    """``section.key=value`` -> (``[section, key]``, value parsed as JSON when it parses, else the
    text). ConfigError when there is no ``=`` or no key."""
    if "=" not in text:
        raise ConfigError("--set", f"expects section.key=value, got {text!r}")
    key, raw = text.split("=", 1)
    keys = key.strip().split(".")
    if len(keys) < 2 or not all(keys):
        raise ConfigError("--set", f"expects section.key=value, got {text!r}")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return keys, value


def _apply_override(cfg: dict, item: str) -> None:
    keys, value = parse_override(item)
    dotted = RENAMED.get(".".join(keys), ".".join(keys))
    if dotted != ".".join(keys):
        _warn_once(f"renamed {'.'.join(keys)}", f"--set {'.'.join(keys)}: the key is now {dotted}")
    elif dotted in REMOVED:
        _warn_once(f"removed {dotted}", f"--set {dotted}: the key is no longer used (ignored)")
        return
    keys = dotted.split(".")
    spec = SCHEMA.get(dotted)
    if spec is not None and spec.type is str and not isinstance(value, str) and not (value is None and spec.nullable):
        value = item.split("=", 1)[1]  # a string key takes the text as it is (--set scene.path=2024)
    if keys[0] not in cfg:
        raise ConfigError("", f"--set {item}: unknown section {keys[0]} (known: {', '.join(SECTIONS)})")
    node = cfg
    for depth, k in enumerate(keys[:-1]):
        if depth > 0 and k not in node:
            node[k] = {}  # a sub-table the defaults leave out, e.g. scr.buffer
        if not isinstance(node[k], dict):
            raise ConfigError(".".join(keys[:depth + 1]), f"is a value, not a section (--set {item})")
        node = node[k]
    node[keys[-1]] = value


def build_config(config_file=None, overrides: list[str] | None = None, extra: dict | None = None,
                 base: dict | None = None) -> dict:
    """Defaults <- ``base`` (a workspace's saved config) <- config file <- ``extra`` (explicit CLI
    options) <- ``--set`` overrides; validated (:func:`validate_config`), so a bad value or an
    unknown key is a ConfigError before anything is written."""
    cfg = copy.deepcopy(DEFAULTS)
    if base:
        cfg = deep_merge(cfg, validate_config(base, "saved config", partial=True))
    if config_file:
        cfg = deep_merge(cfg, load_config_file(config_file))
    if extra:
        cfg = deep_merge(cfg, migrate_config(extra))
    for item in overrides or []:
        _apply_override(cfg, item)
    return validate_config(cfg)


# ------------------------------------------------------------------------------------- docs

def _md_value(value) -> str:
    return f"`{json.dumps(value)}`"


def markdown() -> str:
    """docs/config.md: every key with its type, default and meaning (from :data:`SCHEMA`)."""
    lines = [
        "# Configuration keys",
        "",
        "<!-- Generated from pipeline/core/config.py: .venv/bin/python -m pipeline.core.config --markdown "
        "> docs/config.md -->",
        "",
        "A config file (TOML or JSON, `--config`) holds any of these keys by section; `--set section.key=value` "
        "overrides one (the value is parsed as JSON when it parses, else taken as text). Later layers win: "
        "defaults, the workspace's saved config.json (single-stage commands), the config file, the command's own "
        "options, `--small`, `--set`. A free-form table (`render.refiner_options`) is one value: a later layer replaces it whole. The result is checked before anything is written or any job starts: an "
        "unknown key or a value outside its type or range is a one-line error naming the key (and the file). "
        "Text is never read as a number: `iterations = \"300\"` in a file is an error, `--set scr.iterations=300` "
        "is a number.",
        "",
        "*unset: X* marks an optional key: it is not written into config.json and the code that reads it uses X "
        "(or computes a value, as its meaning says).",
        "",
        "Old names still load, mapped to the new key with a one-line warning: "
        + ", ".join(f"`{o}` -> `{n}`" for o, n in RENAMED.items())
        + ". Keys nothing reads any more are ignored with a warning: "
        + ", ".join(f"`{k}`" for k in REMOVED) + ".",
    ]
    for section in SECTIONS:
        lines += ["", f"## [{section}]", "", "| key | type | default | meaning |", "|---|---|---|---|"]
        for key, spec in SCHEMA.items():
            if key.split(".")[0] != section:
                continue
            default = _md_value(spec.default)
            cells = [f"`{key}`", _describe(spec), "*unset:* " + default if spec.optional else default, spec.meaning]
            lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    for backend, options in REFINER_OPTIONS.items():
        lines += ["", f"## render.refiner_options of the {backend} refiner", "",
                  f"Checked like the keys above when `render.refiner = \"{backend}\"`; an unset option takes its "
                  "default.", "", "| option | type | default | meaning |", "|---|---|---|---|"]
        for name, spec in options.items():
            cells = [f"`{name}`", _describe(spec), _md_value(spec.default), spec.meaning]
            lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    lines += ["", "## Fixed constants", "", "Not settable; pipeline/scr/loss.py reads them from the schema.", "",
              "| name | value | meaning |", "|---|---|---|"]
    for name, c in CONSTANTS.items():
        lines.append(f"| `{name}` | `{c.value:g}` | {c.meaning} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    if sys.argv[1:] != ["--markdown"]:
        print("usage: python -m pipeline.core.config --markdown > docs/config.md", file=sys.stderr)
        raise SystemExit(2)
    sys.stdout.write(markdown())
