"""The warp refiner: novel views coloured by real mapping photos through the render's depth
(image-based rendering; bpy-free, numpy + OpenCV, no weights, CPU).

For a novel pixel ``(x, y)`` (array indices) with rendered depth ``d`` the camera point is
``Xc = ((x + 0.5 - cx) / fx * d, (y + 0.5 - cy) / fy * d, d)`` (COLMAP pixel centres at +0.5) and
the world point ``X = R^T (Xc - t)``. ``X`` projects into each reference view ``k`` at
``u_k = fx_k * x_k / z_k + cx_k`` (same for ``v_k``) with ``(x_k, y_k, z_k) = R_k X + t_k``. The
reference *sees* ``X`` when

* ``z_k > min_depth`` (in front of it),
* ``0 <= u_k < W_k`` and ``0 <= v_k < H_k`` (inside its photo), and
* its own depth at ``(u_k, v_k)`` (nearest sample ``D_k = depth_k[floor(v_k), floor(u_k)]``)
  agrees: ``|D_k - z_k| <= depth_tolerance * z_k`` (visibility / occlusion test). A reference
  depth of NaN or <= 0 there (nothing hit) rejects the reference. A reference without a depth map
  (``depth is None``) is accepted on projection alone: no occlusion test is possible.

Accepted references are sampled bilinearly (``cv2.remap`` with maps in pixel-index convention,
i.e. COLMAP minus 0.5; the half-pixel border replicates the edge pixel) and blended by
Unstructured-Lumigraph-style angular closeness: ``w_k = 1 / (1 + angle_k / 1 deg)`` where
``angle_k`` is the angle at ``X`` between the ray to the novel camera's centre and the ray to
reference ``k``'s centre (0 deg: the reference looks at ``X`` from the novel camera's direction,
weight 1; 9 deg: weight 0.1). ``blend="angle"`` averages the accepted samples with these weights;
``blend="best"`` takes the accepted reference with the largest weight. Pixels that no reference
accepts (and pixels without a valid depth or with alpha 0) keep the render.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from typing import Sequence

import numpy as np

from ..core.camera import PinholeCamera, resize_nearest
from ..core.config import REFINER_OPTIONS, check_setting
from ..core.errors import ConfigError, InputError, StageError
from .refiner_base import ReferenceView, RefineRequest, RefineResult, Refiner, check_image, pose_scores

OPTION_KEY = "render.refiner_options"
# defaults, types and ranges of the options: the config schema's (pipeline.core.config.REFINER_OPTIONS)
OPTIONS = REFINER_OPTIONS["warp"]
BLEND_MODES = OPTIONS["blend"].choices
DEPTH_KINDS = OPTIONS["depth"].choices


# ---------------------------------------------------------------- settings


@dataclass(frozen=True)
class WarpSettings:
    """Options of the warp refiner (``render.refiner_options`` when ``render.refiner = "warp"``).

    ``k``: how many nearest mapping views are warped from; ``depth_tolerance``: the visibility
    test's relative depth tolerance; ``blend``: ``"angle"`` (angular-closeness weighted average of
    the accepted references) or ``"best"`` (the single best accepted reference); ``min_depth``:
    depths (novel and reference camera z, metres) at or below it count as no depth / behind the
    camera; ``depth``: which render depth to warp with, ``"median"`` (keeps edges) or ``"mean"``
    (the alpha-weighted expected depth). Defaults and ranges: the schema's.
    """

    k: int = OPTIONS["k"].default
    depth_tolerance: float = OPTIONS["depth_tolerance"].default
    blend: str = OPTIONS["blend"].default
    min_depth: float = OPTIONS["min_depth"].default
    depth: str = OPTIONS["depth"].default

    def __post_init__(self):
        for f in fields(self):  # checked and normalised by the schema (ConfigError naming the option)
            object.__setattr__(self, f.name, check_setting(f"{OPTION_KEY}.{f.name}", OPTIONS[f.name],
                                                           getattr(self, f.name)))

    @classmethod
    def from_options(cls, **options) -> "WarpSettings":
        """Settings from keyword options; an unknown option is a ConfigError naming it."""
        known = [f.name for f in fields(cls)]
        unknown = sorted(set(options) - set(known))
        if unknown:
            raise ConfigError(f"{OPTION_KEY}.{unknown[0]}",
                              f"unknown option of the warp refiner (known: {', '.join(known)})")
        return cls(**options)

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)


# ---------------------------------------------------------------- reference selection


def select_references(view, mapping_views: Sequence, k: int, angle_weight: float = 1.0) -> list[int]:
    """Indices (into ``mapping_views``) of the ``k`` nearest mapping views to ``view``, nearest
    first, by :func:`pose_scores` (ties keep the mapping order); fewer when there are fewer views.
    For ``k = 1`` this is :func:`pipeline.views.refine.nearest_reference_view`."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise InputError("reference count", f"expected k >= 1, got {k!r}")
    scores = pose_scores(view, mapping_views, angle_weight)
    return [int(i) for i in np.argsort(scores, kind="stable")[:int(k)]]


# ---------------------------------------------------------------- the warp


def _check_map(a, shape: tuple[int, int], what: str, name: str) -> np.ndarray:
    arr = np.asarray(a)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    if arr.shape != shape:
        raise InputError(name or "view", f"{what} has shape {arr.shape}, the camera is "
                                         f"{shape[1]} x {shape[0]} (expected {shape})")
    return arr.astype(np.float32, copy=False)


def _pose(R, t, what: str) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if R.shape != (3, 3) or t.shape != (3,) or not (np.isfinite(R).all() and np.isfinite(t).all()):
        raise InputError(what, f"expected a finite 3x3 R and 3-vector t, got shapes {R.shape} and {t.shape}")
    return R, t


def _reference_arrays(ref: ReferenceView) -> tuple[np.ndarray, PinholeCamera, np.ndarray | None]:
    """The reference's photo, its camera at the photo's size (pixel edges kept, when the camera
    was given for another size) and its depth at the photo's size (nearest), or None."""
    what = f"reference {ref.name or ref.index}"
    image = check_image(ref.image, what)
    h, w = image.shape[:2]
    cam = ref.camera
    if (int(cam.width), int(cam.height)) != (w, h):
        cam = cam.scaled(w, h)
    depth = None
    if ref.depth is not None:
        d = np.asarray(ref.depth)
        if d.ndim == 3 and d.shape[2] == 1:
            d = d[..., 0]
        if d.ndim != 2 or d.size == 0:
            raise InputError(what, f"depth must be an H x W map, got shape {d.shape}")
        depth = resize_nearest(d.astype(np.float32, copy=False), w, h)
    return image, cam, depth


def warp_view(image, depth, camera: PinholeCamera, R, t, references: Sequence[ReferenceView],
              settings: WarpSettings = WarpSettings(), alpha=None, name: str = ""
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Warp the reference photos into a novel view through its depth (see the module docstring).

    ``image``: the render (H x W x 3, 0..1; clipped), ``depth``: its camera-z depth (H x W; NaN,
    inf or <= ``min_depth``: no depth), ``camera``/``R``/``t``: the novel view (COLMAP), ``alpha``:
    optional H x W coverage (pixels with alpha <= 0 keep the render). References may have any
    size: each is projected with its own camera (scaled to its photo when given for another size)
    and its depth is resampled nearest to its photo.

    Returns ``(refined, weight, source)``: ``refined`` H x W x 3 float32 0..1 (the render where no
    reference is accepted); ``weight`` H x W float32, 0 where the render was kept, else the sum of
    the accepted references' ``w_k = 1 / (1 + angle_k / 1 deg)`` (in both blend modes: a confidence
    that grows with the number and closeness of agreeing references); ``source`` H x W int32, the
    ``index`` of the accepted reference with the largest ``w_k`` (the one used with
    ``blend="best"``), -1 where the render was kept. Shapes that disagree with the camera raise
    InputError naming the view (``name``).
    """
    H, W = int(camera.height), int(camera.width)
    what = name or "novel view"
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[:2] != (H, W) or img.shape[2] != 3:
        raise InputError(what, f"render image has shape {img.shape}, the camera is {W} x {H} "
                               f"(expected {(H, W, 3)})")
    img = check_image(img, f"{what} render")
    d = _check_map(depth, (H, W), "depth", what)
    R, t = _pose(R, t, f"{what} pose")
    min_depth = float(settings.min_depth)

    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d > min_depth)
        if alpha is not None:
            a = _check_map(alpha, (H, W), "alpha", what)
            valid &= np.nan_to_num(a, nan=0.0) > 0
    refined = img.copy()
    weight = np.zeros((H, W), np.float32)
    source = np.full((H, W), -1, np.int32)
    idx = np.flatnonzero(valid)
    if idx.size == 0 or not references:
        return refined, weight, source

    # World points of the valid pixels, structure of arrays in float32 (exact enough for scenes of
    # tens of metres: 1e-7 relative; the geometry keeps float64 only in the 3x3 pose algebra).
    # Everything below works on all valid pixels at once, with masks instead of compaction.
    full = idx.size == H * W
    ys, xs = np.divmod(idx, W)
    z = d.reshape(-1)[idx] if not full else d.reshape(-1)
    xc = (xs.astype(np.float32) + np.float32(0.5 - camera.cx)) * np.float32(1.0 / camera.fx) * z
    yc = (ys.astype(np.float32) + np.float32(0.5 - camera.cy)) * np.float32(1.0 / camera.fy) * z
    del xs, ys
    # X = R^T (Xc - t)
    Rt = R.T.astype(np.float32)
    c0 = (-R.T @ t).astype(np.float32)  # novel camera centre
    X = [Rt[i, 0] * xc + Rt[i, 1] * yc + Rt[i, 2] * z + c0[i] for i in range(3)]
    del xc, yc
    to_novel = [c0[i] - X[i] for i in range(3)]
    inv = 1.0 / np.sqrt(to_novel[0] ** 2 + to_novel[1] ** 2 + to_novel[2] ** 2)
    to_novel = [v * inv for v in to_novel]

    n = idx.size
    acc = np.zeros((n, 3), np.float32)
    wsum = np.zeros(n, np.float32)
    best_w = np.zeros(n, np.float32)
    best_src = np.full(n, -1, np.int32)
    best_col = np.zeros((n, 3), np.float32) if settings.blend == "best" else None
    map_x = np.full(H * W, -1.0, np.float32)
    map_y = np.full(H * W, -1.0, np.float32)
    tol = np.float32(settings.depth_tolerance)
    zmin = np.float32(min_depth)
    import cv2

    for ref in references:
        photo, cam_k, depth_k = _reference_arrays(ref)
        R_k, t_k = _pose(ref.R, ref.t, f"reference {ref.name or ref.index} pose")
        hk, wk = photo.shape[:2]
        Rk = R_k.astype(np.float32)
        tk = t_k.astype(np.float32)
        xk, yk, zk = (Rk[i, 0] * X[0] + Rk[i, 1] * X[1] + Rk[i, 2] * X[2] + tk[i] for i in range(3))
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            iz = np.float32(1.0) / zk
            uk = np.float32(cam_k.fx) * xk * iz + np.float32(cam_k.cx)
            vk = np.float32(cam_k.fy) * yk * iz + np.float32(cam_k.cy)
            ok = (zk > zmin) & (uk >= 0) & (uk < wk) & (vk >= 0) & (vk < hk)
        del xk, yk, iz
        if not ok.any():
            continue
        uk = np.where(ok, uk, np.float32(0.5))
        vk = np.where(ok, vk, np.float32(0.5))
        if depth_k is not None:
            ix = np.minimum(uk.astype(np.int32), wk - 1)
            iy = np.minimum(vk.astype(np.int32), hk - 1)
            D = depth_k.reshape(-1).take(iy * wk + ix)
            del ix, iy
            with np.errstate(invalid="ignore"):
                ok &= (D > 0) & (np.abs(D - zk) <= tol * zk)  # NaN D compares False
            del D
            if not ok.any():
                continue
        # angular closeness at X between the rays to the novel and the reference centres
        ck = (-R_k.T @ t_k).astype(np.float32)
        r = [ck[i] - X[i] for i in range(3)]
        with np.errstate(divide="ignore", invalid="ignore"):
            cos = (r[0] * to_novel[0] + r[1] * to_novel[1] + r[2] * to_novel[2]) / np.sqrt(r[0] ** 2 + r[1] ** 2 + r[2] ** 2)
            del r
            angle_deg = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
            w_k = np.where(ok, np.float32(1.0) / (np.float32(1.0) + angle_deg), np.float32(0.0)).astype(np.float32)
        del cos, angle_deg
        # bilinear sample of the photo (pixel-index maps = COLMAP - 0.5); rejected pixels sample
        # its top-left pixel and get weight 0
        if full:
            mx, my = (uk - 0.5).reshape(H, W), (vk - 0.5).reshape(H, W)
        else:
            map_x[idx] = uk - 0.5
            map_y[idx] = vk - 0.5
            mx, my = map_x.reshape(H, W), map_y.reshape(H, W)
        sampled = cv2.remap(photo, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        col = sampled.reshape(-1, 3) if full else sampled.reshape(-1, 3)[idx]
        del sampled, uk, vk

        acc += w_k[:, None] * col
        wsum += w_k
        better = w_k > best_w
        np.copyto(best_w, w_k, where=better)
        best_src[better] = int(ref.index)
        if best_col is not None:
            np.copyto(best_col, col, where=better[:, None])

    hit = wsum > 0
    if settings.blend == "best":
        colours = best_col
    else:
        with np.errstate(invalid="ignore", divide="ignore"):
            colours = acc / wsum[:, None]
    flat = refined.reshape(-1, 3)
    if full:
        np.copyto(flat, np.clip(colours, 0.0, 1.0), where=hit[:, None])
        weight.reshape(-1)[:] = wsum
        source.reshape(-1)[:] = best_src
    else:
        pix = idx[hit]
        flat[pix] = np.clip(colours[hit], 0.0, 1.0)
        weight.reshape(-1)[pix] = wsum[hit]
        source.reshape(-1)[pix] = best_src[hit]
    return refined, weight, source


# ---------------------------------------------------------------- the refiner


class WarpRefiner(Refiner):
    """``warp``: colours from the ``k`` nearest mapping photos warped through the render's depth
    (:func:`warp_view`), the render where no photo sees the point. Options: the fields of
    :class:`WarpSettings`. Needs the view's geometry, so only :meth:`refine_view` works.

    Extra outputs: layers ``WarpWeight`` (0 where the render was kept, else the accepted
    references' summed weight) and ``WarpSource`` (the dominant reference's mapping index, -1 where
    kept; float32), attributes ``poiWarpReferences`` (JSON list of the references' names in the
    order given) and ``poiWarpSettings`` (JSON of the settings).
    """

    name = "warp"
    licence = None
    uses_references = True
    needs_geometry = True
    reference_count = WarpSettings.k

    def __init__(self, **options):
        self.settings = WarpSettings.from_options(**options)
        self.reference_count = int(self.settings.k)

    def refine_view(self, request: RefineRequest) -> RefineResult:
        s = self.settings
        first, second = ((request.median_depth, request.depth) if s.depth == "median"
                         else (request.depth, request.median_depth))
        depth = first if first is not None else second
        if depth is None:
            raise StageError(f"{request.name or 'novel view'}: the warp refiner needs the render's depth "
                             f"(median or mean); the request has neither")
        refs = list(request.references)[:s.k]
        image, weight, source = warp_view(request.image, depth, request.camera, request.R, request.t, refs, s,
                                          alpha=request.alpha, name=request.name)
        return RefineResult(
            image,
            layers={"WarpWeight": weight, "WarpSource": source.astype(np.float32)},
            attributes={"poiWarpReferences": json.dumps([r.name for r in refs]),
                        "poiWarpSettings": s.to_json()},
        )

    def _refine_batch(self, images, references):
        raise StageError("the warp refiner needs the view's geometry (depth, camera, pose and reference "
                         "views with depth): call refine_view with a RefineRequest, not refine(images)")
