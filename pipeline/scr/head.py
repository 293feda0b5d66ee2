"""ACE-style scene coordinate regression head (bpy-free, torch).

A per-feature MLP (equivalent to ACE's 1x1 convolutions, written with ``nn.Linear`` on
``(N, C)`` vectors, which is what training feeds it) with residual blocks of three layers and a
homogeneous output ``(x, y, z, s)``: ``h = softplus(s, beta=ln2 / (1 - 1/max_scale)) + 1/max_scale``,
clamped at ``1/min_scale``; the coordinate is ``(x, y, z) / h + mean`` where ``mean`` is the mean
mapping camera centre.
"""
from __future__ import annotations

import math
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

from ..core.errors import InputError

HEAD_STATE_KEYS = ("config", "mean", "weights")


class SCRHead(nn.Module):
    def __init__(self, in_channels: int = 64, width: int = 256, num_blocks: int = 1, mean=(0.0, 0.0, 0.0),
                 min_scale: float = 0.01, max_scale: float = 4.0):
        super().__init__()
        self.config = dict(in_channels=int(in_channels), width=int(width), num_blocks=int(num_blocks),
                           min_scale=float(min_scale), max_scale=float(max_scale))
        self.skip = nn.Identity() if in_channels == width else nn.Linear(in_channels, width)
        self.first = nn.ModuleList([nn.Linear(in_channels, width), nn.Linear(width, width), nn.Linear(width, width)])
        self.blocks = nn.ModuleList(
            nn.ModuleList([nn.Linear(width, width) for _ in range(3)]) for _ in range(num_blocks))
        self.fc1 = nn.Linear(width, width)
        self.fc2 = nn.Linear(width, width)
        self.fc3 = nn.Linear(width, 4)
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32).reshape(1, 3).clone())
        self.max_inv_scale = 1.0 / max_scale
        self.min_inv_scale = 1.0 / min_scale
        self.h_beta = math.log(2.0) / (1.0 - self.max_inv_scale)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """``(N, C)`` features -> ``(N, 3)`` scene coordinates (float32)."""
        x = features
        for layer in self.first:
            x = F.relu(layer(x))
        res = self.skip(features) + x
        for block in self.blocks:
            x = res
            for layer in block:
                x = F.relu(layer(x))
            res = res + x
        out = self.fc3(F.relu(self.fc2(F.relu(self.fc1(res))))).float()
        h = F.softplus(out[:, 3:4], beta=self.h_beta) + self.max_inv_scale
        h = h.clamp(max=self.min_inv_scale)
        return out[:, :3] / h + self.mean

    def predict_dense(self, features: torch.Tensor) -> torch.Tensor:
        """``(C, h, w)`` feature map -> ``(h, w, 3)`` scene coordinates."""
        c, h, w = features.shape
        return self(features.reshape(c, -1).T.contiguous()).reshape(h, w, 3)


def head_from_state(state: dict) -> SCRHead:
    """Rebuild a head from :func:`head_state` output (weights may be fp16)."""
    head = SCRHead(mean=state["mean"], **state["config"])
    head.load_state_dict({k: v.float() for k, v in state["weights"].items()})
    return head.eval()


def head_state(head: SCRHead, half: bool = True) -> dict:
    """A compact, self-describing state (fp16 weights as ACE saves them)."""
    weights = {k: (v.detach().half() if half and v.is_floating_point() and k != "mean" else v.detach().clone())
               for k, v in head.state_dict().items()}
    return {"config": dict(head.config), "mean": head.mean.detach().reshape(3).tolist(), "weights": weights}


def _one_line(exc: Exception, limit: int = 300) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= limit else text[:limit - 3] + "..."


def load_head_file(path) -> dict:
    """The state :func:`head_state` wrote to ``path`` (e.g. ``scr/head.pt``), checked: a missing,
    truncated or foreign file, or weights that do not fit the head's settings, is an
    :class:`InputError` naming it. ``head_from_state(load_head_file(p))`` is the head."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no trained SCR head here (file not found)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 -- zip, pickle and EOF errors come in many types
        import zipfile

        if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; a cut one has no directory
            reason = f"not a complete torch file ({path.stat().st_size} bytes, no archive directory at its end)"
        else:
            reason = _one_line(exc)
        raise InputError(path, f"truncated or not a PoI SCR head: {reason}") from None
    if not isinstance(state, dict):
        raise InputError(path, f"not a PoI SCR head: holds a {type(state).__name__}, not a head state")
    missing = [k for k in HEAD_STATE_KEYS if k not in state]
    if missing:
        raise InputError(path, f"not a PoI SCR head: missing {', '.join(missing)} (has {', '.join(map(str, state)) or 'nothing'})")
    if not isinstance(state["config"], dict) or not isinstance(state["weights"], dict):
        raise InputError(path, "not a PoI SCR head: 'config' and 'weights' must be dictionaries")
    try:
        head_from_state(state)  # a small MLP: building it is the only full check of the weights
    except (TypeError, ValueError, KeyError, RuntimeError, AttributeError) as exc:
        raise InputError(path, f"not a PoI SCR head: its weights do not fit its settings ({_one_line(exc)})") from None
    return state


def load_head(path, device="cpu") -> SCRHead:
    """The trained head in ``path`` (float32, eval mode, on ``device``); errors name the file."""
    return head_from_state(load_head_file(path)).float().to(device).eval()
