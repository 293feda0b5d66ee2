"""The demo room's capture, described without Blender: its settings (one per ``demo.*`` key of the
config schema), its camera path and its template. The room itself and its render are the Blender
adapter :mod:`pipeline.blender.demo_room`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from .camera import PinholeCamera, look_at_pose
from .capture import View
from .config import check_value, schema_default

DEMO_ROOM_BLEND = Path(__file__).resolve().parents[2] / "blend_templates" / "demo_room.blend"


def _d(name: str):
    return schema_default(f"demo.{name}")


@dataclass(frozen=True)
class SyntheticCaptureConfig:
    """The demo room's capture: one field per ``demo.*`` key of the config schema, whose defaults
    these are (pipeline.core.config.SCHEMA; the demo command's preset lays its own over them)."""

    n_mapping: int = _d("n_mapping")
    n_query: int = _d("n_query")
    width: int = _d("width")
    height: int = _d("height")
    fov_deg: float = _d("fov_deg")
    samples: int = _d("samples")
    seed: int = _d("seed")
    sparse_points: int = _d("sparse_points")
    # Extra mapping cameras looking up (pitch +0.3 rad over the first ring, same ellipse, headings
    # shifted by half a step): n_mapping_up more views that observe the tops of the walls.
    n_mapping_up: int = _d("n_mapping_up")
    # Gaps in the mapping trajectory: the ring gets gap_views more positions per query, and the
    # gap_views positions nearest each query are left out (0: queries between mapping views).
    gap_views: int = _d("gap_views")
    # Queries off the mapping path: their centres lie on the ellipse's semi-axes grown by this much
    # (metres) for even-numbered queries and shrunk by it for odd ones (nearer the walls / farther
    # from them than any mapping camera: places the capture missed, which novel views can reach).
    query_offset: float = _d("query_offset")

    @classmethod
    def from_config(cls, demo: dict) -> "SyntheticCaptureConfig":
        """The capture of a config's ``[demo]`` section, checked by the schema; keys it leaves out
        (the optional ones) keep the schema's defaults."""
        return cls(**{f.name: check_value(f"demo.{f.name}", demo[f.name]) for f in fields(cls) if f.name in demo})


def camera_path(cfg: SyntheticCaptureConfig) -> tuple[list[View], list[View]]:
    """Mapping and query cameras inside the room, looking outwards at the walls.

    Mapping cameras lie on an ellipse around the room centre; queries lie between them, at other
    heights and headings, so none coincides with a mapping view. With ``gap_views`` the ring has
    ``n_mapping + n_query * gap_views`` positions and the ``gap_views`` nearest each query are left
    out: every query sits in a gap of the mapping trajectory (what novel views are for).
    """
    rng = np.random.default_rng(cfg.seed)
    f = cfg.width / 2.0 / math.tan(math.radians(cfg.fov_deg) / 2.0)
    cam = PinholeCamera(cfg.width, cfg.height, f, f, cfg.width / 2.0, cfg.height / 2.0)

    def make(phi, height, heading_offset, pitch, name, kind, offset=0.0):
        eye = np.array([(0.6 + offset) * math.cos(phi), (0.4 + offset) * math.sin(phi), height])
        heading = phi + heading_offset
        target = eye + np.array([math.cos(heading), math.sin(heading), math.tan(pitch)])
        R, t = look_at_pose(eye, target, up=(0.0, 0.0, 1.0))
        return View(name=name, camera=cam, R=R, t=t, image_path=f"images/{name}.png", kind=kind)

    query_specs = []
    for j in range(cfg.n_query):
        phi = 2 * math.pi * (j + 0.5) / cfg.n_query + rng.uniform(-0.1, 0.1)
        query_specs.append((phi, 1.3 + rng.uniform(-0.12, 0.12), rng.uniform(-0.2, 0.2), rng.uniform(-0.3, 0.0)))
    gap = max(0, int(cfg.gap_views)) if cfg.n_query else 0
    slots = cfg.n_mapping + cfg.n_query * gap
    left_out: set[int] = set()
    for phi_q, *_ in query_specs[: cfg.n_query if gap else 0]:
        ring = np.array([2 * math.pi * i / slots for i in range(slots)])
        dist = np.abs((ring - phi_q + math.pi) % (2 * math.pi) - math.pi)
        free = [int(i) for i in np.argsort(dist, kind="stable") if int(i) not in left_out]
        left_out.update(free[:gap])
    mapping = []
    for i in [i for i in range(slots) if i not in left_out]:
        phi = 2 * math.pi * i / slots
        mapping.append(make(phi, 1.3 + 0.1 * math.sin(3 * phi), 0.25 * math.sin(2 * phi), -0.25 + 0.2 * math.sin(5 * phi),
                            f"map_{len(mapping):03d}", "mapping"))
    for i in range(cfg.n_mapping_up):
        phi = 2 * math.pi * (i + 0.5) / cfg.n_mapping_up
        mapping.append(make(phi, 1.3 + 0.1 * math.sin(3 * phi), 0.25 * math.sin(2 * phi), 0.05 + 0.2 * math.sin(5 * phi),
                            f"map_{len(mapping):03d}", "mapping"))
    query = [make(phi, h, dh, p, f"query_{j:03d}", "query", cfg.query_offset * (1 if j % 2 == 0 else -1))
             for j, (phi, h, dh, p) in enumerate(query_specs)]
    return mapping, query
