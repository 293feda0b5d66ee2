"""In-memory description of a capture: views (camera + pose + image) and sparse points (bpy-free).

Every stage exchanges these objects; readers (COLMAP, 7-Scenes, Blender scene) produce them and
writers consume them.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import PinholeCamera, camera_centre, check_rotation

VIEW_KINDS = ("mapping", "query", "novel")


@dataclass
class View:
    """One image: its pinhole camera and COLMAP world-to-camera pose ``x_cam = R x + t``.

    ``camera_model`` / ``camera_params`` keep the original COLMAP model when it had distortion,
    ``camera`` is then the pinhole approximation that Blender renders with.
    """

    name: str
    camera: PinholeCamera
    R: np.ndarray
    t: np.ndarray
    image_path: str | None = None
    image_id: int | None = None
    camera_id: int | None = None
    kind: str = "mapping"
    camera_model: str = "PINHOLE"
    camera_params: tuple = ()

    def __post_init__(self):
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)
        if self.kind not in VIEW_KINDS:
            raise ValueError(f"view {self.name!r}: kind must be one of {VIEW_KINDS}, not {self.kind!r}")

    @property
    def centre(self) -> np.ndarray:
        return camera_centre(self.R, self.t)

    def validate(self, source: str = "") -> None:
        where = f"{source}: " if source else ""
        if not (np.all(np.isfinite(self.R)) and np.all(np.isfinite(self.t))):
            raise ValueError(f"{where}image {self.name!r} has a non-finite pose")
        try:
            check_rotation(self.R, tol=1e-4)
        except ValueError as exc:
            raise ValueError(f"{where}image {self.name!r}: {exc}") from None


@dataclass
class Capture:
    """Views plus the sparse point cloud of a reconstruction.

    ``world_from_colmap`` is the rigid alignment applied on import into Blender (identity by
    default); it is stored so that export can undo it.
    """

    views: list[View] = field(default_factory=list)
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.uint8))
    point_ids: np.ndarray = field(default_factory=lambda: np.zeros((0,), dtype=np.int64))
    observation_counts: np.ndarray = field(default_factory=lambda: np.zeros((0,), dtype=np.int32))
    point_errors: np.ndarray = field(default_factory=lambda: np.zeros((0,)))
    # Per point, the image ids that observe it (optional; COLMAP tracks).
    tracks: list | None = None
    world_from_colmap: np.ndarray = field(default_factory=lambda: np.eye(4))
    source: str = ""
    image_dir: str | None = None

    def views_of_kind(self, kind: str) -> list[View]:
        return [v for v in self.views if v.kind == kind]

    @property
    def centres(self) -> np.ndarray:
        return np.array([v.centre for v in self.views]).reshape(-1, 3)

    def image_path(self, view: View) -> Path | None:
        if view.image_path is None:
            return None
        p = Path(view.image_path)
        if not p.is_absolute() and self.image_dir:
            p = Path(self.image_dir) / p
        return p


# ------------------------------------------------------------------------------------- capture.json
# The workspace's own description of a capture: every view (mapping, query, novel) with its exact
# pinhole camera and pose, plus the sparse points. COLMAP models are written beside it for other
# tools; this file also keeps what COLMAP cannot (view kinds, depth files).

CAPTURE_JSON_CONVENTION = "COLMAP world-to-camera x_cam = R x_world + t; OpenCV axes; pixel centres at +0.5"


def capture_to_dict(capture: Capture) -> dict:
    return {
        "convention": CAPTURE_JSON_CONVENTION,
        "source": capture.source,
        "world_from_colmap": np.asarray(capture.world_from_colmap).tolist(),
        "views": [
            {
                "name": v.name, "kind": v.kind, "image": v.image_path,
                "width": v.camera.width, "height": v.camera.height,
                "fx": v.camera.fx, "fy": v.camera.fy, "cx": v.camera.cx, "cy": v.camera.cy,
                "R": v.R.tolist(), "t": v.t.tolist(),
                "image_id": v.image_id, "camera_id": v.camera_id,
                "camera_model": v.camera_model, "camera_params": list(v.camera_params),
            }
            for v in capture.views
        ],
        "points": np.asarray(capture.points).tolist(),
        "colors": np.asarray(capture.colors).tolist(),
        "observation_counts": np.asarray(capture.observation_counts).tolist(),
    }


def write_capture_json(path, capture: Capture) -> Path:
    """Write ``capture`` as JSON atomically. Relative image paths are relative to the file's folder."""
    from .atomic import write_json_atomic

    return write_json_atomic(path, capture_to_dict(capture), indent=None, sort_keys=False, default=None)


def read_capture_json(path) -> Capture:
    """Read a capture written by :func:`write_capture_json`; errors name the file and the problem."""
    import json

    from .errors import InputError

    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except json.JSONDecodeError as exc:
        raise InputError(path, f"not valid JSON ({exc})") from None
    views = []
    try:
        for d in data["views"]:
            cam = PinholeCamera(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]),
                                float(d["cx"]), float(d["cy"]))
            v = View(name=d["name"], camera=cam, R=np.array(d["R"], dtype=float), t=np.array(d["t"], dtype=float),
                     image_path=d.get("image"), kind=d.get("kind", "mapping"), image_id=d.get("image_id"),
                     camera_id=d.get("camera_id"), camera_model=d.get("camera_model", "PINHOLE"),
                     camera_params=tuple(d.get("camera_params", ())))
            v.validate(str(path))
            views.append(v)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(path, f"bad view entry ({exc})") from None
    try:
        pts = np.array(data.get("points", []), dtype=np.float64).reshape(-1, 3)
        return Capture(views=views, points=pts,
                       colors=np.array(data.get("colors", []), dtype=np.uint8).reshape(-1, 3),
                       point_ids=np.arange(1, len(pts) + 1),
                       observation_counts=np.array(data.get("observation_counts", []), dtype=np.int32),
                       point_errors=np.zeros(len(pts)),
                       world_from_colmap=np.array(data.get("world_from_colmap", np.eye(4).tolist()), dtype=float),
                       source=str(path), image_dir=str(path.parent))
    except (TypeError, ValueError, OverflowError) as exc:
        raise InputError(path, f"bad points or colours ({exc})") from None


# ------------------------------------------------------------------------------------- content keys

def views_digest(items, image_root=None) -> str:
    """A key of what a training run reads from its views, not only their names: each view's name,
    kind, camera and exact pose, and its pixels -- the bytes of in-memory pixels (objects with
    ``rgb`` and optional ``valid`` arrays, e.g. :class:`pipeline.scr.buffer.ViewImage`), or the
    image file's path as the view gives it, its size and modification time (a relative path read
    under ``image_root``).

    Checkpoints and feature buffers are keyed by it, so a re-render (another refiner, other novel
    poses under the same names) or an edited capture trains afresh instead of resuming a run of
    other pixels."""
    import hashlib

    h = hashlib.blake2b(digest_size=16)
    for item in items:
        v = getattr(item, "view", item)
        c = v.camera
        h.update(repr((v.name, v.kind, c.width, c.height, c.fx, c.fy, c.cx, c.cy)).encode())
        h.update(np.ascontiguousarray(v.R, np.float64).tobytes() + np.ascontiguousarray(v.t, np.float64).tobytes())
        rgb = getattr(item, "rgb", None)
        if rgb is not None:
            for a in (rgb, getattr(item, "valid", None)):
                if a is None:
                    h.update(b"-")
                    continue
                a = np.ascontiguousarray(a)
                h.update(repr((a.shape, a.dtype.str)).encode())
                h.update(a.data)
        elif v.image_path is not None:
            p = Path(v.image_path)
            if not p.is_absolute() and image_root:
                p = Path(image_root) / p
            try:
                st = p.stat()
                sig = (st.st_size, st.st_mtime_ns)
            except OSError:
                sig = None
            # the path as the view gives it, not as resolved: a sub-workspace that reads the
            # capture through a link (compare/<mode>/, ablation/<run>/) trains on the same views
            h.update(repr((str(v.image_path), sig)).encode())
    return h.hexdigest()
