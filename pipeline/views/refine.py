"""Diffusion refinement of novel views as a pluggable stage (bpy-free, torch-free at import).

A *refiner* turns rendered novel views into cleaner images (the EXR's ``Refined`` layer, and what
SCR trains on when refinement is on). Backends live in a registry by name:

* ``none``  -- identity (default): returns copies of the inputs.
* ``warp``  -- image-based: colours from the nearest mapping photos, warped through the Gaussian
  model's depth where the photos see the point (:mod:`.warp`; numpy + OpenCV, no weights).
* ``difix`` -- Difix3D+ (SD-Turbo fine-tune, one step at timestep 199, prompt "remove degradation",
  guidance 0), optionally with a reference view (the nearest mapping camera); see
  :mod:`.difix`. Needs torch, diffusers and transformers, imported only when used.

Usage::

    refiner = get_refiner("difix", model="nvidia/difix_ref", device="cuda")
    refined = refiner.refine(images, references=[mapping_images[nearest_reference_view(v, mapping)] ...])

Images are lists of ``H x W x 3`` float32 arrays in 0..1 of any size; outputs have exactly the input
sizes. Model inputs are padded (default) or resized to multiples of 8 and mapped back.
"""
from __future__ import annotations

import importlib.util
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Sequence

from ..core.errors import InputError, StageError

if TYPE_CHECKING:  # numpy is imported where it is used: the UI imports this module (Blender builds without numpy)
    import numpy as np

from .refiner_base import (DIFIX_LICENCE, IdentityRefiner, Refiner, batches, check_image,  # noqa: F401 (re-exported)
                           from_model_size, model_size, pose_scores, resize_image, round_up, to_model_size)

# ---------------------------------------------------------------- registry


@dataclass(frozen=True)
class RefinerBackend:
    """A registered backend: how to build it and what it needs."""

    name: str
    factory: Callable[..., Refiner]
    label: str
    description: str
    licence: str | None = None
    #: Python modules that must be importable in the job's interpreter
    requires: tuple[str, ...] = ()
    #: how to install them, shown when they are missing
    install_hint: str = ""


_BACKENDS: dict[str, RefinerBackend] = {}


def register_refiner(backend: RefinerBackend) -> None:
    """Add (or replace) a backend; another model plugs in here."""
    _BACKENDS[backend.name] = backend


def available_refiners() -> list[RefinerBackend]:
    return list(_BACKENDS.values())


def refiner_backend(name: str) -> RefinerBackend:
    try:
        return _BACKENDS[name]
    except KeyError:
        raise StageError(f"unknown refiner {name!r}; available: {', '.join(_BACKENDS)}") from None


def missing_packages(name: str) -> list[str]:
    """Modules the backend needs that this interpreter cannot import (checked without importing)."""
    return [m for m in refiner_backend(name).requires if importlib.util.find_spec(m) is None]


def get_refiner(name: str = "none", **options) -> Refiner:
    """Build the refiner ``name`` ('none', 'difix', or any registered backend) with its options.

    Raises StageError naming what is missing (packages, weights) and how to get it.
    """
    backend = refiner_backend(name)
    missing = missing_packages(name)
    if missing:
        raise StageError(
            f"refiner {name!r} needs the Python package(s) {', '.join(missing)}, which are not installed "
            f"in this interpreter ({_python_label()}). {backend.install_hint}"
        )
    return backend.factory(**options)


def _python_label() -> str:
    import sys

    return sys.executable or "python"


def _difix_factory(**options) -> Refiner:
    from .difix import DifixRefiner

    return DifixRefiner(**options)


def _warp_factory(**options) -> Refiner:
    from .warp import WarpRefiner

    return WarpRefiner(**options)


register_refiner(RefinerBackend("none", lambda **_: IdentityRefiner(), "None", "No refinement (Refined = render)"))
register_refiner(RefinerBackend(
    "warp",
    _warp_factory,
    "Warp (mapping photos)",
    "Colours from the nearest mapping photos warped through the Gaussian model's depth, where the "
    "photos see the point; the render elsewhere. CPU, no weights",
    requires=("numpy", "cv2"),
    install_hint="numpy and opencv-python-headless are in requirements.txt.",
))
register_refiner(RefinerBackend(
    "difix",
    _difix_factory,
    "Difix3D+",
    "Single-step diffusion (SD-Turbo based) that removes rendering artefacts; optional reference view",
    licence=DIFIX_LICENCE,
    requires=("torch", "diffusers", "transformers", "safetensors", "huggingface_hub"),
    install_hint="Install them into the job Python: pip install diffusers==0.43.0 transformers==5.27.0 "
                 "(see requirements.txt).",
))


# ---------------------------------------------------------------- weights lookup (no network)


def hf_cache_dir() -> Path:
    """The Hugging Face hub cache folder, resolved as huggingface_hub does ($HF_HUB_CACHE, $HF_HOME)."""
    if os.environ.get("HF_HUB_CACHE"):
        return Path(os.environ["HF_HUB_CACHE"]).expanduser()
    home = os.environ.get("HF_HOME") or os.path.join(os.environ.get("XDG_CACHE_HOME", "~/.cache"), "huggingface")
    return Path(home).expanduser() / "hub"


def find_cached_model(repo_id: str, cache_dir: str | os.PathLike | None = None) -> Path | None:
    """The newest snapshot folder of ``repo_id`` in the local hub cache, or None (no network)."""
    root = Path(cache_dir).expanduser() if cache_dir else hf_cache_dir()
    snapshots = root / ("models--" + repo_id.replace("/", "--")) / "snapshots"
    if not snapshots.is_dir():
        return None
    ref = root / ("models--" + repo_id.replace("/", "--")) / "refs" / "main"
    if ref.is_file():
        snap = snapshots / ref.read_text().strip()
        if snap.is_dir():
            return snap
    candidates = sorted((p for p in snapshots.iterdir() if p.is_dir()), key=lambda p: p.stat().st_mtime)
    return candidates[-1] if candidates else None


@dataclass
class RefinerStatus:
    """Whether a backend can run here, and if not, what is missing."""

    name: str
    ready: bool
    problems: list[str] = field(default_factory=list)
    licence: str | None = None
    weights: str | None = None

    def summary(self) -> str:
        if self.ready:
            return f"{self.name}: ready" + (f" (weights: {self.weights})" if self.weights else "")
        return f"{self.name}: " + "; ".join(self.problems)


def refiner_status(name: str, model: str | None = None, cache_dir: str | None = None,
                   allow_download: bool = False) -> RefinerStatus:
    """Check packages and weights of a backend without importing torch or touching the network."""
    backend = refiner_backend(name)
    status = RefinerStatus(name, True, licence=backend.licence)
    missing = missing_packages(name)
    if missing:
        status.problems.append(f"missing packages {', '.join(missing)} ({backend.install_hint})")
    if name == "difix":
        model = model or "nvidia/difix"
        if Path(model).expanduser().is_dir():
            status.weights = str(Path(model).expanduser())
        else:
            snap = find_cached_model(model, cache_dir)
            if snap is not None:
                status.weights = str(snap)
            elif not allow_download:
                status.problems.append(
                    f"weights {model!r} are not in the Hugging Face cache ({Path(cache_dir) if cache_dir else hf_cache_dir()}); "
                    f"run `huggingface-cli download {model}` or allow downloads")
    status.ready = not status.problems
    return status


# ---------------------------------------------------------------- reference view


def nearest_reference_view(target_view, mapping_views: Sequence, angle_weight: float = 1.0) -> int:
    """Index of the mapping view nearest to ``target_view``: camera-centre distance + rotation angle.

    Views are anything with COLMAP world-to-camera ``R`` (3x3) and ``t`` (3,), e.g.
    :class:`pipeline.core.capture.View`. The score is ``|c_target - c_mapping| + angle_weight * angle``,
    the angle of ``R_target R_mapping^T`` in radians (so 1 scene unit ~ 1 radian by default).
    """
    return int(nearest_reference_views([target_view], mapping_views, angle_weight)[0])


def nearest_reference_views(target_views: Sequence, mapping_views: Sequence, angle_weight: float = 1.0) -> np.ndarray:
    """Vectorised :func:`nearest_reference_view` for several targets."""
    import numpy as np

    return np.array([k_nearest_reference_views(v, mapping_views, 1, angle_weight)[0] for v in target_views],
                    dtype=np.int64)


def k_nearest_reference_views(target_view, mapping_views: Sequence, k: int, angle_weight: float = 1.0) -> list[int]:
    """Indices of the ``k`` mapping views nearest to ``target_view`` (score of
    :func:`nearest_reference_view`), nearest first."""
    import numpy as np

    score = pose_scores(target_view, mapping_views, angle_weight)
    return [int(i) for i in np.argsort(score, kind="stable")[:max(1, int(k))]]


# ---------------------------------------------------------------- command line (job Python checks)


def check_refiner_in_job_python(name: str, model: str | None = None, allow_download: bool = False,
                                python_preference: str = "", timeout: float = 120.0) -> RefinerStatus:
    """:func:`refiner_status` evaluated by the background jobs' interpreter (where torch lives).

    Runs ``python -m pipeline.views.refine --check`` in a subprocess, so Blender's own Python needs none
    of the backend's packages. Raises StageError/InputError when no job Python is found.
    """
    import json
    import subprocess

    from ..workspace.job import find_job_python

    refiner_backend(name)
    python = find_job_python(python_preference, module="numpy")
    package_dir = Path(__file__).resolve().parents[1]  # the pipeline package
    cmd = [python, "-m", f"{package_dir.name}.views.refine", "--check", name]
    if model:
        cmd += ["--model", str(model)]
    if allow_download:
        cmd.append("--allow-download")
    try:
        done = subprocess.run(cmd, cwd=str(package_dir.parent), capture_output=True, text=True,
                              timeout=timeout, stdin=subprocess.DEVNULL)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise StageError(f"could not run the refiner check with {python}: {exc}") from exc
    try:
        report = json.loads(done.stdout.strip().splitlines()[-1])
    except (IndexError, ValueError):
        tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["no output"]
        raise StageError(f"refiner check failed in {python}: {tail[0]}") from None
    return RefinerStatus(report.get("name", name), bool(report.get("ready")), list(report.get("problems", [])),
                         refiner_backend(name).licence, report.get("weights"))


def main(argv: list[str] | None = None) -> int:
    """``python -m pipeline.views.refine --check NAME [--model M]``: print whether the backend can run."""
    import argparse
    import json

    parser = argparse.ArgumentParser(prog="python -m pipeline.views.refine", description=main.__doc__)
    parser.add_argument("--check", default="difix", help="backend name")
    parser.add_argument("--model", default=None, help="local folder or Hugging Face repo id")
    parser.add_argument("--allow-download", action="store_true")
    args = parser.parse_args(argv)
    try:
        st = refiner_status(args.check, model=args.model, allow_download=args.allow_download)
    except StageError as exc:
        print(json.dumps({"name": args.check, "ready": False, "problems": [str(exc)]}))
        return 2
    print(json.dumps({"name": st.name, "ready": st.ready, "problems": st.problems, "weights": st.weights}))
    return 0 if st.ready else 1


if __name__ == "__main__":
    raise SystemExit(main())
