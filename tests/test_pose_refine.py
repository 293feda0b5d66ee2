"""Test-time pose refinement (pipeline/scr/pose_refine.py, evaluate.refine = "render").

The scene is the inside of a textured box, rendered exactly (image and depth) by a ray caster in
this file, in COLMAP's pixel convention: a query pose perturbed by a known offset must come back.
Then the pipeline's own parts: the CPU Gaussian renderer's depth with the warp of "mapping photos"
as the reference view; the accept / reject rule; bad inputs keep the SCR pose with a reason; the
evaluate stage's files and the report's table with both poses.
"""
from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest

from pipeline.core.camera import PinholeCamera, look_at_pose
from pipeline.core.capture import View
from pipeline.core.errors import ConfigError, InputError
from pipeline.scr.pose_refine import (GaussianReference, ReferenceImage, RefineMeta, RefineSettings, XFeatMatcher,
                                      lift_keypoints, pose_shift, refine_pose, working_camera)

CAM = PinholeCamera(320, 240, 260.0, 262.0, 161.3, 119.1)
EYE, TARGET = np.array([0.3, -0.5, 1.2]), np.array([1.0, 2.0, 1.0])
SMALL = dict(height=240)  # the working height of every test: the query's own


def _texture(seed=0, n=512):
    rng = np.random.default_rng(seed)
    tex = np.zeros((n, n), np.float32)
    for cells, w in ((8, 0.5), (32, 0.3), (128, 0.2)):  # blobs of 50, 12 and 3 cm
        small = rng.random((cells, cells)).astype(np.float32)
        tex += w * cv2.resize(np.tile(small, (3, 3)), (3 * n, 3 * n), interpolation=cv2.INTER_CUBIC)[n:2 * n, n:2 * n]
    return np.clip(tex, 0, 1)


class BoxRoom:
    """The inside of an axis-aligned box with a periodic texture on each wall: exact image and
    camera-z depth at any COLMAP pose (pixel (i, j) is the ray through (j + 0.5, i + 0.5))."""

    def __init__(self, lo=(-2, -2, 0), hi=(2, 2, 2.5), texels_per_m=128, seed=0):
        self.lo, self.hi = np.array(lo, float), np.array(hi, float)
        self.tex = _texture(seed)
        self.s = texels_per_m

    def render(self, cam, R, t):
        u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
        dc = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1).reshape(-1, 3)
        dw = dc @ R  # R^T d: world directions, camera z = 1
        C = -R.T @ t
        with np.errstate(divide="ignore"):
            s = np.where(dw > 0, (self.hi - C) / dw, (self.lo - C) / dw)
        s[~np.isfinite(s)] = np.inf
        axis = np.argmin(s, 1)
        z = s[np.arange(len(s)), axis]
        X = C + z[:, None] * dw
        img = self._lookup(X, axis, (dw[np.arange(len(dw)), axis] > 0).astype(float))
        shape = (cam.height, cam.width)
        return np.repeat(img.reshape(*shape, 1), 3, 2), z.reshape(shape).astype(np.float32)

    def colour_at(self, X):
        d_lo, d_hi = np.abs(X - self.lo), np.abs(X - self.hi)
        axis = np.argmin(np.minimum(d_lo, d_hi), 1)
        i = np.arange(len(X))
        return self._lookup(X, axis, (d_hi[i, axis] < d_lo[i, axis]).astype(float))

    def _lookup(self, X, axis, side_all):
        img = np.zeros(len(X), np.float32)
        n, T = self.tex.shape[0], self.tex
        for a in range(3):
            m = axis == a
            p, q = [X[m, b] for b in range(3) if b != a]
            side = side_all[m]
            x = p * self.s + 97 * a + 41 * side - 0.5  # another patch of the texture on each wall
            y = q * self.s + 53 * a + 13 * side - 0.5
            x0, y0 = np.floor(x), np.floor(y)
            fx, fy = x - x0, y - y0
            x0, y0 = x0.astype(int) % n, y0.astype(int) % n
            x1, y1 = (x0 + 1) % n, (y0 + 1) % n
            img[m] = ((1 - fx) * (1 - fy) * T[y0, x0] + fx * (1 - fy) * T[y0, x1]
                      + (1 - fx) * fy * T[y1, x0] + fx * fy * T[y1, x1])
        return img

    def reference(self, cam, R, t):
        return ReferenceImage(*self.render(cam, R, t))


def box_gaussians(room, spacing=0.04):
    """Flat Gaussians on the walls the test camera faces, coloured by the texture where they sit."""
    from pipeline.gaussians.model import GaussianArrays, GaussianModel, rgb_to_sh_dc

    means, scales = [], []
    for a in range(3):
        others = [b for b in range(3) if b != a]
        P, Q = np.meshgrid(*[np.arange(room.lo[b] + spacing / 2, room.hi[b], spacing) for b in others])
        for wall in (room.lo[a], room.hi[a]):
            X = np.zeros((P.size, 3))
            X[:, others[0]], X[:, others[1]], X[:, a] = P.ravel(), Q.ravel(), wall
            s = np.full((P.size, 3), 0.7 * spacing)
            s[:, a] = 0.002
            means.append(X)
            scales.append(s)
    X, S = np.concatenate(means), np.concatenate(scales)
    keep = X[:, 1] > -0.5  # the walls in front of the camera
    X, S = X[keep], S[keep]
    N = len(X)
    quats = np.zeros((N, 4), np.float32)
    quats[:, 0] = 1
    sh = rgb_to_sh_dc(np.repeat(room.colour_at(X)[:, None], 3, 1))[:, None, :].astype(np.float32)
    return GaussianModel.from_arrays(GaussianArrays(X.astype(np.float32), quats, np.log(S).astype(np.float32),
                                                    np.full(N, 4.0, np.float32), sh))


def _perturbed(R, t, cm=(4.0, -2.0, 3.0), deg=1.5, axis=(0.3, 1.0, -0.2)):
    ax = np.asarray(axis, float)
    dR = cv2.Rodrigues(np.radians(deg) * ax / np.linalg.norm(ax))[0]
    C = -R.T @ t + np.asarray(cm) / 100.0
    R1 = dR @ R
    return R1, -R1 @ C


@pytest.fixture(scope="module")
def room():
    return BoxRoom()


@pytest.fixture(scope="module")
def matcher():
    import torch

    torch.set_num_threads(2)
    return XFeatMatcher()


@pytest.fixture(scope="module")
def scene(room):
    R, t = look_at_pose(EYE, TARGET)
    query, _ = room.render(CAM, R, t)
    return R, t, query, _perturbed(R, t)


# ---------------------------------------------------------------- an exact answer


def test_a_perturbed_pose_comes_back_in_an_exact_scene(room, matcher, scene):
    R, t, query, (R1, t1) = scene
    start_m, start_deg = pose_shift(R1, t1, R, t)
    assert start_m == pytest.approx(0.0539, abs=1e-3) and start_deg == pytest.approx(1.5, abs=1e-6)
    (Ra, ta), one = refine_pose(query, CAM, (R1, t1), room.reference, RefineSettings(passes=1, **SMALL), matcher)
    m1, d1 = pose_shift(Ra, ta, R, t)
    assert one.accepted and one.reason == "accepted" and one.passes == 1
    assert one.inliers > 500 and one.matches >= one.lifted >= one.inliers
    assert m1 < 0.01 and d1 < 0.25  # 5.4 cm / 1.5 deg -> measured 0.48 cm / 0.11 deg
    (Rb, tb), three = refine_pose(query, CAM, (R1, t1), room.reference, RefineSettings(passes=3, **SMALL), matcher)
    m3, d3 = pose_shift(Rb, tb, R, t)
    assert three.passes == 3 and len(three.tries) == 3
    assert m3 < 0.003 and d3 < 0.06  # measured 0.16 cm / 0.036 deg: each pass starts nearer
    assert three.shift_m == pytest.approx(pose_shift(Rb, tb, R1, t1)[0])
    assert three.seconds > 0
    # from the true pose it stays there: no bias of half a pixel anywhere (COLMAP pixel centres)
    (Rc, tc), _ = refine_pose(query, CAM, (R, t), room.reference, RefineSettings(passes=1, **SMALL), matcher)
    assert pose_shift(Rc, tc, R, t)[0] < 0.001  # measured 0.03 cm


def test_a_query_larger_than_the_working_size_refines_at_it(room, matcher, scene):
    R, t, _, (R1, t1) = scene
    big = CAM.scaled(640, 480)
    query, _ = room.render(big, R, t)
    seen = []

    def reference(cam, R_, t_):
        seen.append((cam.width, cam.height))
        return room.reference(cam, R_, t_)

    (Ra, ta), meta = refine_pose(query, big, (R1, t1), reference, RefineSettings(passes=1, **SMALL), matcher)
    assert seen == [(288, 224)]  # 240 rows down to XFeat's multiple of 32, the width to the nearest at that aspect
    assert meta.accepted and pose_shift(Ra, ta, R, t)[0] < 0.01
    small = working_camera(PinholeCamera(100, 20, 80, 80, 50, 10), 480)
    assert (small.width, small.height) == (160, 32)  # never below 32 rows, though the query has fewer


def test_the_warp_of_photos_through_the_gaussian_depth_is_the_reference(room, matcher, scene):
    """The evaluate stage's reference: the pipeline's CPU Gaussian renderer gives the depth (a
    Gaussian model of the box's walls), two "mapping photos" with their depth give the pixels."""
    from pipeline.views.refiner_base import ReferenceView

    R, t, query, (R1, t1) = scene
    model = box_gaussians(room)
    photos = []
    for i, off in enumerate(([0.15, 0.0, 0.05], [-0.15, 0.05, -0.05])):
        Rm, tm = look_at_pose(EYE + np.array(off), TARGET)
        image, depth = room.render(CAM, Rm, tm)
        photos.append(ReferenceView(f"m{i}", i, image, CAM, Rm, tm, depth))
    asked = []

    def references(R_, t_, k):
        asked.append(k)
        return photos[:k]

    reference = GaussianReference(model, references)
    (Ra, ta), meta = refine_pose(query, CAM, (R1, t1), reference, RefineSettings(passes=2, **SMALL), matcher)
    assert asked == [4, 4]  # the warp refiner's default k, once per pass
    assert meta.accepted and meta.passes == 2
    assert meta.tries[0]["warped_fraction"] > 0.9
    m, d = pose_shift(Ra, ta, R, t)
    assert m < 0.01 and d < 0.25  # measured 0.33 cm / 0.08 deg
    # (not asserted: with reference = "gaussian" this untrained model's render is off by about a pixel in
    # places, its opaque splats overlapping in depth order, and the pose comes back 6 cm off)


# ---------------------------------------------------------------- the accept / reject rule


def test_too_few_inliers_or_too_far_keeps_the_scr_pose_with_the_reason(room, matcher, scene):
    R, t, query, (R1, t1) = scene
    cases = [(dict(min_inliers=100_000), "too few inliers"),
             (dict(max_shift=0.005), "too far from the SCR pose (0.0"),  # it moves ~5 cm at ~1-2 m
             (dict(max_shift_deg=0.1), "deg > 0.1 deg")]  # and ~1.5 deg
    for options, reason in cases:
        (Ra, ta), meta = refine_pose(query, CAM, (R1, t1), room.reference, RefineSettings(**options, **SMALL), matcher)
        assert not meta.accepted and reason in meta.reason, (options, meta.reason)
        assert np.array_equal(Ra, R1) and np.array_equal(ta, t1)  # the SCR pose, untouched
        assert meta.passes == 0 and meta.shift_m == 0.0 and meta.inliers > 0


def test_a_rejected_later_pass_keeps_the_last_accepted_pose(room, matcher, scene):
    R, t, query, (R1, t1) = scene
    calls = []

    def reference(cam, R_, t_):
        calls.append(1)
        if len(calls) == 1:
            return room.reference(cam, R_, t_)
        return ReferenceImage(np.zeros((cam.height, cam.width, 3)), None)

    (Ra, ta), meta = refine_pose(query, CAM, (R1, t1), reference, RefineSettings(passes=3, **SMALL), matcher)
    assert len(calls) == 2
    assert meta.accepted and meta.passes == 1
    assert meta.reason == "accepted after 1 pass(es); pass 2: the reference view has no depth"
    assert pose_shift(Ra, ta, R, t)[0] < 0.01


# ---------------------------------------------------------------- bad inputs


def test_bad_inputs_keep_the_scr_pose_with_a_reason(room, matcher, scene):
    from pipeline.scr.localize import PoseEstimate

    R, t, query, (R1, t1) = scene
    image, depth = room.render(working_camera(CAM, 240), R1, t1)
    cases = [(lambda c, R_, t_: ReferenceImage(image, None), {}, "the reference view has no depth"),
             (lambda c, R_, t_: ReferenceImage(image, np.full_like(depth, np.nan)), {}, "has no depth"),
             (lambda c, R_, t_: (image, np.zeros_like(depth)), {}, "has no depth"),  # a plain (image, depth) pair
             (room.reference, dict(min_similarity=1.0), "no matches between the query and the reference view"),
             (lambda c, R_, t_: ReferenceImage(image, np.where(np.arange(depth.shape[1]) % 2, depth, 0)), {},
              "matches have a depth")]  # every other column without depth: no 3x3 neighbourhood is whole
    for fn, options, reason in cases:
        (Ra, ta), meta = refine_pose(query, CAM, (R1, t1), fn, RefineSettings(**options, **SMALL), matcher)
        assert not meta.accepted and reason in meta.reason, (reason, meta.reason)
        assert np.array_equal(Ra, R1) and np.array_equal(ta, t1)
    failed = PoseEstimate("q", R1, t1, 0, 0, 0.0, False)
    (Ra, ta), meta = refine_pose(query, CAM, failed, room.reference, RefineSettings(**SMALL), matcher)
    assert meta.reason == "no SCR pose to refine" and np.array_equal(Ra, R1)
    with pytest.raises(InputError, match="q7"):  # an image that is not the camera's size
        refine_pose(query[:200], CAM, (R1, t1), room.reference, RefineSettings(**SMALL), matcher, name="q7")
    with pytest.raises(InputError, match="depth has shape"):
        refine_pose(query, CAM, (R1, t1), lambda c, R_, t_: (image, depth[:10]), RefineSettings(**SMALL), matcher)


def test_lifting_drops_edges_and_holes_and_is_exact_elsewhere():
    cam = PinholeCamera(8, 6, 10.0, 10.0, 4.0, 3.0)
    depth = np.full((6, 8), 2.0, np.float32)
    depth[:, 5:] = 3.0  # a step at column 5
    depth[0, 0] = np.nan  # a hole
    R, t = look_at_pose(np.array([1.0, 0, 0]), np.array([1.0, 5.0, 0]))
    pts, kept = lift_keypoints(np.array([[2, 3], [4, 3], [5, 3], [1, 1], [6, 3]]), depth, cam, R, t, 0.05, 0.05)
    assert kept.tolist() == [True, False, False, False, True]
    Xc = np.array([(2.5 - 4) / 10 * 2, (3.5 - 3) / 10 * 2, 2.0])  # pixel (2, 3)'s centre at depth 2
    assert pts[0] == pytest.approx(R.T @ (Xc - t))


# ---------------------------------------------------------------- settings, stage, files


def test_settings_are_the_schemas_evaluate_keys():
    from pipeline.core.config import SCHEMA, build_config, validate_config
    from pipeline.stages.evaluate import dependencies

    s = RefineSettings()
    assert s.passes == SCHEMA["evaluate.refine_passes"].default and s.solver == SCHEMA["evaluate.ransac"].default
    assert RefineSettings.from_config({"refine_passes": 3, "ransac": "cv2"}) == RefineSettings(passes=3, solver="cv2")
    with pytest.raises(ConfigError, match="evaluate.refine_passes"):
        RefineSettings.from_config({"refine_passes": 4})
    with pytest.raises(ConfigError, match="evaluate.refine"):
        validate_config({"evaluate": {"refine": "always"}})
    off = build_config(overrides=["evaluate.refine=none"])
    assert off["evaluate"]["refine"] == "none" and "refine" not in build_config()["evaluate"]  # on, and unset
    assert dependencies(off) == ("capture", "train")
    assert dependencies(build_config()) == ("capture", "train", "gaussians")  # the refinement renders the model


def _estimates():
    from pipeline.scr.localize import PoseEstimate

    gt, est, refined = {}, [], {}
    for i, (before_cm, after_cm, accepted) in enumerate([(2.0, 0.5, True), (3.0, 1.0, True), (4.0, 9.0, False)]):
        R, t = look_at_pose([0.1 * i, 0, 1], [0.1 * i, 1, 1])
        gt[f"q{i}"] = View(f"q{i}", CAM, R, t, kind="query")
        C = -R.T @ t
        Rb, tb = R, -R @ (C + [before_cm / 100, 0, 0])
        est.append(PoseEstimate(f"q{i}", Rb, tb, 100, 500, 0.01, True))
        meta = RefineMeta(accepted=accepted, reason="accepted" if accepted else "too few inliers (3 <= 50)",
                          inliers=300 if accepted else 3, passes=int(accepted), seconds=0.4)
        Ra, ta = (R, -R @ (C + [0, after_cm / 100, 0])) if accepted else (Rb, tb)
        refined[f"q{i}"] = ((Ra, ta), meta)
    return gt, est, refined


def test_evaluate_writes_both_poses_and_the_medians_before_and_after(tmp_path):
    from pipeline.scr.evaluate import REFINE_FIELDS, evaluate

    gt, est, refined = _estimates()
    plain = evaluate(est, gt, tmp_path / "plain")
    header = (tmp_path / "plain" / "poses.csv").read_text().splitlines()[0].split(",")
    assert header == ["name", "translation_cm", "rotation_deg", "inliers", "correspondences", "seconds",
                      "est_x", "est_y", "est_z", "gt_x", "gt_y", "gt_z"] and "refine" not in plain
    s = evaluate(est, gt, tmp_path / "r", refined=refined)
    with open(tmp_path / "r" / "poses.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0])[12:] == REFINE_FIELDS
    # q2's refinement was rejected: it keeps its SCR pose
    assert [float(r["translation_cm"]) for r in rows] == pytest.approx([0.5, 1.0, 4.0], abs=1e-3)
    assert [float(r["translation_cm_before"]) for r in rows] == pytest.approx([2.0, 3.0, 4.0], abs=1e-3)
    assert [r["refine_accepted"] for r in rows] == ["1", "1", "0"]
    assert rows[2]["refine_reason"] == "too few inliers (3 <= 50)"
    assert float(rows[0]["est_y"]) == pytest.approx(float(rows[0]["gt_y"]) + 0.005, abs=1e-4)
    assert float(rows[0]["est_before_x"]) == pytest.approx(float(rows[0]["gt_x"]) + 0.02, abs=1e-4)
    q = np.array([float(rows[0][k]) for k in ("qw", "qx", "qy", "qz")])
    assert np.linalg.norm(q) == pytest.approx(1.0)
    assert s["median_translation_cm"] == pytest.approx(1.0, abs=1e-3)
    assert s["median_translation_cm_before"] == pytest.approx(3.0, abs=1e-3)
    assert s["refine"]["accepted"] == 2 and s["refine"]["frames"] == 3 and s["refine"]["worse_by_more_than_1cm"] == 0
    assert s["refine"]["mean_seconds"] == pytest.approx(0.4) and s["refine"]["before"]["frames"] == 3
    assert json.loads((tmp_path / "r" / "summary.json").read_text()) == s
    assert (tmp_path / "r" / "errors.png").stat().st_size > 1000


def test_the_report_shows_before_and_after(tmp_path):
    from pipeline.core.capture import Capture, write_capture_json
    from pipeline.core.config import build_config
    from pipeline.stages.report_writer import write_report
    from pipeline.workspace.workspace import Workspace
    from pipeline.scr.evaluate import evaluate

    ws = Workspace(tmp_path / "ws")
    gt, est, refined = _estimates()
    mapping = View("m0", CAM, *look_at_pose([0, -1, 1], [0, 1, 1]), kind="mapping")
    write_capture_json(ws.capture_dir / "capture.json", Capture(views=[mapping, *gt.values()]))
    evaluate(est, gt, ws.eval_dir, refined=refined)
    report = write_report(ws, build_config(overrides=["evaluate.refine=render"])).read_text()
    rows = [line for line in report.splitlines() if line.startswith("| poi")]
    assert [r.split("|")[1].strip() for r in rows] == ["poi (default)", "poi (default), before refinement"]
    assert "| 1.00 |" in rows[0] and "| 3.00 |" in rows[1] and "2 of 3, 0.40 s" in rows[0]
    assert "accepted for 2 of 3 queries: median 3.00 -> 1.00 cm" in report
    assert (ws.report_dir / "localisation.png").is_file() and "before and after refinement" in report
