"""The whole base loop on a small synthetic room: train (mapping only), localise unseen queries
with both PnP solvers, and check errors; plus bad-input behaviour of localisation."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipeline.scr.encoder import cell_centres, load_encoder
from pipeline.core.errors import InputError
from pipeline.scr.evaluate import evaluate, pose_error
from pipeline.scr.localize import localize, solve_pnp
from pipeline.scr.buffer import ViewImage
from pipeline.scr.train import train_scr
from test_scr_synthetic import CAMERA, intersect_room, render, room_images, room_view
from pipeline.core.camera import PinholeCamera, pixel_rays

torch.set_num_threads(1)  # shared test machine: one thread beats two under load

N_MAPPING = 32
# Augmentation off: with 32 images each would be seen at one random scale/rotation only, and
# the head then fails on the unaugmented scale (measured: 4 px -> 470 px median on mapping images).
BASE = dict(mode="base", iterations=600, batch_size=1024, head_width=128, head_blocks=1, threads=1,
            buffer=dict(image_height=CAMERA.height, samples_per_image=1024, aug_scale=1.0, aug_rotation_deg=0.0))


@pytest.fixture(scope="module")
def trained():
    mapping = room_images([room_view(i, N_MAPPING) for i in range(N_MAPPING)])
    # queries between mapping cameras (3/64 of a turn off), never mapped
    queries = room_images([room_view(i, 8, "query", phase=3 * math.pi / 64 + math.pi / 8) for i in range(8)])
    result = train_scr(BASE, mapping)
    return result, queries, load_encoder()


def test_pnp_solvers_recover_an_exact_pose():
    view = room_view(3, 16)
    pix = cell_centres(CAMERA.height // 8, CAMERA.width // 8).reshape(-1, 2)
    X, _ = intersect_room(view.centre[None], pixel_rays(CAMERA, pix) @ view.R)
    rng = np.random.default_rng(0)
    X[rng.random(len(X)) < 0.4] += rng.normal(size=(1, 3)) * 0.5  # 40 % gross outliers
    for solver in ("cv2", "poselib"):
        ok, R, t, inliers = solve_pnp(pix, X, CAMERA, solver)
        dt, dr = pose_error(R, t, view.R, view.t)
        assert ok and dt < 0.01 and dr < 0.01, (solver, dt, dr)  # cm, deg
        assert 0.55 < inliers.mean() < 0.65


def test_base_training_localises_unseen_queries(trained, tmp_path):
    result, queries, enc = trained
    assert result.status == "finished" and result.history[-1]["inlier_fraction"] > 0.4
    gt = {q.view.name: q.view for q in queries}
    summaries = {}
    for solver in ("cv2", "poselib"):
        est = localize(result.head, enc, queries, image_height=CAMERA.height, solver=solver)
        assert all(e.ok and e.inliers >= 30 for e in est)
        summaries[solver] = evaluate(est, gt, tmp_path / solver)
    # Measured on this scene (600 iterations, 1 CPU thread, loaded machine): median 8-12 cm /
    # 2.2-4.1 deg, 2 to 5 of 8 within 10 cm / 5 deg. Stated bound: median under 20 cm / 5 deg and
    # at least 2 of 8 within 10 cm / 5 deg (the room is 4 x 3 m; an untrained head is metres off).
    for solver, s in summaries.items():
        assert s["median_translation_cm"] < 20 and s["median_rotation_deg"] < 5, (solver, s)
        assert s["recall_10cm_5deg"] >= 0.25, (solver, s)


def test_query_of_another_size_localises_and_wrong_intrinsics_fail(trained):
    result, queries, enc = trained
    q = queries[2]
    # the same view rendered at 1.5x the resolution, with its own (scaled) intrinsics
    big_cam = CAMERA.scaled(384, 288)
    big = ViewImage(type(q.view)(q.view.name, big_cam, q.view.R, q.view.t, kind="query"), render(q.view, big_cam)[0])
    (small_est,) = localize(result.head, enc, [q], image_height=CAMERA.height)
    (big_est,) = localize(result.head, enc, [big], image_height=CAMERA.height)
    e_small = pose_error(small_est.R, small_est.t, q.view.R, q.view.t)
    e_big = pose_error(big_est.R, big_est.t, q.view.R, q.view.t)
    # about as well as at its own size (float32 on an AVX2 CPU: 22.4 cm / 5.1 deg against 15.9 cm native)
    assert e_big[0] < max(2 * e_small[0], 20.0) and e_big[1] < max(2 * e_small[1], 5.0), (e_big, e_small)
    wrong = ViewImage(q.view, np.zeros((100, 120, 3), np.uint8))  # pixels do not match the intrinsics
    with pytest.raises(InputError, match="query.*120x100.*256x192"):
        localize(result.head, enc, [wrong], image_height=CAMERA.height)
    no_cam = ViewImage(type(q.view)("q_nocam", None, q.view.R, q.view.t, kind="query"), q.rgb)
    with pytest.raises(InputError, match="q_nocam.*missing intrinsics"):
        localize(result.head, enc, [no_cam], image_height=CAMERA.height)
