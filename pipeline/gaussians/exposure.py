"""Per-image exposure compensation for 3D Gaussian Splatting (bpy-free, torch).

A rendered image is mapped through an affine colour transform ``rgb' = A @ rgb + b`` (3x4),
predicted by a small MLP from the 10-bin luminance histogram of the image whose exposure the
render must match (DFNet's histogram, Y = 0.299 R + 0.587 G + 0.114 B; WildGaussians-style
affine output scaled by 0.01 around the identity). During training the histogram comes from the
training image; at render time from any target image (e.g. a query), so novel views can be made
to match a given exposure.
"""
from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from ..core.atomic import torch_save_atomic
from ..core.errors import InputError

HISTOGRAM_BINS = 10
LUMA_WEIGHTS = (0.299, 0.587, 0.114)
AFFINE_SCALE = 0.01


def luminance_histogram(image, bins: int = HISTOGRAM_BINS) -> torch.Tensor:
    """Normalised histogram (sums to 1) of Y = 0.299R + 0.587G + 0.114B over [0, 1].

    ``image``: (H, W, 3) float in [0, 1], numpy or torch. Returns a float32 tensor (bins,).
    """
    img = torch.as_tensor(image, dtype=torch.float32)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"expected an (H, W, 3) image, got shape {tuple(img.shape)}")
    weights = torch.tensor(LUMA_WEIGHTS, dtype=img.dtype, device=img.device)
    y = (img.detach() @ weights).clamp(0.0, 1.0).reshape(-1)
    idx = torch.clamp((y * bins).long(), max=bins - 1)
    hist = torch.bincount(idx, minlength=bins).to(torch.float32)
    return hist / hist.sum().clamp(min=1.0)


class ExposureModel(nn.Module):
    """Histogram (bins,) -> MLP -> 3x4 affine colour transform, ``I + 0.01 * mlp(h)``.

    The last layer starts at zero, so an untrained model is the identity transform.

    Centred on the training images: the MLP's mean output over them is subtracted (``centre``),
    so their mean transform is exactly the identity and the Gaussians' own colours carry the
    capture's average exposure. Without it colours and transforms can trade any common shift, and
    plain renders (novel views, the .ply in other tools) came out colour-shifted: 17.8 dB plain
    vs 24.2 dB matched on the demo room's held-out views. During training the centre follows the
    MLP (:meth:`set_reference`); :meth:`freeze_centre` stores it for rendering.
    """

    def __init__(self, bins: int = HISTOGRAM_BINS, hidden: int = 64):
        super().__init__()
        self.bins = int(bins)
        self.hidden = int(hidden)
        self.mlp = nn.Sequential(
            nn.Linear(self.bins, self.hidden), nn.ReLU(),
            nn.Linear(self.hidden, self.hidden), nn.ReLU(),
            nn.Linear(self.hidden, 12),
        )
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)
        self.register_buffer("centre", torch.zeros(12))
        self._reference = None

    def set_reference(self, histograms) -> None:
        """Centre on these (training) histograms, recomputed from the MLP at every call."""
        self._reference = torch.stack([torch.as_tensor(h, dtype=torch.float32) for h in histograms])

    def freeze_centre(self) -> None:
        """Store the current centre (mean MLP output over the reference histograms) and stop
        following the MLP; the saved file renders with it."""
        if self._reference is not None:
            with torch.no_grad():
                self.centre.copy_(self.mlp(self._reference).mean(0))
            self._reference = None

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        state = dict(state_dict)
        state.setdefault("centre", torch.zeros(12))  # files and checkpoints written before centring
        return super().load_state_dict(state, strict=strict, assign=assign)

    def _centre(self, dtype, device):
        if self._reference is None:
            return self.centre.to(dtype=dtype, device=device)
        return self.mlp(self._reference.to(dtype=dtype, device=device)).mean(0)

    def affine(self, histogram: torch.Tensor) -> torch.Tensor:
        """The (3, 4) transform ``[A | b]`` for one histogram."""
        identity = torch.eye(3, 4, dtype=histogram.dtype, device=histogram.device)
        raw = self.mlp(histogram) - self._centre(histogram.dtype, histogram.device)
        return identity + AFFINE_SCALE * raw.reshape(3, 4)

    def forward(self, rgb: torch.Tensor, histogram: torch.Tensor) -> torch.Tensor:
        """Apply the transform for ``histogram`` to an (H, W, 3) image."""
        return apply_affine(rgb, self.affine(histogram.to(rgb.dtype)))

    def config(self) -> dict:
        return {"bins": self.bins, "hidden": self.hidden}


def apply_affine(rgb: torch.Tensor, affine: torch.Tensor) -> torch.Tensor:
    """``rgb @ A^T + b`` for an (..., 3) image and a (3, 4) transform ``[A | b]``."""
    return rgb @ affine[:, :3].T + affine[:, 3]


def save_exposure_model(model: ExposureModel, path) -> Path:
    """Write the exposure model atomically (temp file in the same folder, then rename)."""
    return torch_save_atomic({"format": "poi-exposure-1", "config": model.config(),
                              "state_dict": model.state_dict()}, path)


def load_exposure_model(path) -> ExposureModel:
    path = Path(path)
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise InputError(path, "exposure model file not found") from None
    except Exception as exc:  # torch raises several kinds for corrupt files
        raise InputError(path, f"not a readable exposure model ({exc.__class__.__name__})") from None
    if not isinstance(data, dict) or data.get("format") != "poi-exposure-1":
        raise InputError(path, "not a PoI exposure model (missing format tag 'poi-exposure-1')")
    model = ExposureModel(**data["config"])
    model.load_state_dict(data["state_dict"])
    return model
