"""The PoI filter on novel views with deliberately wrong poses, and the ablation modes."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipeline.core.camera import PinholeCamera
from pipeline.core.capture import View
from pipeline.core.errors import InputError
from pipeline.scr.buffer import ViewImage
from pipeline.scr.train import train_scr
from test_scr_synthetic import CAMERA, render, room_images, room_view

torch.set_num_threads(1)


def _rotation(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    r = math.radians(deg)
    return np.eye(3) + math.sin(r) * K + (1 - math.cos(r)) * K @ K


def test_filter_rejects_corrupted_novel_pixels_and_keeps_clean_ones():
    M = 32
    mapping = room_images([room_view(i, M) for i in range(M)])
    rng = np.random.default_rng(0)
    novel, corrupted = [], set()
    for i in range(8):
        v = room_view(i, 8, "novel", phase=math.pi / 64)  # near mapping poses, as pose sampling makes them
        rgb = render(v)[0]
        if i % 3 == 0:  # wrong pose: the image was rendered elsewhere (8 deg, ~17 cm off)
            R2 = _rotation(rng.normal(size=3), 8.0) @ v.R
            C2 = v.centre + rng.normal(size=3) * 0.1
            v = View(v.name, v.camera, R2, -R2 @ C2, kind="novel")
            corrupted.add(i)
        novel.append(ViewImage(v, rgb))
    cfg = dict(mode="poi", iterations=600, batch_size=1024, head_width=128, threads=1, tau_r=25.0,
               warmup_fraction=0.7,
               buffer=dict(image_height=CAMERA.height, samples_per_image=1024, aug_scale=1.0, aug_rotation_deg=0.0))
    result = train_scr(cfg, mapping, novel)
    ex = result.novel_exports
    assert [e["name"] for e in ex] == [n.view.name for n in novel]
    for e in ex:
        assert e["mask"].shape == (24, 32) and e["coords"].shape == (24, 32, 3)
        assert not (e["mask"] & ~e["sampled"]).any()  # only pixels that entered training can be kept
    sampled_bad = sum(int(ex[i]["sampled"].sum()) for i in corrupted)
    kept_bad = sum(int(ex[i]["mask"].sum()) for i in corrupted)
    clean = [i for i in range(8) if i not in corrupted]
    sampled_good = sum(int(ex[i]["sampled"].sum()) for i in clean)
    kept_good = sum(int(ex[i]["mask"].sum()) for i in clean)
    rejected_bad, kept_clean = 1 - kept_bad / sampled_bad, kept_good / sampled_good
    # Measured (loaded 2-core machine): 87 % of corrupted rejected, 54 % of clean kept.
    assert rejected_bad > 0.7, rejected_bad
    assert kept_clean > 0.4, kept_clean
    assert kept_clean > 3 * (1 - rejected_bad)
    assert result.poi_kept == kept_good + kept_bad
    # the exported error layer shows the corrupted views worse: even their best quarter of pixels.
    # (The median of all pixels is not robust: clean pixels the gate dropped stop training and drift;
    # on a Zen 5 in float32 it came out 46 against 50 px.) First quartile measured on a Zen 5:
    # 34 against 7.7 px in float32 and in bfloat16.
    q_bad = np.nanpercentile(np.concatenate([ex[i]["error"][ex[i]["sampled"]] for i in corrupted]), 25)
    q_good = np.nanpercentile(np.concatenate([ex[i]["error"][ex[i]["sampled"]] for i in clean]), 25)
    assert q_bad > 2 * q_good, (q_bad, q_good)


def test_modes_poa_por_base_and_empty_novel_set():
    tiny = dict(iterations=10, batch_size=256, head_width=32, threads=1,
                buffer=dict(image_height=96, samples_per_image=128))
    mapping = room_images([room_view(i, 4) for i in range(4)])
    novel = room_images([room_view(i, 2, "novel", phase=0.3) for i in range(2)])
    poa = train_scr(dict(tiny, mode="poa"), mapping, novel)
    assert poa.novel_total > 0 and poa.poi_kept == poa.novel_total  # all novel pixels, no filter
    por = train_scr(dict(tiny, mode="por", por_count=40), mapping, novel)
    assert por.poi_kept == 40 and por.novel_total == poa.novel_total
    assert sum(int(e["mask"].sum()) for e in por.novel_exports) == 40
    base = train_scr(dict(tiny, mode="base"), mapping, novel)
    assert base.poi_kept == 0 and all(not e["mask"].any() for e in base.novel_exports)
    transparent = [ViewImage(n.view, n.rgb, np.zeros(n.rgb.shape[:2], np.float32)) for n in novel]
    with pytest.raises(InputError, match="novel set is empty"):
        train_scr(dict(tiny, mode="poi"), mapping, transparent)
