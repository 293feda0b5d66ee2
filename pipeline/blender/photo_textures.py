"""Photographic textures for the demo room, cut from the HDRIs that Blender itself ships.

Every Blender (the bpy wheel and a Blender binary alike) carries eight CC0 equirectangular HDRIs by
Greg Zaal / Poly Haven in ``datafiles/studiolights/world/`` (with a ``license.txt``). A texture is a
flat (gnomonic) view cut out of one of them: a pinhole picture of that panorama at a chosen heading,
pitch and field of view, tone-mapped to sRGB with its local contrast equalised, so that the room's
walls carry real photographs (distinctive for a feature encoder, unlike procedural patterns). The
files are found at run time in the running Blender's own datafiles (:func:`studiolights_dir`);
nothing is downloaded and no pixel is committed.

Blender adapter: needs ``bpy`` (to find the files and to read the EXRs with Blender's own reader;
the pip OpenEXR module must not load into a Blender binary).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.errors import InputError

HDRI_FILES = ("city.exr", "courtyard.exr", "forest.exr", "interior.exr", "night.exr", "studio.exr", "sunrise.exr",
              "sunset.exr")
STUDIOLIGHTS_SUBDIR = os.path.join("studiolights", "world")
LICENCE = ("CC0, by Greg Zaal (Poly Haven, https://polyhaven.com), shipped with Blender in "
           "datafiles/studiolights/world (license.txt)")


@dataclass(frozen=True)
class PhotoCrop:
    """A flat view of one HDRI: heading ``u`` (0..1 across the equirectangular image, left to
    right), ``pitch_deg`` (up positive), horizontal field of view, and the texture's size in pixels
    (its aspect sets the vertical field of view)."""

    hdri: str
    u: float
    pitch_deg: float
    hfov_deg: float
    width: int
    height: int


@dataclass(frozen=True)
class PhotoMosaic:
    """A texture made of ``cols x rows`` flat views (``tiles``, row by row from the top left, each
    ``tile`` px square): a large surface gets the HDRIs' native detail (about 170 px per 60 degrees
    of a 1K HDRI) instead of one upsampled view."""

    tiles: tuple
    cols: int
    rows: int
    tile: int

    def __post_init__(self):
        if len(self.tiles) != self.cols * self.rows:
            raise ValueError(f"a {self.cols} x {self.rows} mosaic needs {self.cols * self.rows} tiles, "
                             f"not {len(self.tiles)}")

    @property
    def width(self) -> int:
        return self.cols * self.tile

    @property
    def height(self) -> int:
        return self.rows * self.tile


def tiles_of(hdri: str, pitch_deg: float, us, hfov_deg: float, tile: int) -> tuple:
    """Square flat views of one HDRI at the headings ``us`` (0..1) and one pitch."""
    return tuple(PhotoCrop(hdri, float(u), float(pitch_deg), float(hfov_deg), tile, tile) for u in us)


def datafiles_candidates(datafiles: str | os.PathLike | None = None) -> list[Path]:
    """The folders where the running Blender keeps its studio-light HDRIs (``datafiles``: a
    datafiles folder to use instead of the running Blender's)."""
    if datafiles is not None:
        return [Path(datafiles) / STUDIOLIGHTS_SUBDIR]
    import bpy

    out = []
    found = bpy.utils.system_resource("DATAFILES", path=STUDIOLIGHTS_SUBDIR)
    if found:
        out.append(Path(found))
    for kind in ("LOCAL", "SYSTEM"):  # what system_resource searches, for the error message when it finds nothing
        root = bpy.utils.resource_path(kind)
        if root:
            p = Path(root) / "datafiles" / STUDIOLIGHTS_SUBDIR
            if p not in out:
                out.append(p)
    return out


def studiolights_dir(datafiles: str | os.PathLike | None = None) -> Path:
    """The folder holding all of :data:`HDRI_FILES` in the running Blender's (or ``datafiles``')
    installation; an :class:`InputError` naming every folder and file looked for when none has them."""
    candidates = datafiles_candidates(datafiles)
    for folder in candidates:
        if all((folder / name).is_file() for name in HDRI_FILES):
            return folder
    looked = ", ".join(str(c) for c in candidates) or "(Blender reports no datafiles folder)"
    missing = {str(c): [n for n in HDRI_FILES if not (c / n).is_file()] for c in candidates}
    detail = "; ".join(f"{c}: missing {', '.join(m)}" for c, m in missing.items()) if missing else ""
    raise InputError(candidates[0] if candidates else "studiolights",
                     "the demo room's photo textures come from the studio-light HDRIs that Blender ships "
                     f"({', '.join(HDRI_FILES)} in datafiles/{STUDIOLIGHTS_SUBDIR.replace(os.sep, '/')}); "
                     f"looked in {looked}" + (f" ({detail})" if detail else "")
                     + ". Reinstall the bpy package / Blender, whose installation carries them")


def read_hdri(path: Path) -> np.ndarray:
    """An HDRI as linear float RGB ``(H, W, 3)``, top row first, read by Blender's image reader."""
    import bpy

    img = bpy.data.images.load(str(path), check_existing=False)
    try:
        w, h = (int(s) for s in img.size)
        if w == 0 or h == 0:
            raise InputError(path, "Blender could not read this HDRI")
        buf = np.empty(w * h * 4, dtype=np.float32)
        img.pixels.foreach_get(buf)
    finally:
        bpy.data.images.remove(img)
    return np.ascontiguousarray(buf.reshape(h, w, 4)[::-1, :, :3])


def flat_view(equirect: np.ndarray, crop: PhotoCrop) -> np.ndarray:
    """The gnomonic (pinhole) view ``crop`` of an equirectangular image, bilinear, linear RGB."""
    import cv2

    H, W = equirect.shape[:2]
    lon0 = (crop.u - 0.5) * 2.0 * math.pi
    p = math.radians(crop.pitch_deg)
    fwd = np.array([math.cos(p) * math.cos(lon0), math.cos(p) * math.sin(lon0), math.sin(p)])
    right = np.array([-math.sin(lon0), math.cos(lon0), 0.0])
    up = np.cross(fwd, right)
    tx = math.tan(math.radians(crop.hfov_deg) / 2.0)
    ty = tx * crop.height / crop.width
    xs = (np.arange(crop.width) + 0.5) / crop.width * 2.0 - 1.0
    ys = 1.0 - (np.arange(crop.height) + 0.5) / crop.height * 2.0
    X, Y = np.meshgrid(xs * tx, ys * ty)
    d = fwd[None, None] + X[..., None] * right[None, None] + Y[..., None] * up[None, None]
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    lon = np.arctan2(d[..., 1], d[..., 0])
    lat = np.arcsin(np.clip(d[..., 2], -1.0, 1.0))
    map_x = ((lon / (2.0 * math.pi) + 0.5) % 1.0) * W - 0.5
    map_y = (0.5 - lat / math.pi) * H - 0.5
    wrapped = np.concatenate([equirect, equirect[:, :1]], axis=1)  # longitude wraps around
    return cv2.remap(wrapped.astype(np.float32), map_x.astype(np.float32), map_y.astype(np.float32),
                     interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def tonemap_srgb(linear: np.ndarray, clahe_clip: float = 2.0) -> np.ndarray:
    """Linear HDR RGB -> 8-bit sRGB: Reinhard's global operator keyed on the view's own log-mean
    luminance (white point at its 99.5th percentile), then contrast-limited histogram equalisation
    of the lightness (local detail everywhere, also in the shadows of an interior)."""
    import cv2

    from ..core.color import linear_to_srgb

    x = np.maximum(np.asarray(linear, np.float32), 0.0)
    lum = x @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    key = float(np.exp(np.mean(np.log(lum + 1e-4))))
    scaled = x * (0.18 / max(key, 1e-6))
    white = max(float(np.percentile(lum * (0.18 / max(key, 1e-6)), 99.5)), 1e-3)
    mapped = scaled * (1.0 + scaled / white ** 2) / (1.0 + scaled)
    srgb = (linear_to_srgb(np.clip(mapped, 0.0, 1.0)) * 255.0 + 0.5).astype(np.uint8)
    lab = cv2.cvtColor(srgb, cv2.COLOR_RGB2LAB)
    tiles = max(2, min(8, min(srgb.shape[:2]) // 48))
    lab[..., 0] = cv2.createCLAHE(clipLimit=clahe_clip, tileGridSize=(tiles, tiles)).apply(lab[..., 0])
    return cv2.cvtColor(lab, cv2.COLOR_LAB2RGB)


class PhotoSource:
    """Reads each HDRI at most once and cuts textures from it."""

    def __init__(self, datafiles: str | os.PathLike | None = None):
        self.folder = studiolights_dir(datafiles)
        self._cache: dict[str, np.ndarray] = {}

    def files(self) -> list[Path]:
        return [self.folder / n for n in HDRI_FILES]

    def texture(self, crop) -> np.ndarray:
        """The 8-bit sRGB texture ``(height, width, 3)`` of ``crop`` (a PhotoCrop, or a PhotoMosaic
        of them, each tile tone-mapped on its own), top row first."""
        if isinstance(crop, PhotoMosaic):
            tiles = [self.texture(t) for t in crop.tiles]
            return np.concatenate([np.concatenate(tiles[r * crop.cols:(r + 1) * crop.cols], axis=1)
                                   for r in range(crop.rows)], axis=0)
        if crop.hdri not in self._cache:
            if crop.hdri not in HDRI_FILES:
                raise InputError(crop.hdri, f"not one of Blender's studio-light HDRIs ({', '.join(HDRI_FILES)})")
            self._cache[crop.hdri] = read_hdri(self.folder / crop.hdri)
        return tonemap_srgb(flat_view(self._cache[crop.hdri], crop))


def fill_image(img, srgb: np.ndarray) -> None:
    """Put an 8-bit sRGB picture (top row first) into a Blender byte image of the same size."""
    h, w = srgb.shape[:2]
    if tuple(int(s) for s in img.size) != (w, h):
        img.scale(w, h)
    rgba = np.ones((h, w, 4), np.float32)
    rgba[..., :3] = srgb[::-1].astype(np.float32) / 255.0
    img.pixels.foreach_set(rgba.ravel())
    img.update()
