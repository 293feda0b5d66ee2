"""What the novel-view modules share (bpy-free): the camera a view is rendered at for a check,
views as plain JSON for job files, and progress reporting."""
from __future__ import annotations

import numpy as np

from ..core.camera import PinholeCamera
from ..core.capture import View


def render_camera(camera: PinholeCamera, long_side: int) -> PinholeCamera:
    """``camera`` scaled so its longer side has ``long_side`` pixels (never enlarged)."""
    s = min(1.0, long_side / max(camera.width, camera.height))
    return camera.scaled(max(1, round(camera.width * s)), max(1, round(camera.height * s)))


# ---------------------------------------------------------------- serialisation (job files)

def views_to_json(views: list[View]) -> list[dict]:
    """Plain-JSON form of views (for background-job files)."""
    out = []
    for v in views:
        c = v.camera
        out.append({"name": v.name, "kind": v.kind, "camera_id": v.camera_id,
                    "camera": [c.width, c.height, c.fx, c.fy, c.cx, c.cy],
                    "R": np.asarray(v.R).tolist(), "t": np.asarray(v.t).tolist()})
    return out


def views_from_json(items: list[dict]) -> list[View]:
    views = []
    for d in items:
        w, h, fx, fy, cx, cy = d["camera"]
        views.append(View(d["name"], PinholeCamera(int(w), int(h), fx, fy, cx, cy), d["R"], d["t"],
                          camera_id=d.get("camera_id"), kind=d.get("kind", "novel")))
    return views


# ---------------------------------------------------------------- progress

def progress_bar(total: int, desc: str, enabled):
    """tqdm bar when ``enabled`` is True; a callable ``enabled(step, total)`` gets the same updates."""
    if callable(enabled):
        return _CallbackProgress(total, enabled)
    if enabled:
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, unit="view")
    return _NoProgress()


class _NoProgress:
    def update(self, n=1):
        pass

    def close(self):
        pass


class _CallbackProgress:
    def __init__(self, total, callback):
        self.total, self.step, self.callback = total, 0, callback

    def update(self, n=1):
        self.step += n
        self.callback(self.step, self.total)

    def close(self):
        pass
