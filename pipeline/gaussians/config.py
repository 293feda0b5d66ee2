"""Settings of a 3DGS training run and the schedules that read them, in one place.

:class:`TrainConfig` (the ``[gaussians]`` config keys default to the schema's), INRIA's 30k
schedule scaled to the run (:func:`schedule`: densification, opacity reset, SH degree steps), the
position learning-rate decay, the active SH degree and the depth-loss weight per iteration.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from ..core.config import check_value, schema_default
from ..core.errors import ConfigError

# TrainConfig fields that are config keys (``[gaussians]``): their defaults and ranges are the schema's.
SCHEMA_FIELDS = {"iterations": "gaussians.iterations", "max_side": "gaussians.max_side",
                 "sh_degree": "gaussians.sh_degree", "max_gaussians": "gaussians.max_gaussians",
                 "backend": "gaussians.backend", "seed": "gaussians.seed", "lambda_depth": "gaussians.depth_weight"}
INRIA_ITERATIONS = 30_000  # the run INRIA's schedule below is written for
# The schedule: INRIA's values at 30k iterations, scaled to the run (same fractions), with floors
# for short runs: densification starts after and is spaced by at least 50 steps (statistics over
# enough renders; docs/gaussian_train.md), and opacity is reset at most every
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


def depth_weight(config: "TrainConfig", iteration: int) -> float:
    """``lambda_depth`` decayed exponentially to ``lambda_depth * lambda_depth_final_ratio``."""
    if config.lambda_depth <= 0:
        return 0.0
    t = min(max(iteration / max(1, config.iterations), 0.0), 1.0)
    return float(config.lambda_depth * config.lambda_depth_final_ratio ** t)


def config_from_params(data: dict | None) -> TrainConfig:
    """A config from job parameters: the schedule scaled to ``iterations`` (:func:`schedule`)
    unless ``scale_schedule`` is false (INRIA's 30k schedule as it is); every other key is a
    :class:`TrainConfig` field (:meth:`TrainConfig.from_dict`)."""
    data = dict(data or {})
    if not bool(data.pop("scale_schedule", True)):
        data = {**schedule(INRIA_ITERATIONS), **data}
    return TrainConfig.from_dict(data)
