"""Pipeline configuration: one nested dict of sections, from defaults, a TOML/JSON file and overrides.

Every option of every stage lives here, so one config file can hold them all; the command line
overrides single keys with ``--set section.key=value`` (value parsed as JSON when it parses, else
kept as a string).
"""
from __future__ import annotations

import copy
import json
import tomllib
from pathlib import Path

from .errors import InputError

DEFAULTS: dict = {
    "scene": {
        # "demo": render the embedded demo room; "colmap": a COLMAP model folder (+ images);
        # "7scenes": a 7-Scenes style folder (frame-XXXXXX.color.jpg/.pose.txt).
        "source": "demo",
        "path": "",
        "images": "",
        "name": "",
        # 7-Scenes / COLMAP: every n-th frame is a query, the rest are mapping frames. Optional
        # "query_block": k holds out runs of k consecutive frames instead (every n-th run), leaving
        # gaps in the mapping trajectory (benchmarks/redkitchen_gaps.toml).
        "query_every": 8,
        "max_frames": 0,
        "image_width": 0,  # 0: native size
        "depth_points": 20000,  # 7scenes: 3DGS start points back-projected from the depth maps
        "max_mapping": 0,  # 7scenes: keep only this many mapping frames, evenly spread (0: all; sparse setting)
    },
    # The demo room's capture. SCR needs the 320x240 (its features are 8x8 cells; at 160x120 it
    # did not localise at all); 48 mapping views keep the 3DGS model's held-out views covered.
    "demo": {"n_mapping": 48, "n_query": 8, "width": 320, "height": 240, "samples": 4, "seed": 0,
             "sparse_points": 4000},
    "capture": {"align_up": "none", "background_images": False},
    "gaussians": {
        "ply": "",  # an existing .ply to import instead of training
        # optional "depth_weight": depth loss weight where the capture has depth registered to its
        # images (the demo room); 0 / absent: off (docs/gaussian_train.md)
        "iterations": 1500,
        "image_width": 160,
        "sh_degree": 1,
        "max_gaussians": 40000,
        "backend": "auto",
        "seed": 0,
    },
    "novel": {
        "strategy": "neighbourhood",  # or "fisher"
        # poses to sample around: "mapping"; "query" (the paper's dense protocol, which starts from
        # the evaluation poses: for benchmarks only, it uses the test poses); or a views.json /
        # COLMAP model folder of user poses (a planned route)
        "anchors": "mapping",
        "count": 24,
        "max_translation": 0.15,
        "max_rotation_deg": 10.0,
        "min_opacity": 0.7,
        "seed": 0,
    },
    # refiner_options: passed to the refiner backend (e.g. {"allow_download": false, "device": "cuda",
    # "batch_size": 4, "size_mode": "pad"}), see docs/refine.md.
    "render": {"refiner": "none", "refiner_model": "", "refiner_options": {}, "backend": "auto"},
    # SCR iterations (x 5120 pixels): measured on redkitchen (docs/scr.md), 6000 beat 2000 for every
    # mode (base 1.87 -> 1.42 cm, 3 seeds) and let the PoI gate open on a trained head, at ~190 s on 2 cores.
    "scr": {"mode": "poi", "seed": 0, "iterations": 6000},
    "evaluate": {"ransac": "poselib"},  # measured more accurate than cv2 USAC (docs/scr.md)
    "job": {"python": ""},
}


def deep_merge(base: dict, override: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def load_config_file(path) -> dict:
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(path, "config file not found") from None
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            data = tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise InputError(path, f"cannot parse config: {exc}") from None
    if not isinstance(data, dict):
        raise InputError(path, "config must be a table of sections")
    unknown = sorted(set(data) - set(DEFAULTS))
    if unknown:
        raise InputError(path, f"unknown config section(s): {', '.join(unknown)} (known: {', '.join(DEFAULTS)})")
    return data


def parse_override(text: str) -> tuple[list[str], object]:
    if "=" not in text:
        raise ValueError(f"--set expects section.key=value, got {text!r}")
    key, raw = text.split("=", 1)
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return key.strip().split("."), value


def build_config(config_file=None, overrides: list[str] | None = None, extra: dict | None = None,
                 base: dict | None = None) -> dict:
    """Defaults <- ``base`` (a workspace's saved config) <- config file <- ``extra`` (explicit CLI
    options) <- ``--set`` overrides."""
    cfg = copy.deepcopy(DEFAULTS)
    if base:
        cfg = deep_merge(cfg, {k: v for k, v in base.items() if k in DEFAULTS})
    if config_file:
        cfg = deep_merge(cfg, load_config_file(config_file))
    if extra:
        cfg = deep_merge(cfg, extra)
    for item in overrides or []:
        keys, value = parse_override(item)
        if len(keys) < 2:
            raise ValueError(f"--set {item}: expects section.key=value")
        if keys[0] not in cfg:
            raise ValueError(f"--set {item}: unknown section {keys[0]!r} (known: {', '.join(DEFAULTS)})")
        node = cfg
        for depth, k in enumerate(keys[:-1]):
            if depth > 0 and k not in node:
                node[k] = {}  # a sub-table the defaults leave out, e.g. scr.buffer
            if not isinstance(node[k], dict):
                raise ValueError(f"--set {item}: {k!r} is a value, not a section")
            node = node[k]
        node[keys[-1]] = value
    return cfg
