"""The refiner interface and the image helpers that every backend shares (bpy-free; numpy, cv2
imported where used, so the UI can import the registry in :mod:`pipeline.views.refine`)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Iterable, Sequence

from ..core.errors import InputError, StageError

if TYPE_CHECKING:
    import numpy as np

# ---------------------------------------------------------------- licences shown to users

DIFIX_LICENCE = (
    "Difix3D+ weights (nvidia/difix, nvidia/difix_ref) are published by NVIDIA for non-commercial "
    "research use only (see the model card on Hugging Face; the repository may ask you to accept "
    "the terms). They are fine-tuned from Stability AI's SD-Turbo, whose own licence also applies. "
    "PoI does not ship these weights: you obtain them and are responsible for complying."
)

# ---------------------------------------------------------------- interface


@dataclass
class ReferenceView:
    """A mapping view offered to a refiner: its photo (sRGB float32 0..1, its own size), camera,
    COLMAP world-to-camera pose, and a depth map (camera z, metres, any size: backends resample it
    to the photo, nearest; NaN or <= 0: no depth) when the backend asked for geometry."""

    name: str
    index: int  # the view's index among the capture's mapping views
    image: np.ndarray
    camera: object  # pipeline.core.camera.PinholeCamera
    R: np.ndarray
    t: np.ndarray
    depth: np.ndarray | None = None


@dataclass
class RefineRequest:
    """Everything the render stage knows about one novel view: the Gaussian render (sRGB float32
    0..1), its alpha, expected and median depth (camera z; 0 where nothing was hit), the view's
    camera and pose, and the reference views the backend asked for (``reference_count``)."""

    image: np.ndarray
    camera: object
    R: np.ndarray
    t: np.ndarray
    alpha: np.ndarray | None = None
    depth: np.ndarray | None = None
    median_depth: np.ndarray | None = None
    references: list = field(default_factory=list)
    name: str = ""


@dataclass
class RefineResult:
    """The refined image (same size as the render) and extra single-channel EXR layers by name
    (``WarpWeight``, ``WarpSource``: see :mod:`pipeline.io.exr`) plus header attributes."""

    image: np.ndarray
    layers: dict = field(default_factory=dict)
    attributes: dict = field(default_factory=dict)


class Refiner:
    """Base class of refinement backends.

    Image-only backends (Difix, most user backends) implement :meth:`_refine_batch` on images already
    validated and clipped to 0..1; :meth:`refine_view` then refines the render alone (with the nearest
    reference's photo when ``uses_references``). Backends that need the view's geometry (the warp
    refiner) set ``needs_geometry`` (the render stage then renders median depth and gives each
    reference its depth), ask for ``reference_count`` references, and override :meth:`refine_view`.
    """

    name: str = ""
    licence: str | None = None
    #: whether the backend makes use of reference views
    uses_references: bool = False
    #: how many nearest mapping views the render stage passes (when ``uses_references``)
    reference_count: int = 1
    #: whether references come with depth maps and the request with median depth
    needs_geometry: bool = False

    def refine_view(self, request: RefineRequest) -> RefineResult:
        """Refine one novel view; the default refines its image with :meth:`refine`."""
        refs = None
        if self.uses_references and request.references:
            refs = [request.references[0].image]
        return RefineResult(self.refine([request.image], refs)[0])

    def refine(self, images: Sequence[np.ndarray], references: Sequence[np.ndarray] | None = None) -> list[np.ndarray]:
        """Refined copies of ``images`` (``H x W x 3`` float32 in 0..1, same sizes as the inputs).

        ``references``: one image per input (any size), or None. Raises InputError for bad arrays.
        """
        images = [check_image(im, f"image {i}") for i, im in enumerate(images)]
        if references is not None:
            if len(references) != len(images):
                raise InputError("references", f"{len(references)} reference images for {len(images)} images")
            references = [check_image(im, f"reference {i}") for i, im in enumerate(references)]
        if not images:
            return []
        import numpy as np

        out = self._refine_batch(images, references)
        return [np.ascontiguousarray(o, dtype=np.float32) for o in out]

    def _refine_batch(self, images: list[np.ndarray], references: list[np.ndarray] | None) -> list[np.ndarray]:
        raise NotImplementedError

    def close(self) -> None:
        """Release models (GPU memory). The refiner must not be used afterwards."""


class IdentityRefiner(Refiner):
    """``none``: no refinement; the Refined layer equals the render."""

    name = "none"
    licence = None

    def _refine_batch(self, images, references):
        return [im.copy() for im in images]


# ---------------------------------------------------------------- image helpers


def check_image(image, what: str) -> np.ndarray:
    """An ``H x W x 3`` float32 copy clipped to 0..1; InputError names the image and the problem."""
    import numpy as np

    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 1 or a.shape[1] < 1:
        raise InputError(what, f"expected an H x W x 3 RGB array, got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.floating):
        raise InputError(what, f"expected float values in 0..1, got dtype {a.dtype}")
    a = a.astype(np.float32)
    if not np.all(np.isfinite(a)):
        raise InputError(what, "contains NaN or infinite values")
    return np.clip(a, 0.0, 1.0)


def round_up(n: int, multiple: int = 8) -> int:
    return int(math.ceil(n / multiple) * multiple)


def model_size(height: int, width: int, mode: str = "pad", size: tuple[int, int] | None = None,
               multiple: int = 8) -> tuple[int, int]:
    """The (H, W) the model runs at for an input of ``height x width``.

    ``pad``: the next multiples of ``multiple``; ``resize``: ``size`` (or the input size) rounded to
    the nearest multiple (at least one multiple).
    """
    if mode == "pad":
        return round_up(height, multiple), round_up(width, multiple)
    if mode == "resize":
        h, w = size if size is not None else (height, width)
        return max(multiple, int(round(h / multiple)) * multiple), max(multiple, int(round(w / multiple)) * multiple)
    raise StageError(f"unknown size mode {mode!r} (use 'pad' or 'resize')")


def to_model_size(image: np.ndarray, shape: tuple[int, int], mode: str = "pad") -> np.ndarray:
    """Pad (edge-replicate at the bottom/right) or resize ``image`` to ``shape`` (H, W)."""
    import numpy as np

    h, w = image.shape[:2]
    H, W = shape
    if (h, w) == (H, W):
        return image
    if mode == "pad" and H >= h and W >= w:
        return np.pad(image, ((0, H - h), (0, W - w), (0, 0)), mode="edge")
    return resize_image(image, (H, W))


def from_model_size(image: np.ndarray, shape: tuple[int, int], mode: str = "pad") -> np.ndarray:
    """Inverse of :func:`to_model_size`: crop the padding or resize back to ``shape`` (H, W)."""
    h, w = shape
    if image.shape[:2] == (h, w):
        return image
    if mode == "pad" and image.shape[0] >= h and image.shape[1] >= w:
        return image[:h, :w]
    return resize_image(image, (h, w))


def resize_image(image: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Resize to (H, W): area averaging when shrinking, bicubic when enlarging; clipped to 0..1."""
    import cv2
    import numpy as np

    H, W = shape
    shrink = H * W < image.shape[0] * image.shape[1]
    out = cv2.resize(np.ascontiguousarray(image, dtype=np.float32), (W, H),
                     interpolation=cv2.INTER_AREA if shrink else cv2.INTER_CUBIC)
    return np.clip(out.reshape(H, W, -1), 0.0, 1.0)


def batches(indices: Iterable[int], size: int) -> list[list[int]]:
    indices = list(indices)
    size = max(1, int(size))
    return [indices[i:i + size] for i in range(0, len(indices), size)]


# ---------------------------------------------------------------- reference views


def pose_scores(view, mapping_views: Sequence, angle_weight: float = 1.0) -> np.ndarray:
    """``|c_view - c_mapping| + angle_weight * angle(R_view R_mapping^T)`` (angle in radians) for
    every mapping view: the score of :func:`pipeline.views.refine.nearest_reference_views`.
    Views are anything with COLMAP world-to-camera ``R`` (3x3) and ``t`` (3,)."""
    import numpy as np

    if len(mapping_views) == 0:
        raise InputError("mapping views", "no mapping views to choose references from")
    R_m = np.stack([np.asarray(v.R, dtype=np.float64).reshape(3, 3) for v in mapping_views])
    t_m = np.stack([np.asarray(v.t, dtype=np.float64).reshape(3) for v in mapping_views])
    c_m = -np.einsum("nji,nj->ni", R_m, t_m)  # -R^T t
    R = np.asarray(view.R, dtype=np.float64).reshape(3, 3)
    c = -R.T @ np.asarray(view.t, dtype=np.float64).reshape(3)
    dist = np.linalg.norm(c_m - c, axis=1)
    cos = (np.einsum("ij,nij->n", R, R_m) - 1.0) / 2.0  # trace(R R_m^T)
    return dist + float(angle_weight) * np.arccos(np.clip(cos, -1.0, 1.0))
