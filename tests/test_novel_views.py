"""Novel pose sampling (bpy-free): determinism, interpolation, perturbation bounds, constraints, bad input.

Real data: 7-Scenes redkitchen poses (mapping poses) with a sparse point cloud back-projected from
its depth frames, and the maupertuis COLMAP model read by pycolmap.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from PIL import Image

from pipeline.core.camera import PinholeCamera, look_at_pose, pose_from_camera_to_world, rotation_angle_deg
from pipeline.core.capture import Capture, View
from pipeline.core.errors import InputError
from pipeline.views.sampling import (
    SamplingSettings,
    frustum_counts,
    neighbour_table,
    sample_novel_views,
    slerp_rotation,
    sparse_geometry,
)

KITCHEN_CAM = PinholeCamera(640, 480, 585.0, 585.0, 320.0, 240.0)


def kitchen_capture(folder, frames=range(0, 120, 4), depth_frames=range(0, 120, 20), stride=16) -> Capture:
    """Mapping views from the 7-Scenes poses and sparse points back-projected from a few depth maps."""
    views, points = [], []
    for f in frames:
        M = np.loadtxt(folder / f"frame-{f:06d}.pose.txt")
        u, _, vt = np.linalg.svd(M[:3, :3])  # 7-Scenes rotations are orthonormal to ~1e-4 only
        M[:3, :3] = u @ vt
        R, t = pose_from_camera_to_world(M)
        views.append(View(f"frame-{f:06d}", KITCHEN_CAM, R, t, image_path=f"frame-{f:06d}.color.jpg", camera_id=1))
    for f in depth_frames:
        d = np.asarray(Image.open(folder / f"frame-{f:06d}.depth.png"), dtype=np.float64)[::stride, ::stride]
        v, u = np.mgrid[0:480:stride, 0:640:stride]
        ok = (d > 0) & (d < 65535)
        z = d[ok] / 1000.0
        x = (u[ok] + 0.5 - KITCHEN_CAM.cx) / KITCHEN_CAM.fx * z
        y = (v[ok] + 0.5 - KITCHEN_CAM.cy) / KITCHEN_CAM.fy * z
        M = np.loadtxt(folder / f"frame-{f:06d}.pose.txt")
        points.append(np.stack([x, y, z], 1) @ M[:3, :3].T + M[:3, 3])
    return Capture(views=views, points=np.concatenate(points), source=str(folder))


@pytest.fixture(scope="module")
def kitchen(redkitchen):
    return kitchen_capture(redkitchen)


def poses(views):
    return np.array([np.concatenate([v.R.ravel(), v.t]) for v in views])


def test_slerp_halves_the_angle_and_hits_both_ends():
    Ra, _ = look_at_pose([0, 0, 0], [1, 0, 0])
    Rb, _ = look_at_pose([0, 0, 0], [0, 1, 0.3])
    full = rotation_angle_deg(Ra, Rb)
    mid = slerp_rotation(Ra, Rb, 0.5)
    assert rotation_angle_deg(Ra, mid) == pytest.approx(full / 2, abs=1e-6)
    assert rotation_angle_deg(mid, Rb) == pytest.approx(full / 2, abs=1e-6)
    assert rotation_angle_deg(slerp_rotation(Ra, Rb, 0.0), Ra) < 1e-5
    assert rotation_angle_deg(slerp_rotation(Ra, Rb, 1.0), Rb) < 1e-5


def test_same_seed_same_poses_other_seed_other_poses(kitchen):
    s = SamplingSettings(count=12, seed=7)
    a = sample_novel_views(kitchen, s)
    b = sample_novel_views(kitchen, s)
    c = sample_novel_views(kitchen, SamplingSettings(count=12, seed=8))
    assert len(a) == 12 and all(v.kind == "novel" for v in a)
    assert [v.name for v in a] == [f"novel_{i:05d}" for i in range(12)]
    np.testing.assert_array_equal(poses(a), poses(b))
    assert np.abs(poses(a) - poses(c)).max() > 1e-3


def test_unperturbed_samples_lie_between_pose_neighbours(kitchen):
    """Without perturbation each pose is lerp/slerp between an anchor and one of its k nearest neighbours."""
    s = SamplingSettings(count=15, seed=1, neighbours=3, max_translation=0.0, max_rotation_deg=0.0,
                         min_distance=0.0, min_coverage=0.0)
    anchors = kitchen.views
    table = neighbour_table(anchors, 3, s.rotation_weight)
    for v in sample_novel_views(kitchen, s):
        best = math.inf
        for i in range(len(anchors)):
            for j in table[i]:
                a, b = anchors[i].centre, anchors[j].centre
                alpha = float(np.clip((v.centre - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1))
                off = np.linalg.norm(a + alpha * (b - a) - v.centre)
                rot = rotation_angle_deg(slerp_rotation(anchors[i].R, anchors[j].R, alpha), v.R)
                best = min(best, off + rot)
        assert best < 1e-5, f"{v.name} is not on a neighbour segment ({best})"


def test_perturbation_stays_within_bounds(kitchen):
    s = SamplingSettings(count=30, seed=3, neighbours=0, max_translation=0.05, max_rotation_deg=4.0,
                         min_distance=0.0, min_coverage=0.0)
    novel = sample_novel_views(kitchen, s)
    for v in novel:  # some anchor is within both bounds
        assert any(np.linalg.norm(v.centre - a.centre) <= 0.05 + 1e-9 and rotation_angle_deg(v.R, a.R) <= 4.0 + 1e-6
                   for a in kitchen.views), v.name
    # and it does perturb: not just copies of the anchors
    assert np.median([min(np.linalg.norm(v.centre - a.centre) for a in kitchen.views) for v in novel]) > 0.01


def test_constraints_hold_for_every_sampled_view(kitchen):
    s = SamplingSettings(count=25, seed=0, max_translation=0.3, max_rotation_deg=25, margin=0.1,
                         min_distance=0.6, min_coverage=0.4)
    novel = sample_novel_views(kitchen, s)
    assert len(novel) == 25
    C = kitchen.centres
    lo, hi = C.min(0) - 0.1, C.max(0) + 0.1
    for v in novel:
        assert np.all(v.centre >= lo) and np.all(v.centre <= hi)
        nearest, coverage = sparse_geometry(kitchen.points, v)
        assert nearest >= 0.6 and coverage >= 0.4
    # The constraints are active: the same sampler without them yields violating poses.
    free = sample_novel_views(kitchen, SamplingSettings(count=25, seed=0, max_translation=0.3, max_rotation_deg=25,
                                                        margin=10, min_distance=0, min_coverage=0))
    geo = [sparse_geometry(kitchen.points, v) for v in free]
    assert any(n < 0.6 or c < 0.4 for n, c in geo) or any(np.any(v.centre < lo) | np.any(v.centre > hi) for v in free)


def test_user_box_and_user_pose_set(kitchen):
    route = kitchen.views[:5]  # e.g. a planned route: only sample around these poses
    lo, hi = route[0].centre - 0.05, route[0].centre + 0.4
    s = SamplingSettings(count=10, seed=2, box_min=tuple(lo), box_max=tuple(hi), min_distance=0, min_coverage=0)
    novel = sample_novel_views(kitchen, s, anchors=route)
    for v in novel:
        assert np.all(v.centre >= lo) and np.all(v.centre <= hi)
        assert min(segment_distance(v.centre, a.centre, b.centre) for a in route for b in route) \
            <= s.max_translation + 1e-9  # sampled around the route, not around the other mapping poses


def segment_distance(p, a, b):
    ab = b - a
    alpha = 0.0 if ab @ ab == 0 else float(np.clip((p - a) @ ab / (ab @ ab), 0, 1))
    return float(np.linalg.norm(a + alpha * ab - p))


def test_kept_views_reduce_the_count_and_keep_their_names(kitchen):
    s = SamplingSettings(count=6, seed=0)
    first = sample_novel_views(kitchen, s)
    keep = [first[1], first[4]]
    more = sample_novel_views(kitchen, s, keep=keep)
    assert len(more) == 4
    assert not {v.name for v in more} & {v.name for v in keep}
    assert sample_novel_views(kitchen, SamplingSettings(count=2), keep=keep) == []


def test_maupertuis_colmap_model(maupertuis):
    pycolmap = pytest.importorskip("pycolmap")
    rec = pycolmap.Reconstruction(str(maupertuis / "reconstruction"))
    views = []
    for image in rec.images.values():
        cam = rec.cameras[image.camera_id]
        f, cx, cy = cam.params
        pose = image.cam_from_world()
        views.append(View(image.name, PinholeCamera(cam.width, cam.height, f, f, cx, cy), pose.rotation.matrix(),
                          pose.translation, camera_id=image.camera_id))
    pts = np.array([p.xyz for p in rec.points3D.values()])
    cap = Capture(views=views, points=pts, source=str(maupertuis / "reconstruction"))
    novel = sample_novel_views(cap, SamplingSettings(count=8, seed=0, max_translation=0.5, min_distance=1.0,
                                                     min_coverage=0.2, margin=0.5))
    assert len(novel) == 8
    for v in novel:
        nearest, coverage = sparse_geometry(pts, v)
        assert nearest >= 1.0 and coverage >= 0.2
        assert v.camera == views[0].camera


# ---------------------------------------------------------------- bad input

def test_zero_mapping_cameras_is_a_clear_error(kitchen):
    empty = Capture(views=[View("q", KITCHEN_CAM, np.eye(3), np.zeros(3), kind="query")], points=kitchen.points,
                    source="/data/empty_model")
    with pytest.raises(InputError, match=r"/data/empty_model: has no mapping cameras"):
        sample_novel_views(empty, SamplingSettings(count=3))


def test_fisher_without_a_model_is_a_clear_error(kitchen):
    with pytest.raises(InputError, match="Fisher sampling needs a Gaussian model"):
        sample_novel_views(kitchen, SamplingSettings(strategy="fisher", count=3))


def test_bounds_that_admit_no_view_are_a_clear_error(kitchen):
    far = kitchen.centres.max(0) + 50.0
    with pytest.raises(InputError, match=r"bounds admit no novel view: all 60 candidate poses were rejected \(60 outside"):
        sample_novel_views(kitchen, SamplingSettings(count=3, box_min=tuple(far), box_max=tuple(far + 1),
                                                     max_tries_per_view=20))
    with pytest.raises(InputError, match="too close to geometry"):
        sample_novel_views(kitchen, SamplingSettings(count=3, min_distance=100.0, max_tries_per_view=10))


def _segment_distance(p, a, b):
    ab = b - a
    s = np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + s * ab)))


def test_gap_views_fill_the_hole_in_the_path_that_neighbourhood_views_miss(redkitchen):
    """A redkitchen path with frames 44-64 cut out: 'gaps' puts every view across the jump
    40 -> 68, within GAP_PERTURBATION x its length of the segment, and nearer the left-out
    frames (where queries of such a capture would be) than neighbourhood views get."""
    from pipeline.views.sampling import GAP_PERTURBATION, path_gaps

    frames = [f for f in range(0, 120, 4) if not 44 <= f <= 64]
    cap = kitchen_capture(redkitchen, frames=frames)
    idx, _ = path_gaps(cap.views, 3.0, 0.5)
    a, b = cap.views[frames.index(40)], cap.views[frames.index(68)]
    assert idx.tolist() == [frames.index(40)]  # the one gap, and not the ordinary 4-frame steps
    gaps = sample_novel_views(cap, SamplingSettings(strategy="gaps", count=12, seed=2))
    assert len(gaps) == 12 and [v.name for v in gaps] == [f"novel_{i:05d}" for i in range(12)]
    span = float(np.linalg.norm(b.centre - a.centre))
    assert max(_segment_distance(v.centre, a.centre, b.centre) for v in gaps) <= GAP_PERTURBATION * span + 1e-9
    hood = sample_novel_views(cap, SamplingSettings(count=12, seed=2))
    held_out = kitchen_capture(redkitchen, frames=range(48, 64, 4), depth_frames=(48,)).views
    def nearest(views):
        return np.median([min(np.linalg.norm(q.centre - v.centre) for v in views) for q in held_out])
    assert nearest(gaps) < 0.5 * nearest(hood)
    again = sample_novel_views(cap, SamplingSettings(strategy="gaps", count=12, seed=2))
    np.testing.assert_array_equal(poses(gaps), poses(again))


def test_gaps_on_a_path_without_gaps_is_a_clear_error(kitchen):
    even = Capture(views=[View(f"v{i}", KITCHEN_CAM, np.eye(3), np.array([0.05 * i, 0.0, 0.0])) for i in range(6)],
                   points=kitchen.points, source="/data/even_path")
    with pytest.raises(InputError, match=r"/data/even_path: novel.strategy = 'gaps': the path of the 6 anchors has "
                                         r"no step longer than 3 x its median step"):
        sample_novel_views(even, SamplingSettings(strategy="gaps", count=3))
    with pytest.raises(InputError, match=r"novel\.gap_factor: expected a number > 1, got 1\.0"):
        SamplingSettings(strategy="gaps", gap_factor=1.0).validate()


def test_bad_settings_are_rejected():
    with pytest.raises(InputError, match=r"novel\.strategy: must be one of auto, neighbourhood, gaps"):
        SamplingSettings(strategy="random").validate()
    with pytest.raises(InputError, match="box_min .* exceeds box_max"):
        SamplingSettings(box_min=(0, 0, 1), box_max=(1, 1, 0)).validate()


# ---------------------------------------------------------------- coverage counts

def test_frustum_counts_need_front_and_inside():
    cam = PinholeCamera(64, 48, 50.0, 50.0, 32.0, 24.0)
    R, t = look_at_pose([0, 0, 0], [0, 0, 1], up=(0, -1, 0))  # looks down +Z
    R2, t2 = look_at_pose([0, 0, 0], [0, 0, -1], up=(0, -1, 0))  # looks down -Z
    pts = np.array([[0, 0, 2.0], [0, 0, -2.0], [10, 0, 1.0], [0.1, 0.1, 5.0]])
    counts = frustum_counts(pts, [View("a", cam, R, t), View("b", cam, R2, t2), View("c", cam, R, t)])
    np.testing.assert_array_equal(counts, [2, 1, 0, 2])


def test_gaps_plus_neighbourhood_is_the_union_of_both_strategies(redkitchen):
    """'gaps+neighbourhood' gives the first half (rounded up) as 'gaps' alone gives it for that
    count and seed, the rest as 'neighbourhood' alone, named on without a collision."""
    frames = [f for f in range(0, 120, 4) if not 44 <= f <= 64]
    cap = kitchen_capture(redkitchen, frames=frames)
    mix = sample_novel_views(cap, SamplingSettings(strategy="gaps+neighbourhood", count=7, seed=3))
    gaps = sample_novel_views(cap, SamplingSettings(strategy="gaps", count=4, seed=3))
    hood = sample_novel_views(cap, SamplingSettings(strategy="neighbourhood", count=3, seed=3))
    assert [v.name for v in mix] == [f"novel_{i:05d}" for i in range(7)]
    np.testing.assert_array_equal(poses(mix), poses(gaps + hood))
    assert SamplingSettings(strategy="gaps+neighbourhood").validate() is None
