"""The reference views a refiner asks for: which mapping views (:func:`reference_choice`), their
photos and depth (:func:`references_for`), and the cache of the Gaussian model's depth at their
poses (:class:`ReferenceDepths`, shared by the render stage and test-time pose refinement)."""
from __future__ import annotations

import numpy as np

from ..core.errors import StageError


class ReferenceDepths:
    """Depth maps of the mapping views for refiners that need geometry: the capture's registered
    depth where it has one (the demo room's exact depth), else the Gaussian model's median depth
    rendered once at the view's pose and kept in ``novel/refdepth/<view>.npz`` with the model's key."""

    def __init__(self, ws, capture, model, model_key, backend: str, scale: int = 1, keep: int | None = None):
        self.folder = ws.novel_dir / "refdepth"
        self.scale = max(1, int(scale))
        self.capture, self.model, self.backend = capture, model, backend
        self.model_key = str(model_key) + ("" if self.scale == 1 else f"/{self.scale}")
        self._memo: dict[str, np.ndarray] = {}
        self.keep = keep  # at most this many depth maps in memory (the oldest go first); None: all
        self.rendered = 0

    def get(self, view) -> np.ndarray:
        if view.name in self._memo:
            return self._memo[view.name]
        from ..core.depth import depth_path

        registered = depth_path(self.capture.image_dir, view.name)
        if registered.is_file():
            depth = np.load(registered).astype(np.float32)
        else:
            depth = self._cached(view)
        if self.keep is not None and len(self._memo) >= self.keep:
            self._memo.pop(next(iter(self._memo)))
        self._memo[view.name] = depth
        return depth

    def _cached(self, view) -> np.ndarray:
        import torch

        from ..core.atomic import atomic_path
        from ..gaussians.render import render

        path = self.folder / f"{view.name}.npz"
        if path.is_file():
            try:
                with np.load(path) as f:
                    if str(f["model_key"]) == self.model_key:
                        return f["depth"].astype(np.float32)
            except (OSError, ValueError, KeyError):
                pass  # unreadable or another model's: render again
        cam = view.camera
        if self.scale > 1:  # the same field of view at 1/scale of the pixels
            cam = cam.scaled(max(1, round(cam.width / self.scale)), max(1, round(cam.height / self.scale)))
        with torch.no_grad():
            r = render(self.model, cam, view.R, view.t, backend=self.backend, return_median_depth=True)
        depth = r["median_depth"].cpu().numpy().astype(np.float32)
        with atomic_path(path, suffix=".npz") as tmp:
            np.savez(tmp, depth=depth, model_key=np.array(self.model_key))
        self.rendered += 1
        return depth


def reference_choice(refiner, views, mapping, pool: str = "nearest") -> dict[str, list[int]]:
    """For each novel view (by name) the indices into ``mapping`` of the references the refiner
    asked for (``reference_count``), nearest first. ``pool = "nearest"``: the k nearest of all
    mapping views; ``"shared"``: the k nearest among the pool of views that are some novel view's
    nearest, so that a geometry refiner renders at most one reference depth per novel view (each
    view's own nearest is always among its references)."""
    from ..views.refine import k_nearest_reference_views

    if not getattr(refiner, "uses_references", False) or not views:
        return {}
    if not mapping:
        raise StageError(f"[render] the refiner {getattr(refiner, 'name', '')!r} takes its references from the "
                         "mapping views, and the capture has none")
    k = int(getattr(refiner, "reference_count", 1) or 1)
    if pool == "nearest":
        return {v.name: k_nearest_reference_views(v, mapping, k) for v in views}
    if pool != "shared":
        raise StageError(f"[render] render.reference_pool: expected nearest or shared, got {pool!r}")
    members = sorted({k_nearest_reference_views(v, mapping, 1)[0] for v in views})
    sub = [mapping[i] for i in members]
    return {v.name: [members[j] for j in k_nearest_reference_views(v, sub, k)] for v in views}


def references_for(refiner, view, mapping, capture, depths: ReferenceDepths | None, chosen=None):
    """The reference views the refiner asked for (``chosen``: indices into ``mapping`` from
    :func:`reference_choice`; default the ``reference_count`` nearest mapping views): photos at
    their own size with depth for geometry refiners, else resized to the novel view."""
    from ..io.images import load_image
    from ..views.refiner_base import ReferenceView

    if not getattr(refiner, "uses_references", False):
        return []
    if chosen is None:
        chosen = reference_choice(refiner, [view], mapping)[view.name]
    geometry = bool(getattr(refiner, "needs_geometry", False))
    refs = []
    for i in chosen:
        mv = mapping[i]
        size = None if geometry else (view.camera.width, view.camera.height)
        image = load_image(capture.image_path(mv), size, camera=mv.camera, camera_id=mv.camera_id)
        refs.append(ReferenceView(mv.name, i, image, mv.camera, mv.R, mv.t,
                                  depths.get(mv) if geometry and depths is not None else None))
    return refs
