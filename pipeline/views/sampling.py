"""Novel camera poses for augmentation: sampling strategies and the constraints they obey (bpy-free).

Four strategies (see ../shared/notes/method.md):

* ``"neighbourhood"`` (dense captures): new poses between nearest neighbours of a pose set
  (the mapping poses by default, or any user-given set such as a planned route) in pose space --
  centre lerp + rotation slerp -- then perturbed in position and orientation within bounds.
* ``"gaps"`` (captures with holes in their path): new poses along the longest jumps between
  consecutive anchors (capture order), where the path left a gap -- frames dropped, or a walk
  that sped up -- centre lerp + rotation slerp across the jump, then perturbed within the gap.
* ``"gaps+neighbourhood"``: half the views (rounded up) in the gaps, the rest around the anchors;
  each half is the view set its own strategy gives for that count and seed, so the mix is their
  union (an artist who wants both; also the benchmark of docs/refine.md where the filter has
  harmful pixels to remove beside helpful ones).
* ``"fisher"`` (sparse captures): candidates from the neighbourhood sampler with wider bounds,
  picked greedily by FisherRF's expected information gain (:mod:`.fisher`, needs torch and a
  Gaussian model).

* ``"auto"``: one of the above picked from the anchors alone (:func:`choose_strategy`): Fisher for
  a sparse set, gaps for a path with gaps, neighbourhood otherwise -- the choice each measured
  setting of docs/results.md made.

Every strategy keeps only poses that pass :class:`ViewConstraints`: camera centre inside a box
(camera-centre box plus a margin, or a user box), a minimum distance to the geometry in view
(sparse-point depth, or rendered depth with a model), and a minimum coverage (the share of the
image the model covers -- mean accumulated opacity -- or, without a model, the share of a coarse
image grid that sparse points fall into). Results are deterministic for a given seed.
"""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, fields, replace

import numpy as np

from ..core.camera import matrix_to_quat_wxyz, project_points, quat_wxyz_to_matrix
from ..core.capture import Capture, View
from ..core.config import SCHEMA, check_value, schema_default
from ..core.errors import InputError
from .common import progress_bar, render_camera, views_from_json, views_to_json  # noqa: F401 (re-exported)

STRATEGIES = ("auto", "neighbourhood", "gaps", "gaps+neighbourhood", "fisher")
# auto: fewer anchors than this make a sparse set (Fisher). The measured sparse settings have 7-13
# (Strecha's photo captures, redkitchen's 10 frames); the demo room's 24 views and redkitchen's
# 260 are dense and were measured with neighbourhood views.
AUTO_SPARSE_ANCHORS = 20
# auto: a path whose gaps (novel.gap_factor) make up at least this share of its length has gaps.
# redkitchen with query runs: 17 % (gap views measured better than neighbourhood ones there);
# with every 8th frame a query: 1.2 % (one sequence seam).
AUTO_GAP_SHARE = 0.10
NOVEL_NAME_FORMAT = "novel_{:05d}"
# gaps: a view's random offset is at most this share of its gap's length (and at most
# max_translation), its random turn at most this share of max_rotation_deg, so that the views
# stay in the gap they fill instead of landing beside the path the anchors already cover.
GAP_PERTURBATION = 0.25
COVERAGE_GRID = 8  # cells per image side for the sparse-point coverage estimate


# ---------------------------------------------------------------- settings

def _d(name: str):
    return schema_default(f"novel.{name}")


@dataclass
class SamplingSettings:
    """What the sampler is asked for; the add-on and ``pipeline/run.py`` fill the same fields.

    Every field named like a ``novel.*`` key of :data:`pipeline.core.config.SCHEMA` takes its
    default from it and is checked by it (:meth:`validate`), so the panel and ``run.py`` sample
    alike. Distances are in scene units (metres for 7-Scenes), angles in degrees.
    """

    strategy: str = _d("strategy")
    count: int = _d("count")
    seed: int = _d("seed")
    # neighbourhood: interpolate between each anchor and one of its k nearest neighbours in pose
    # space (distance = |dc| + rotation_weight * angle in radians), then perturb.
    neighbours: int = _d("neighbours")
    rotation_weight: float = _d("rotation_weight")
    max_translation: float = _d("max_translation")
    max_rotation_deg: float = _d("max_rotation_deg")
    # gaps: a step between consecutive anchors is a gap when its pose distance exceeds this many
    # times the median step (GAP_PERTURBATION says how far a view may stray from the jump).
    gap_factor: float = _d("gap_factor")
    # bounds: camera-centre box of the anchors grown by ``margin`` unless a user box is given.
    margin: float = _d("margin")
    box_min: tuple | None = None
    box_max: tuple | None = None
    # geometry: nearest depth in view at least this; coverage at least this share of the image.
    min_distance: float = _d("min_distance")
    min_coverage: float = _d("min_coverage")
    # fisher: candidate pool (drawn with ``candidate_spread`` times the perturbation bounds),
    # render size (long side) and random +-1 probes per candidate.
    candidates: int = _d("candidates")
    candidate_spread: float = 2.0
    fisher_resolution: int = 64
    fisher_probes: int = 2
    fisher_lambda: float = 1e-6
    # rejection sampling: give up after count * this many rejected tries.
    max_tries_per_view: int = 50

    @classmethod
    def from_config(cls, novel: dict) -> "SamplingSettings":
        """Settings from a config's ``novel`` section (checked by the schema); keys it leaves out,
        and the optional ones, keep the schema's defaults."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: check_value(f"novel.{k}", v) for k, v in novel.items() if k in names})

    def validate(self) -> None:
        """The schema's types and ranges for every ``novel.*`` field (a ConfigError naming the
        key), and a user box given whole and in order."""
        for f in fields(self):
            if f"novel.{f.name}" in SCHEMA:
                check_value(f"novel.{f.name}", getattr(self, f.name))
        if (self.box_min is None) != (self.box_max is None):
            raise InputError("settings", "give both box_min and box_max, or neither")
        if self.box_min is not None and np.any(np.asarray(self.box_min, float) > np.asarray(self.box_max, float)):
            raise InputError("settings", f"box_min {tuple(self.box_min)} exceeds box_max {tuple(self.box_max)}")


# ---------------------------------------------------------------- rotations

def slerp_rotation(Ra: np.ndarray, Rb: np.ndarray, alpha: float) -> np.ndarray:
    """Rotation a fraction ``alpha`` of the way from ``Ra`` to ``Rb`` along the shortest arc."""
    qa, qb = matrix_to_quat_wxyz(Ra), matrix_to_quat_wxyz(Rb)
    dot = float(qa @ qb)
    if dot < 0.0:
        qb, dot = -qb, -dot
    if dot > 0.9995:  # nearly identical: normalised lerp is exact enough
        q = qa + alpha * (qb - qa)
    else:
        theta = math.acos(min(dot, 1.0))
        q = (math.sin((1 - alpha) * theta) * qa + math.sin(alpha * theta) * qb) / math.sin(theta)
    return quat_wxyz_to_matrix(q / np.linalg.norm(q))


def axis_angle_matrix(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rodrigues' rotation about the unit vector ``axis``."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle_rad) * K + (1 - math.cos(angle_rad)) * K @ K


def _random_unit_vector(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _centres_quats(views: list[View]) -> tuple[np.ndarray, np.ndarray]:
    return (np.array([v.centre for v in views]).reshape(-1, 3),
            np.array([matrix_to_quat_wxyz(v.R) for v in views]).reshape(-1, 4))


def _pose_distance(centre_distance: np.ndarray, quat_dot: np.ndarray, rotation_weight: float) -> np.ndarray:
    """Pose-space distance from the centres' distance and the unit quaternions' dot product:
    centre distance + ``rotation_weight`` x rotation angle (rad)."""
    return centre_distance + rotation_weight * 2.0 * np.arccos(np.clip(np.abs(quat_dot), 0.0, 1.0))


def pose_distances(views: list[View], rotation_weight: float) -> np.ndarray:
    """Pairwise pose-space distances: centre distance + ``rotation_weight`` x rotation angle (rad)."""
    C, Q = _centres_quats(views)
    return _pose_distance(np.linalg.norm(C[:, None, :] - C[None, :, :], axis=-1), Q @ Q.T, rotation_weight)


# ---------------------------------------------------------------- constraints

@dataclass
class ViewConstraints:
    """Checks a candidate pose. ``rejection(view)`` gives ``None`` (accepted) or a reason.

    Without ``model`` the geometry is the sparse ``points``; with a model the rendered depth and
    accumulated opacity of ``render_fn(model, camera, R, t)`` at ``render_size`` (long side).
    """

    box_min: np.ndarray
    box_max: np.ndarray
    min_distance: float = 0.0
    min_coverage: float = 0.0
    points: np.ndarray | None = None
    model: object = None
    render_fn: object = None
    render_size: int = 64

    def __post_init__(self):
        self.box_min = np.asarray(self.box_min, dtype=np.float64).reshape(3)
        self.box_max = np.asarray(self.box_max, dtype=np.float64).reshape(3)
        if self.points is not None:
            self.points = np.asarray(self.points, dtype=np.float64).reshape(-1, 3)

    def inside_box(self, centre: np.ndarray) -> bool:
        return bool(np.all(centre >= self.box_min) and np.all(centre <= self.box_max))

    def geometry(self, view: View) -> tuple[float, float]:
        """``(nearest depth in view, coverage in [0, 1])`` of the geometry this view sees."""
        if self.model is not None:
            return rendered_geometry(self.model, view, self.render_fn, self.render_size)
        return sparse_geometry(self.points, view)

    def rejection(self, view: View) -> str | None:
        if not self.inside_box(view.centre):
            return "outside the bounds"
        if self.min_distance <= 0 and self.min_coverage <= 0:
            return None
        nearest, coverage = self.geometry(view)
        if nearest < self.min_distance:
            return "too close to geometry"
        if coverage < self.min_coverage:
            return "too little coverage"
        return None


def sparse_geometry(points: np.ndarray | None, view: View) -> tuple[float, float]:
    """Nearest depth of the sparse points inside the view and the share of an
    ``COVERAGE_GRID`` x ``COVERAGE_GRID`` image grid they fall into (0 coverage, inf depth if none)."""
    if points is None or len(points) == 0:
        return math.inf, 0.0
    cam = view.camera
    uv, z = project_points(cam, view.R, view.t, points)
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    if not np.any(inside):
        return math.inf, 0.0
    cells = np.floor(uv[inside] / [cam.width, cam.height] * COVERAGE_GRID).astype(np.int64)
    occupied = np.unique(cells[:, 1] * COVERAGE_GRID + cells[:, 0])
    return float(z[inside].min()), len(occupied) / COVERAGE_GRID**2


def rendered_geometry(model, view: View, render_fn=None, long_side: int = 64) -> tuple[float, float]:
    """Nearest rendered depth where the model is opaque (alpha > 0.5) and mean accumulated opacity."""
    import torch

    if render_fn is None:
        from ..gaussians.render import render as render_fn
    with torch.no_grad():
        out = render_fn(model, render_camera(view.camera, long_side), view.R, view.t)
    alpha = out["alpha"].detach().cpu().numpy().astype(np.float64)
    depth = out["depth"].detach().cpu().numpy().astype(np.float64)
    solid = alpha > 0.5
    nearest = float(depth[solid].min()) if np.any(solid) else math.inf
    return nearest, float(alpha.mean())


def capture_bounds(anchors: list[View], settings: SamplingSettings) -> tuple[np.ndarray, np.ndarray]:
    """The user box, or the anchors' camera-centre box grown by ``settings.margin``."""
    if settings.box_min is not None:
        return np.asarray(settings.box_min, float).reshape(3), np.asarray(settings.box_max, float).reshape(3)
    C = np.array([v.centre for v in anchors]).reshape(-1, 3)
    return C.min(axis=0) - settings.margin, C.max(axis=0) + settings.margin


def make_constraints(capture: Capture, anchors: list[View], settings: SamplingSettings, model=None,
                     render_fn=None) -> ViewConstraints:
    lo, hi = capture_bounds(anchors, settings)
    return ViewConstraints(lo, hi, settings.min_distance, settings.min_coverage, points=capture.points,
                           model=model, render_fn=render_fn, render_size=settings.fisher_resolution)


# ---------------------------------------------------------------- neighbourhood sampling

def propose_pose(anchors: list[View], neighbour_ids: np.ndarray, rng: np.random.Generator,
                 max_translation: float, max_rotation_deg: float) -> tuple[View, np.ndarray, np.ndarray]:
    """One candidate: a random anchor, lerp/slerp towards one of its neighbours, then perturbed.

    Returns ``(anchor, R, t)``; the perturbation is uniform in a ball of radius ``max_translation``
    and a rotation about a random axis by an angle up to ``max_rotation_deg`` (camera frame).
    """
    i = int(rng.integers(len(anchors)))
    a = anchors[i]
    if neighbour_ids.shape[1] > 0:
        b = anchors[int(neighbour_ids[i, rng.integers(neighbour_ids.shape[1])])]
        alpha = float(rng.uniform())
        centre = (1 - alpha) * a.centre + alpha * b.centre
        R = slerp_rotation(a.R, b.R, alpha)
    else:
        centre, R = a.centre.copy(), a.R.copy()
    R, t = perturb_pose(centre, R, rng, max_translation, max_rotation_deg)
    return a, R, t


def perturb_pose(centre: np.ndarray, R: np.ndarray, rng: np.random.Generator, max_translation: float,
                 max_rotation_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` of a pose moved uniformly in a ball of radius ``max_translation`` about ``centre``
    and turned about a random axis of the camera by an angle up to ``max_rotation_deg``."""
    radius = max_translation * float(rng.uniform()) ** (1.0 / 3.0)  # uniform in the ball
    centre = centre + radius * _random_unit_vector(rng)
    angle = math.radians(max_rotation_deg) * float(rng.uniform())
    R_wc = R.T @ axis_angle_matrix(_random_unit_vector(rng), angle)  # perturb about the camera's own axes
    R = R_wc.T
    return R, -R @ centre


def neighbour_table(anchors: list[View], k: int, rotation_weight: float) -> np.ndarray:
    """Indices (len(anchors), k') of each anchor's nearest other anchors in pose space."""
    k = min(k, len(anchors) - 1)
    if k <= 0:
        return np.zeros((len(anchors), 0), dtype=np.int64)
    D = pose_distances(anchors, rotation_weight)
    np.fill_diagonal(D, np.inf)
    return np.argsort(D, axis=1, kind="stable")[:, :k]


def _accept(propose, count: int, constraints: ViewConstraints, max_tries: int, first_index: int, label: str,
            progress: bool) -> tuple[list[View], int, Counter]:
    """Rejection sampling: ``propose()`` gives ``(anchor, R, t)`` (the anchor lends its camera)
    until ``count`` views pass ``constraints`` or ``max_tries`` are spent; returns the accepted
    views, the tries and the rejections by reason."""
    accepted: list[View] = []
    reasons: Counter = Counter()
    bar = progress_bar(count, label, progress)
    tries = 0
    while len(accepted) < count and tries < max_tries:
        tries += 1
        anchor, R, t = propose()
        view = View(NOVEL_NAME_FORMAT.format(first_index + len(accepted)), anchor.camera, R, t,
                    camera_id=anchor.camera_id, kind="novel")
        reason = constraints.rejection(view)
        if reason is None:
            accepted.append(view)
            bar.update(1)
        else:
            reasons[reason] += 1
    bar.close()
    return accepted, tries, reasons


def _reasons(reasons: Counter) -> str:
    return ", ".join(f"{n} {r}" for r, n in reasons.most_common())


def sample_poses(anchors: list[View], count: int, constraints: ViewConstraints, rng: np.random.Generator, *,
                 neighbours: int, rotation_weight: float, max_translation: float, max_rotation_deg: float,
                 max_tries: int, first_index: int = 0, source: str = "", progress: bool = False) -> list[View]:
    """Up to ``count`` accepted novel views (rejection sampling); raises when none is accepted."""
    table = neighbour_table(anchors, neighbours, rotation_weight)
    accepted, tries, reasons = _accept(lambda: propose_pose(anchors, table, rng, max_translation, max_rotation_deg),
                                       count, constraints, max_tries, first_index, "sampling novel views", progress)
    if not accepted:
        lo, hi = np.round(constraints.box_min, 3).tolist(), np.round(constraints.box_max, 3).tolist()
        raise InputError(source or "bounds", f"the bounds admit no novel view: all {tries} candidate poses "
                         f"were rejected ({_reasons(reasons)}); box {lo} .. {hi}, min distance "
                         f"{constraints.min_distance}, min coverage {constraints.min_coverage}")
    return accepted


# ---------------------------------------------------------------- gap sampling

def _path_steps(anchors: list[View], rotation_weight: float) -> np.ndarray:
    """Pose distances of the consecutive steps ``i -> i + 1`` of the anchors' path (capture order)."""
    C, Q = _centres_quats(anchors)
    return _pose_distance(np.linalg.norm(np.diff(C, axis=0), axis=1), np.sum(Q[:-1] * Q[1:], axis=1),
                          rotation_weight)


def path_gaps(anchors: list[View], gap_factor: float, rotation_weight: float) -> tuple[np.ndarray, np.ndarray]:
    """The gaps of the anchors' path: ``(i, length)`` arrays, one entry per step ``i -> i + 1``
    (capture order) whose pose distance exceeds ``gap_factor`` times the median step."""
    if len(anchors) < 2:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    step = _path_steps(anchors, rotation_weight)
    median = float(np.median(step))
    idx = np.flatnonzero(step > gap_factor * median) if median > 0 else np.flatnonzero(step > 0)
    return idx, step[idx]


def choose_strategy(anchors: list[View], gap_factor: float, rotation_weight: float,
                    with_model: bool = True) -> tuple[str, str]:
    """``novel.strategy = "auto"``: the strategy for these anchors and why, in a line. Without a
    Gaussian model (``with_model`` false) Fisher cannot run, and a sparse set is judged as a path."""
    if len(anchors) < AUTO_SPARSE_ANCHORS and with_model:
        return "fisher", f"{len(anchors)} anchors, a sparse set (under {AUTO_SPARSE_ANCHORS})"
    total = float(_path_steps(anchors, rotation_weight).sum()) if len(anchors) > 1 else 0.0
    idx, length = path_gaps(anchors, gap_factor, rotation_weight)
    share = float(length.sum()) / total if total > 0 else 0.0
    if share >= AUTO_GAP_SHARE:
        return "gaps", (f"{len(anchors)} anchors whose path has {idx.size} gaps, {100 * share:.0f} % of its "
                        f"length (at least {100 * AUTO_GAP_SHARE:.0f} %)")
    return "neighbourhood", (f"{len(anchors)} anchors on a path without gaps to fill ({100 * share:.0f} % of its "
                             f"length in gaps, under {100 * AUTO_GAP_SHARE:.0f} %)")


def resolve_strategy(settings: SamplingSettings, anchors: list[View],
                     with_model: bool) -> tuple[SamplingSettings, str]:
    """``settings`` with ``"auto"`` replaced by :func:`choose_strategy`'s pick, and why (empty for
    any other strategy, which comes back as it is)."""
    if settings.strategy != "auto":
        return settings, ""
    strategy, why = choose_strategy(anchors, settings.gap_factor, settings.rotation_weight, with_model)
    return replace(settings, strategy=strategy), why


def sample_gap_poses(anchors: list[View], count: int, constraints: ViewConstraints, rng: np.random.Generator, *,
                     gap_factor: float, rotation_weight: float, max_translation: float, max_rotation_deg: float,
                     max_tries: int, first_index: int = 0, source: str = "", progress: bool = False) -> list[View]:
    """Up to ``count`` accepted novel views inside the gaps of the anchors' path.

    Each candidate picks a gap with probability proportional to its length, a point a uniform
    random fraction of the way across it (centre lerp, rotation slerp between the anchors either
    side), then a perturbation of at most ``GAP_PERTURBATION`` x the gap's centre distance (capped
    by ``max_translation``) and ``GAP_PERTURBATION`` x ``max_rotation_deg``. Raises when the path has
    no gap or no candidate is accepted.
    """
    idx, length = path_gaps(anchors, gap_factor, rotation_weight)
    if idx.size == 0:
        raise InputError(source or "anchors", f"novel.strategy = 'gaps': the path of the {len(anchors)} anchors has no "
                         f"step longer than {gap_factor:g} x its median step (no gap to fill); "
                         "use 'neighbourhood' or a smaller novel.gap_factor")
    p = length / length.sum()

    def propose():
        i = int(idx[rng.choice(idx.size, p=p)])
        a, b = anchors[i], anchors[i + 1]
        alpha = float(rng.uniform())
        centre = (1 - alpha) * a.centre + alpha * b.centre
        R = slerp_rotation(a.R, b.R, alpha)
        span = float(np.linalg.norm(b.centre - a.centre))
        R, t = perturb_pose(centre, R, rng, min(max_translation, GAP_PERTURBATION * span),
                            GAP_PERTURBATION * max_rotation_deg)
        return (a if alpha < 0.5 else b), R, t

    accepted, tries, reasons = _accept(propose, count, constraints, max_tries, first_index,
                                       "sampling novel views in the gaps", progress)
    if not accepted:
        raise InputError(source or "bounds", f"the gaps admit no novel view: all {tries} candidate poses in the "
                         f"{idx.size} gaps were rejected ({_reasons(reasons)})")
    return accepted


# ---------------------------------------------------------------- entry point

def sample_novel_views(capture: Capture, settings: SamplingSettings, *, anchors: list[View] | None = None,
                       keep: list[View] = (), model=None, render_fn=None, progress: bool = False) -> list[View]:
    """New views (``kind="novel"``) for ``capture``: ``settings.count`` minus ``len(keep)`` of them.

    ``anchors``: the pose set to sample around (default: the capture's mapping views).
    ``keep``: novel views that stay (e.g. cameras an artist locked); Fisher counts their
    information as already gathered, and new names do not collide with theirs.
    ``model``: a Gaussian model; needed by ``"fisher"``, and when given the geometry constraints
    use its rendered depth and opacity instead of the sparse points.
    Raises :class:`InputError` (and returns nothing) for zero anchors, Fisher without a model, or
    bounds that admit no view.
    """
    settings.validate()
    source = capture.source or "capture"
    if anchors is None:
        anchors = capture.views_of_kind("mapping")
    anchors = list(anchors)
    if not anchors:
        raise InputError(source, "has no mapping cameras to sample novel views around")
    settings = resolve_strategy(settings, anchors, model is not None)[0]
    if settings.strategy == "fisher" and model is None:
        raise InputError(source, "Fisher sampling needs a Gaussian model: train or load one first")
    wanted = settings.count - len(keep)
    if wanted <= 0:
        return []
    rng = np.random.default_rng(settings.seed)
    constraints = make_constraints(capture, anchors, settings, model, render_fn)
    first = _next_free_index(keep)
    common = dict(neighbours=settings.neighbours, rotation_weight=settings.rotation_weight, source=source)

    def in_gaps(count, first_index, rng):
        return sample_gap_poses(anchors, count, constraints, rng, gap_factor=settings.gap_factor,
                                rotation_weight=settings.rotation_weight, max_translation=settings.max_translation,
                                max_rotation_deg=settings.max_rotation_deg,
                                max_tries=count * settings.max_tries_per_view, first_index=first_index,
                                source=source, progress=progress)

    def around(count, first_index, rng):
        return sample_poses(anchors, count, constraints, rng, max_translation=settings.max_translation,
                            max_rotation_deg=settings.max_rotation_deg,
                            max_tries=count * settings.max_tries_per_view, first_index=first_index,
                            progress=progress, **common)

    if settings.strategy == "gaps":
        return in_gaps(wanted, first, rng)
    if settings.strategy == "neighbourhood":
        return around(wanted, first, rng)
    if settings.strategy == "gaps+neighbourhood":
        # each half draws from its own generator of the same seed: it is the set its strategy alone gives
        gaps = in_gaps((wanted + 1) // 2, first, rng)
        if wanted - len(gaps) <= 0:
            return gaps
        return gaps + around(wanted - len(gaps), _next_free_index(list(keep) + gaps),
                             np.random.default_rng(settings.seed))
    from .fisher import select_next_best_views

    n_candidates = max(settings.candidates, wanted)
    candidates = sample_poses(anchors, n_candidates, constraints, rng,
                              max_translation=settings.max_translation * settings.candidate_spread,
                              max_rotation_deg=settings.max_rotation_deg * settings.candidate_spread,
                              max_tries=n_candidates * settings.max_tries_per_view, progress=progress, **common)
    picked = select_next_best_views(model, capture.views_of_kind("mapping") + list(keep), candidates, wanted,
                                    render_fn=render_fn, long_side=settings.fisher_resolution,
                                    probes=settings.fisher_probes, lam=settings.fisher_lambda,
                                    seed=settings.seed, progress=progress)
    return [replace(candidates[i], name=NOVEL_NAME_FORMAT.format(first + n)) for n, i in enumerate(picked)]


def _next_free_index(views) -> int:
    taken = [-1]
    for v in views:
        head, _, tail = v.name.rpartition("_")
        if head == "novel" and tail.isdigit():
            taken.append(int(tail))
    return max(taken) + 1


# ---------------------------------------------------------------- coverage

def frustum_counts(points: np.ndarray, views: list[View], near: float = 1e-6) -> np.ndarray:
    """Per point, how many of ``views`` have it in front (depth > ``near``) and inside the image."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    counts = np.zeros(len(points), dtype=np.int32)
    for v in views:
        uv, z = project_points(v.camera, v.R, v.t, points)
        with np.errstate(invalid="ignore"):
            inside = (z > near) & (uv[:, 0] >= 0) & (uv[:, 0] < v.camera.width) & (uv[:, 1] >= 0) \
                & (uv[:, 1] < v.camera.height)
        counts += inside.astype(np.int32)
    return counts


# ---------------------------------------------------------------- background job

def write_fisher_job_input(path, capture, settings, keep=()) -> None:
    """The input file of a ``run_job`` call: mapping views, sparse points, kept views, settings."""
    import dataclasses

    from ..workspace.job import write_job_json

    write_job_json(path, {"source": capture.source, "views": views_to_json(capture.views_of_kind("mapping")),
                          "points": np.asarray(capture.points, float).reshape(-1, 3).tolist(),
                          "keep": views_to_json(list(keep)), "settings": dataclasses.asdict(settings)})


def run_fisher_job(params: dict, reporter) -> dict:
    """Job kind for :mod:`pipeline.workspace.job`: Fisher sampling in a background process.

    ``params``: ``input`` (from :func:`write_fisher_job_input`), ``model`` (Gaussian .ply) and
    ``output`` (JSON list of the picked novel views, written atomically).
    """
    import json
    from pathlib import Path

    import torch

    from ..core.capture import Capture
    from ..core.errors import InputError
    from ..gaussians.model import read_ply
    from ..workspace.job import write_job_json

    torch.set_num_threads(max(1, min(torch.get_num_threads(), 8)))
    data = json.loads(Path(params["input"]).read_text())
    model_path = params.get("model")
    if not model_path or not Path(model_path).is_file():
        raise InputError(model_path or "model", "Fisher sampling needs a Gaussian model (.ply): no such file")
    capture = Capture(views=views_from_json(data["views"]), points=np.asarray(data["points"], float).reshape(-1, 3),
                      source=data.get("source", ""))
    settings = SamplingSettings(**data["settings"])
    reporter.log(f"Fisher sampling: {settings.count} views from {settings.candidates} candidates")
    views = sample_novel_views(capture, settings, keep=views_from_json(data["keep"]), model=read_ply(model_path),
                               progress=lambda step, total: reporter.progress(step, total))
    write_job_json(params["output"], views_to_json(views))
    return {"status": "finished", "output": str(params["output"]), "count": len(views)}
