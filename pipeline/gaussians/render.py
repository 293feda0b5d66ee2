"""Differentiable rendering of a :class:`~pipeline.gaussians.model.GaussianModel` at a COLMAP pinhole camera.

``render(model, camera, R, t)`` is the one entry point (training, the render stage, previews): it
returns torch tensors differentiable with respect to every Gaussian parameter, and ``meta``, the
per-Gaussian screen-space data the densification strategy reads
(:class:`pipeline.gaussians.strategy.DefaultStrategy`), from one of three backends:

* ``"cpu"``: the project's fused numba kernels (:mod:`pipeline.gaussians.render_cpu`): projection,
  SH and tile rasterization, forward and backward;
* ``"torch"``: projection and SH in plain torch autograd, the same numba rasterizer
  (:mod:`pipeline.gaussians.render_torch`); the same image to float rounding, slower; CPU
  training uses it, tests use it as the reference;
* ``"gsplat"``: ``gsplat.rasterization`` on CUDA (:mod:`pipeline.gaussians.render_gsplat`).

``"auto"`` picks gsplat when ``torch.cuda.is_available()`` and gsplat imports, else cpu.
:data:`BACKENDS` are the config's choices (``gaussians.backend``, ``render.backend``).

Conventions: pose ``x_cam = R x_world + t`` (OpenCV axes); pixel (i, j) has its centre at
``(j + 0.5, i + 0.5)``, so a point projecting to ``u = fx x/z + cx`` covers column ``floor(u)``.

Standard 3DGS maths: covariance ``R_q S S^T R_q^T``; EWA projection with the perspective Jacobian
(its x/z, y/z clamped to 30 % beyond the image as gsplat does); 0.3 px^2 added to the 2D
covariance (low-pass); SH degree 0..3 evaluated towards the camera centre, +0.5, clamped at 0;
``alpha = min(0.99, opacity * exp(-power))``, alpha < 1/255 skipped, front-to-back compositing
stopping before transmittance falls below 1e-4.

Depth outputs (metric camera z, not normalised to [0, 1]):

* ``depth`` = ``sum_i w_i z_i / alpha`` where ``alpha = sum_i w_i > 1e-6`` (the expected z of the
  surface the ray hits, independent of background), 0 where ``alpha <= 1e-6``;
  ``w_i = alpha_i T_i`` the compositing weights.
* ``median_depth`` (optional, no gradient) = z of the Gaussian at which the transmittance first
  falls to 0.5 or below; 0 where it never does.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from ..core.camera import PinholeCamera
from .depth import DEPTH_ALPHA_MIN, normalise_depth  # noqa: F401 (re-exported)
from .model import GaussianModel

BACKENDS = ("auto", "cpu", "gsplat")  # the config's choices
RENDER_BACKENDS = BACKENDS + ("torch",)  # what render() accepts


def gsplat_available() -> bool:
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except Exception:
        return False
    return True


def choose_backend(backend: str = "auto") -> str:
    if backend not in RENDER_BACKENDS:
        raise ValueError(f"backend must be one of {RENDER_BACKENDS}, not {backend!r}")
    if backend == "auto":
        return "gsplat" if gsplat_available() else "cpu"
    return backend


def _as_background(background, dtype, device) -> torch.Tensor:
    bg = torch.as_tensor(background, dtype=dtype, device=device).reshape(-1)
    if bg.numel() == 1:
        bg = bg.expand(3)
    if bg.numel() != 3:
        raise ValueError("background must be one value or three (r, g, b)")
    return bg


def render(model: GaussianModel, camera: PinholeCamera, R, t, *, backend: str = "auto", background=(0.0, 0.0, 0.0),
           near: float = 0.01, sh_degree: int | None = None, return_median_depth: bool = False) -> dict:
    """Render ``model`` seen by ``camera`` at world-to-camera pose ``(R, t)``.

    Returns ``rgb`` (H,W,3) with ``background`` composited behind, ``alpha`` (H,W), ``depth``
    (H,W) expected metric camera z (see module doc), ``backend`` (the one used), with
    ``return_median_depth`` also ``median_depth`` (H,W); tensors on the model's device and dtype.
    ``meta`` (every backend): ``means2d`` the projected centres (px; after ``retain_grad`` where it
    is not a leaf, and ``backward``, its ``.grad`` is dL/d(means2d), the densification statistic),
    ``radii`` (M,) screen radii in px (0: not visible), ``gaussian_ids`` (M,) the model index of
    each row (None: one row per Gaussian, in order), ``width``, ``height``.
    """
    name = choose_backend(backend)
    bg = _as_background(background, model.means.dtype, model.means.device)
    if name == "gsplat":
        from .render_gsplat import render_gsplat

        out = render_gsplat(model, camera, R, t, background=bg, near=near, sh_degree=sh_degree)
        if return_median_depth:  # gsplat has no median depth: the CPU kernel's, without gradient
            from .render_cpu import render_fused

            with torch.no_grad():
                out["median_depth"] = render_fused(model.detach().to("cpu"), camera, R, t, bg.cpu(), near=near,
                                                   sh_degree=sh_degree, want_median=True)["median_depth"].to(model.device)
    elif name == "torch":
        from .render_torch import render_torch

        out = render_torch(model, camera, R, t, bg, near=near, sh_degree=sh_degree, want_median=return_median_depth)
    else:
        from .render_cpu import render_fused

        out = render_fused(model, camera, R, t, bg, near=near, sh_degree=sh_degree, want_median=return_median_depth)
    out["backend"] = name
    return out


# ---------------------------------------------------------------- job entry point (preview renders)

def render_ply_to_file(ply_path, camera: PinholeCamera, R, t, out_path, *, backend: str = "auto",
                       background=(0.0, 0.0, 0.0), sh_degree: int | None = None) -> Path:
    """Render a ``.ply`` and write an 8-bit RGBA PNG (straight alpha) atomically; returns the path."""
    from ..core.atomic import save_image_atomic
    from .model import read_ply

    model = read_ply(ply_path)
    if backend != "cpu" and choose_backend(backend) == "gsplat":
        model = model.to("cuda")
    with torch.no_grad():
        out = render(model, camera, R, t, backend=backend, background=background, sh_degree=sh_degree)
    rgba = torch.cat([out["rgb"], out["alpha"][..., None]], dim=-1).clamp(0, 1).cpu().numpy()
    return save_image_atomic(out_path, np.round(rgba * 255).astype(np.uint8), format="PNG")


def _pose_from_json(path) -> tuple[PinholeCamera, np.ndarray, np.ndarray]:
    """``{"camera": {"width", "height", "fx", "fy", "cx", "cy"}, "R": 3x3, "t": 3}`` from a JSON file."""
    import json

    from ..core.errors import InputError

    try:
        d = json.loads(Path(path).read_text())
        c = d["camera"]
        cam = PinholeCamera(int(c["width"]), int(c["height"]), float(c["fx"]), float(c["fy"]), float(c["cx"]),
                            float(c["cy"]))
        R = np.asarray(d["R"], dtype=np.float64).reshape(3, 3)
        t = np.asarray(d["t"], dtype=np.float64).reshape(3)
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(path, f"not a pose file (camera, R, t): {exc}") from None
    if not (np.isfinite(R).all() and np.isfinite(t).all()):
        raise InputError(path, "non-finite pose values")
    return cam, R, t


def _numbers_as_values(argv: list[str]) -> list[str]:
    """argparse takes ``-4.4e-08`` for an option (its negative-number test misses exponents): a
    leading space makes every such number a value, which ``float`` still reads."""
    out = []
    for a in argv:
        try:
            float(a)
            out.append(" " + a if a.startswith("-") else a)
        except ValueError:
            out.append(a)
    return out


def main(argv=None) -> int:
    """``python -m pipeline.gaussians.render --ply M.ply --pose-json pose.json --out P.npy``

    or the pose as numbers: ``--camera W H fx fy cx cy --R r11..r33 --t t1 t2 t3``. ``--out``
    ending in ``.npy``: float32 RGBA (H, W, 4), straight alpha, top row first (what Blender's
    preview loads with numpy); else an 8-bit RGBA PNG.
    """
    from ..core.atomic import atomic_path
    from ..core.errors import PoIError

    ap = argparse.ArgumentParser(description="Render a Gaussian .ply at one pinhole camera into a .npy or PNG.")
    ap.add_argument("--ply", required=True)
    ap.add_argument("--pose-json", help="camera + R + t in one JSON file (instead of --camera/--R/--t)")
    ap.add_argument("--camera", nargs=6, type=float, metavar=("W", "H", "FX", "FY", "CX", "CY"))
    ap.add_argument("--R", nargs=9, type=float, help="world-to-camera rotation, row-major")
    ap.add_argument("--t", nargs=3, type=float)
    ap.add_argument("--out", required=True, help="output: .npy (float32 RGBA) or an image file (8-bit RGBA)")
    ap.add_argument("--backend", default="auto", choices=BACKENDS)
    ap.add_argument("--background", nargs=3, type=float, default=(0.0, 0.0, 0.0))
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    a = ap.parse_args(_numbers_as_values(list(sys.argv[1:] if argv is None else argv)))
    if a.pose_json is None and (a.camera is None or a.R is None or a.t is None):
        ap.error("give --pose-json, or all of --camera, --R and --t")
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    try:
        if a.pose_json is not None:
            cam, R, t = _pose_from_json(a.pose_json)
        else:
            W, H, fx, fy, cx, cy = a.camera
            cam, R, t = PinholeCamera(int(W), int(H), fx, fy, cx, cy), np.reshape(a.R, (3, 3)), np.asarray(a.t)
        if str(a.out).endswith(".npy"):
            from .model import read_ply

            model = read_ply(a.ply)
            if a.backend != "cpu" and choose_backend(a.backend) == "gsplat":
                model = model.to("cuda")
            with torch.no_grad():
                out = render(model, cam, R, t, backend=a.backend, background=a.background)
            rgba = torch.cat([out["rgb"].clamp(0, 1), out["alpha"][..., None]], dim=-1).cpu().numpy()
            with atomic_path(a.out, suffix=".npy") as tmp:
                np.save(tmp, np.ascontiguousarray(rgba, dtype=np.float32))
            path = Path(a.out)
        else:
            path = render_ply_to_file(a.ply, cam, R, t, a.out, backend=a.backend, background=a.background)
    except PoIError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
