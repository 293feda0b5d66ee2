"""Training buffer of frozen features for scene coordinate regression (bpy-free, torch).

Each entry: a feature vector, its target pixel (centre of its 8x8 cell, COLMAP convention), the
buffer frame it came from (one augmented copy of a mapping image, or one novel view) and whether
it is novel. Frames keep their (augmented) intrinsics and world-to-camera pose.

* Mapping images: ACE's augmentation per pass (scale ``U[1/s, s]``, in-plane rotation
  ``U[-r, r]`` about the principal point with the pose rotated to match, brightness/contrast
  jitter), then ``samples_per_image`` cells drawn uniformly with replacement among valid cells.
* Mapping images with a registered depth map (``depths``, the demo room's exact depth): each
  entry also keeps its depth's world point (``target``; NaN where the cell's centre has no
  depth or sits on a depth step), for the optional 3D term of the loss (``scr.depth_weight``).
* Novel views (:class:`ViewImage` with ``view.kind == "novel"``): not augmented, so every entry
  maps back to ``(view, cell)``; cells whose mean accumulated opacity is below
  ``alpha_threshold`` are invalid from the start; each valid cell enters with Bernoulli
  probability ``novel_keep_probability`` (0.5), at most once.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from ..core.camera import PinholeCamera
from ..core.capture import View
from .encoder import STRIDE, encode, resize_for_encoder
from ..core.errors import InputError
from ..core.config import schema_default


def _d(name: str):
    return schema_default(f"scr.buffer.{name}")


@dataclass
class ViewImage:
    """A view with its pixels in memory: ``rgb (H, W, 3)`` uint8 or float in [0, 1], and an
    optional ``valid (H, W)`` array (bool, or accumulated opacity in [0, 1])."""

    view: View
    rgb: np.ndarray
    valid: np.ndarray | None = None


@dataclass
class BufferConfig:
    """The ``scr.buffer`` table; defaults from :data:`pipeline.core.config.SCHEMA` (docs/config.md)."""

    image_height: int = _d("image_height")
    samples_per_image: int = _d("samples_per_image")
    # Augmented copies of each mapping image. 0 = auto: enough passes for ~target_entries mapping
    # entries, between 1 and max_passes (ACE fills its buffer by looping over the images; a small
    # capture seen at one random scale per image does not localise un-augmented queries).
    passes: int = _d("passes")
    target_entries: int = _d("target_entries")
    max_passes: int = _d("max_passes")
    aug_scale: float = _d("aug_scale")
    aug_rotation_deg: float = _d("aug_rotation_deg")
    aug_brightness: float = _d("aug_brightness")
    aug_contrast: float = _d("aug_contrast")
    novel_keep_probability: float = _d("novel_keep_probability")
    alpha_threshold: float = _d("alpha_threshold")
    autocast: bool | None = _d("autocast")  # None: by the hardware (precision.py)


@dataclass
class FeatureBuffer:
    features: torch.Tensor          # (N, C) float16
    pixels: torch.Tensor            # (N, 2) float32 target pixel in the frame's image
    frame: torch.Tensor             # (N,) int64 index into frame_*
    is_novel: torch.Tensor          # (N,) bool
    cell: torch.Tensor              # (N, 2) int32 (row, col) in the frame's feature grid
    frame_K: torch.Tensor           # (F, 3, 3) float32
    frame_R: torch.Tensor           # (F, 3, 3) float32
    frame_t: torch.Tensor           # (F, 3) float32
    frame_view: torch.Tensor        # (F,) int64: index of the source view (mapping first, then novel)
    frame_novel: torch.Tensor       # (F,) bool
    view_names: list = field(default_factory=list)
    novel_grids: dict = field(default_factory=dict)  # novel view index -> (h, w) of its feature grid
    mean: tuple = (0.0, 0.0, 0.0)
    target: torch.Tensor | None = None  # (N, 3) float32 world point of the entry's depth, NaN: none

    def __len__(self) -> int:
        return int(self.features.shape[0])

    def state(self) -> dict:
        return dict(self.__dict__)

    @classmethod
    def from_state(cls, state: dict) -> "FeatureBuffer":
        return cls(**state)

    def mapping_first(self) -> bool:
        """Whether every mapping entry and frame comes before the novel ones (as :func:`build_buffer`
        lays them out)."""
        n, f = int((~self.is_novel).sum()), int((~self.frame_novel).sum())
        return not (bool(self.is_novel[:n].any()) or bool(self.frame_novel[:f].any()))

    def mapping_part(self, n_views: int) -> "FeatureBuffer":
        """The buffer :func:`build_buffer` makes of the first ``n_views`` (the mapping views) alone:
        their entries and frames come first and draw on the generator first, so they are that
        buffer's, without the novel ones."""
        if not self.mapping_first() or len(self.view_names) < n_views:
            raise InputError("feature buffer", "its mapping entries do not come first")
        n, f = int((~self.is_novel).sum()), int((~self.frame_novel).sum())
        return FeatureBuffer(self.features[:n].clone(), self.pixels[:n].clone(), self.frame[:n].clone(),
                             self.is_novel[:n].clone(), self.cell[:n].clone(), self.frame_K[:f].clone(),
                             self.frame_R[:f].clone(), self.frame_t[:f].clone(), self.frame_view[:f].clone(),
                             self.frame_novel[:f].clone(), list(self.view_names[:n_views]), {}, self.mean,
                             None if self.target is None else self.target[:n].clone())


def mean_camera_centre(views) -> np.ndarray:
    if not views:
        raise InputError("mapping views", "no mapping views given")
    return np.mean([v.centre for v in views], axis=0)


def augment(gray: np.ndarray, camera: PinholeCamera, R: np.ndarray, t: np.ndarray, height: int,
            scale: float = 1.0, angle_deg: float = 0.0, valid: np.ndarray | None = None):
    """Resize to ``height * scale`` rows (multiple of 8) and rotate in-plane by ``angle_deg`` about
    the principal point. Returns ``(gray, valid, camera, R, t)`` of the augmented image: a world
    point projects in the augmented image where its content moved to (exact for fx = fy)."""
    import cv2

    h = max(STRIDE, int(round(height * scale / STRIDE)) * STRIDE)
    w = max(STRIDE, int(round(camera.width * h / camera.height / STRIDE)) * STRIDE)
    cam = camera.scaled(w, h)
    out = cv2.resize(gray, (w, h), interpolation=cv2.INTER_AREA if h < gray.shape[0] else cv2.INTER_LINEAR)
    mask = np.ones((h, w), np.float32) if valid is None else cv2.resize(
        np.asarray(valid, np.float32), (w, h), interpolation=cv2.INTER_NEAREST)
    R2, t2 = np.asarray(R, np.float64), np.asarray(t, np.float64)
    if angle_deg:
        a = math.radians(angle_deg)
        c, s = math.cos(a), math.sin(a)
        px, py = cam.cx - 0.5, cam.cy - 0.5  # OpenCV pixel centres on integers
        M = np.array([[c, -s, px - c * px + s * py], [s, c, py - s * px - c * py]])
        out = cv2.warpAffine(out, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        mask = cv2.warpAffine(mask, M, (w, h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        R2, t2 = Rz @ R2, Rz @ t2
    return out, mask, cam, R2, t2


def cell_validity(mask: np.ndarray, threshold: float) -> np.ndarray:
    """``(H/8, W/8)`` bool: the mean of ``mask`` over each cell is at least ``threshold``."""
    H, W = mask.shape
    m = np.asarray(mask, np.float32).reshape(H // STRIDE, STRIDE, W // STRIDE, STRIDE).mean(axis=(1, 3))
    return m >= threshold


def _pixels_of(item, image_root):
    if isinstance(item, ViewImage):
        return item.view, item.rgb, item.valid
    from pathlib import Path

    from ..io.datasets import load_rgb

    if item.image_path is None:
        raise InputError(item.name, "view has no image file and no pixels")
    p = Path(item.image_path)
    if not p.is_absolute() and image_root:
        p = Path(image_root) / p
    return item, load_rgb(p, item.camera, item.camera_id), None


def resolved_passes(cfg: BufferConfig, n_mapping: int) -> int:
    """The number of augmented passes over ``n_mapping`` images (``cfg.passes``, or auto when 0)."""
    if cfg.passes > 0:
        return int(cfg.passes)
    if cfg.aug_scale <= 1.0 and not cfg.aug_rotation_deg:
        return 1  # without geometric augmentation more passes would only repeat the same cells
    per_pass = max(1, n_mapping * cfg.samples_per_image)
    return int(min(cfg.max_passes, max(1, math.ceil(cfg.target_entries / per_pass))))


# A cell's depth point is kept when its four central depths agree within this ratio (not on a step)
DEPTH_STEP_RATIO = 1.02


def cell_depth_points(depth: np.ndarray, rows, cols, camera: PinholeCamera, R, t) -> np.ndarray:
    """World points ``(n, 3)`` at the centres of cells ``(rows, cols)`` (the entries' target pixels)
    from ``depth`` (camera z of the image the cells are in): the mean of the four central depth
    pixels, NaN where one is missing (0, NaN, inf) or they span a depth step."""
    c = [depth[rows * STRIDE + dy, cols * STRIDE + dx] for dy in (STRIDE // 2 - 1, STRIDE // 2)
         for dx in (STRIDE // 2 - 1, STRIDE // 2)]
    z4 = np.stack(c, 1).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        ok = np.all(np.isfinite(z4) & (z4 > 0), axis=1) & (z4.max(1) <= DEPTH_STEP_RATIO * z4.min(1))
    z = np.where(ok, z4.mean(1), np.nan)
    u, v = cols * STRIDE + STRIDE / 2.0, rows * STRIDE + STRIDE / 2.0
    Xc = np.stack([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z], 1)
    return ((Xc - np.asarray(t, np.float64)) @ np.asarray(R, np.float64)).astype(np.float32)


def build_buffer(encoder, mapping, novel=(), config: BufferConfig | None = None, seed: int = 0,
                 image_root=None, device: str = "cpu", progress=None, depths: dict | None = None) -> FeatureBuffer:
    """Encode mapping images (View with a file, or ViewImage) and novel views (ViewImage) into a buffer.

    ``depths``: registered depth maps (camera z, the image's size) by mapping view name; their
    entries get a ``target`` point (augmented like the image). ``progress(done, total)`` is called
    after each image.
    """
    import cv2

    cfg = config or BufferConfig()
    mapping, novel = list(mapping), list(novel)
    if not mapping:
        raise InputError("mapping views", "no mapping views given")
    rng = np.random.default_rng(seed)
    mean = mean_camera_centre([m.view if isinstance(m, ViewImage) else m for m in mapping])
    depths = dict(depths or {})
    feats, pix, frame, novel_flag, cells, targets = [], [], [], [], [], []
    fK, fR, ft, fview, fnovel, names, grids = [], [], [], [], [], [], {}
    passes = resolved_passes(cfg, len(mapping))
    total = len(mapping) * passes + len(novel)
    done = 0

    def add_frame(cam, R, t, view_index, is_novel):
        fK.append(cam.K), fR.append(R), ft.append(t), fview.append(view_index), fnovel.append(is_novel)
        return len(fK) - 1

    for p in range(passes):
        for vi, item in enumerate(mapping):
            view, rgb, valid = _pixels_of(item, image_root)
            if p == 0:
                names.append(view.name)
            gray, cam = resize_for_encoder(rgb, view.camera, view.camera.height, source=view.name)
            if valid is not None:
                valid = np.asarray(valid, np.float32)
                if valid.shape != gray.shape:
                    raise InputError(view.name, f"validity mask {valid.shape} differs from image {gray.shape}")
            scale = math.exp(rng.uniform(-math.log(cfg.aug_scale), math.log(cfg.aug_scale))) if cfg.aug_scale > 1 else 1.0
            angle = rng.uniform(-cfg.aug_rotation_deg, cfg.aug_rotation_deg) if cfg.aug_rotation_deg else 0.0
            g, mask, acam, aR, at = augment(gray, cam, view.R, view.t, cfg.image_height, scale, angle, valid)
            adepth = None
            if view.name in depths:
                d = np.asarray(depths[view.name], np.float32)
                if d.ndim != 2:
                    raise InputError(view.name, f"depth map of shape {d.shape}: expected (H, W)")
                d = cv2.resize(np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0), (gray.shape[1], gray.shape[0]),
                               interpolation=cv2.INTER_NEAREST)
                adepth = augment(gray, cam, view.R, view.t, cfg.image_height, scale, angle, d)[1]  # nearest, 0 outside
            b = rng.uniform(1 - cfg.aug_brightness, 1 + cfg.aug_brightness)
            c = rng.uniform(1 - cfg.aug_contrast, 1 + cfg.aug_contrast)
            g = g * b
            g = np.clip((g - g.mean()) * c + g.mean(), 0.0, 1.0).astype(np.float32)
            f = encode(encoder, g, device, cfg.autocast, source=view.name)
            ok = cell_validity(mask, 1.0)
            rows, cols = np.nonzero(ok)
            if len(rows) == 0:
                continue
            pick = rng.integers(0, len(rows), cfg.samples_per_image)
            r, cl = rows[pick], cols[pick]
            fi = add_frame(acam, aR, at, vi, False)
            targets.append(cell_depth_points(adepth, r, cl, acam, aR, at) if adepth is not None
                           else np.full((len(r), 3), np.nan, np.float32))
            feats.append(f[:, r, cl].T.half().cpu())
            pix.append(np.stack([cl * STRIDE + STRIDE / 2.0, r * STRIDE + STRIDE / 2.0], 1))
            frame.append(np.full(len(r), fi)), novel_flag.append(np.zeros(len(r), bool))
            cells.append(np.stack([r, cl], 1))
            done += 1
            if progress:
                progress(done, total)

    for ni, item in enumerate(novel):
        if not isinstance(item, ViewImage):
            raise InputError(getattr(item, "name", "novel view"), "novel views need their pixels (ViewImage)")
        view = item.view
        vi = len(mapping) + ni
        names.append(view.name)
        gray, cam = resize_for_encoder(item.rgb, view.camera, cfg.image_height, source=view.name)
        alpha = np.ones(np.asarray(item.rgb).shape[:2], np.float32) if item.valid is None else np.asarray(item.valid, np.float32)
        if alpha.shape != np.asarray(item.rgb).shape[:2]:
            raise InputError(view.name, f"alpha {alpha.shape} differs from image {np.asarray(item.rgb).shape[:2]}")
        alpha = cv2.resize(alpha, (gray.shape[1], gray.shape[0]), interpolation=cv2.INTER_AREA)
        f = encode(encoder, gray, device, cfg.autocast, source=view.name)
        ok = cell_validity(alpha, cfg.alpha_threshold) & (rng.random(f.shape[1:]) < cfg.novel_keep_probability)
        grids[vi] = tuple(f.shape[1:])
        rows, cols = np.nonzero(ok)
        fi = add_frame(cam, view.R, view.t, vi, True)
        targets.append(np.full((len(rows), 3), np.nan, np.float32))
        feats.append(f[:, rows, cols].T.half().cpu())
        pix.append(np.stack([cols * STRIDE + STRIDE / 2.0, rows * STRIDE + STRIDE / 2.0], 1))
        frame.append(np.full(len(rows), fi)), novel_flag.append(np.ones(len(rows), bool))
        cells.append(np.stack([rows, cols], 1))
        done += 1
        if progress:
            progress(done, total)

    if not feats:
        raise InputError("mapping views", "no valid pixels in any mapping image")
    return FeatureBuffer(
        features=torch.cat(feats).contiguous(),
        pixels=torch.from_numpy(np.concatenate(pix).astype(np.float32)),
        frame=torch.from_numpy(np.concatenate(frame).astype(np.int64)),
        is_novel=torch.from_numpy(np.concatenate(novel_flag)),
        cell=torch.from_numpy(np.concatenate(cells).astype(np.int32)),
        frame_K=torch.tensor(np.array(fK), dtype=torch.float32),
        frame_R=torch.tensor(np.array(fR), dtype=torch.float32),
        frame_t=torch.tensor(np.array(ft), dtype=torch.float32),
        frame_view=torch.tensor(fview, dtype=torch.int64),
        frame_novel=torch.tensor(fnovel, dtype=torch.bool),
        view_names=names, novel_grids=grids, mean=tuple(float(x) for x in mean),
        target=torch.from_numpy(np.concatenate(targets)) if depths else None,
    )
