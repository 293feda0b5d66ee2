"""scr.tau_r_quantile: the PoI gate's threshold follows what the mapping pixels achieve (the larger
of tau_r and a quantile of their reprojection errors) instead of a fixed number of pixels."""
from __future__ import annotations

import dataclasses

import torch

from pipeline.scr.buffer import ViewImage
from pipeline.scr.poi_filter import PoIFilter
from pipeline.scr.train import SCRConfig, _config_key, train_scr
from test_scr_synthetic import render, room_view

torch.set_num_threads(1)

TINY = dict(mode="poi", iterations=60, batch_size=1024, head_width=32, head_blocks=1, threads=1,
            warmup_fraction=0.3, gate_latest_fraction=0.3, buffer=dict(image_height=96, samples_per_image=128))


def test_filter_update_uses_the_threshold_it_is_given():
    is_novel = torch.tensor([False, True, True, True])
    errors = torch.tensor([50.0, 5.0, 15.0, 25.0])
    valid = torch.ones(4, dtype=torch.bool)
    fixed = PoIFilter(is_novel, "poi", tau_r=10.0)
    assert fixed.update(torch.arange(4), errors, valid, 0) == 2  # tau_r: 15 and 25 px fail
    assert fixed.active.tolist() == [True, True, False, False]
    loose = PoIFilter(is_novel, "poi", tau_r=10.0)
    assert loose.update(torch.arange(4), errors, valid, 0, tau=20.0) == 1  # only 25 px fails
    assert loose.active.tolist() == [True, True, True, False]
    assert loose.rejected_at.tolist() == [-1, -1, -1, 0]


def test_quantile_gate_keeps_novel_pixels_as_consistent_as_the_mapping_ones():
    """Clean novel views of the synthetic room: a 1 px fixed gate, far under what the short run's
    mapping pixels reach, rejects nearly every novel pixel; the quantile gate keeps many more,
    opens at the earliest iteration and records its threshold, which stays at least tau_r."""
    mapping = [ViewImage(v, render(v)[0]) for v in (room_view(i, 6) for i in range(6))]
    novel = [ViewImage(v, render(v)[0]) for v in (room_view(i, 3, "novel", phase=0.3) for i in range(3))]
    fixed = train_scr(dict(TINY, tau_r=1.0), mapping, novel)
    follow = train_scr(dict(TINY, tau_r=1.0, tau_r_quantile=0.95), mapping, novel)
    assert follow.gate_opened_at == int(0.3 * TINY["iterations"])
    taus = [h["gate_tau_px"] for h in follow.history if h["iteration"] > follow.gate_opened_at]
    assert taus and min(taus) > 1.0
    assert all(h["gate_tau_px"] == 1.0 for h in fixed.history)
    # measured (Zen 3, float32): 6 % kept by the fixed gate, 33 % by the quantile gate (the rest of the
    # novel cells fail as invalid predictions of this 60-iteration head, which no threshold admits)
    assert fixed.poi_fraction < 0.15, fixed.poi_fraction
    assert follow.poi_fraction > 2.5 * fixed.poi_fraction and follow.poi_fraction > 0.15, follow.poi_fraction


def test_fixed_gate_runs_keep_their_run_keys():
    """Checkpoints and buffers of runs from before the option stay valid (the key ignores it unset)."""
    cfg = SCRConfig.from_dict({"mode": "poi"})
    d = cfg.to_dict()
    assert d["tau_r_quantile"] is None
    assert _config_key(cfg, "v") != _config_key(dataclasses.replace(cfg, tau_r_quantile=0.9), "v")


def test_filter_opens_its_gate_by_the_mapping_error_and_at_the_latest():
    """PoIFilter.step owns the gate: shut before ``earliest`` whatever the error, open at the first
    iteration from there at which the mapping median (running average) is under tau_r, at
    ``latest`` in any case (saying the head is undertrained); it rejects only once open, and only in poi."""
    is_novel = torch.tensor([False, False, True, True])
    batch, valid = torch.arange(4), torch.ones(4, dtype=torch.bool)

    def errors(mapping):
        return torch.tensor([mapping, mapping, 50.0, 5.0])

    f = PoIFilter(is_novel, "poi", tau_r=10.0, earliest=2, latest=5)
    lines = []
    for it in range(2):
        assert f.step(it, batch, errors(5.0), valid, log=lines.append) == 10.0
    assert f.gate_at is None and not f.is_open(1) and f.active.all() and not lines
    f.step(2, batch, errors(5.0), valid, log=lines.append)
    assert f.gate_at == 2 and f.is_open(2) and f.active.tolist() == [True, True, False, True]
    assert f.rejected_at.tolist() == [-1, -1, 2, -1] and lines == [
        "PoI gate opens at iteration 2: mapping median error 5.0 px"]

    late = PoIFilter(is_novel, "poi", tau_r=10.0, earliest=2, latest=5)
    for it in range(6):
        late.step(it, batch, errors(40.0), valid, log=lines.append)
        assert late.gate_at == (5 if it >= 5 else None)
    assert "still above tau_r = 10 px" in lines[-1] and late.novel_kept == 1
    poa = PoIFilter(is_novel, "poa", tau_r=10.0)
    for it in range(3):
        poa.step(it, batch, errors(5.0), valid)
    assert poa.gate_at is None and poa.novel_kept == 2
    held = PoIFilter(is_novel, "poi", tau_r=10.0, earliest=1, hold_until_gate=True)
    assert held.active_indices(0).tolist() == [0, 1]
    held.step(0, batch, errors(5.0), valid)
    held.step(1, batch, errors(5.0), valid)
    assert held.gate_at == 1 and held.active_indices(2).tolist() == [0, 1, 3]


def test_distributed_ranks_open_the_gate_together():
    """With ``agree`` (the ranks' minimum), a rank whose own slice is under tau_r waits until every
    rank's is: a gate opened on one rank only would leave the others out of the set's all-reduce."""
    is_novel = torch.tensor([False, False, True, True])
    batch, valid = torch.arange(4), torch.ones(4, dtype=torch.bool)
    other_rank_opens = {2: 0, 3: 1}  # the other rank's answer per iteration

    def agree(tensor):
        if tensor.numel() == 1:  # the gate's vote
            return torch.minimum(tensor, torch.tensor([other_rank_opens.get(it, 1)], dtype=torch.int32))
        return tensor  # the active set: the other rank agrees

    f = PoIFilter(is_novel, "poi", tau_r=10.0, earliest=2, latest=10)
    for it in range(4):
        f.step(it, batch, torch.tensor([5.0, 5.0, 50.0, 5.0]), valid, agree=agree)
        assert f.gate_at == (3 if it >= 3 else None)
    assert f.active.tolist() == [True, True, False, True]


def test_filter_state_round_trip_and_older_checkpoints():
    """state()/load_state carry the gate and its running averages; an older checkpoint's filter state
    (the gate's iteration as ``warmup``, past ``latest`` while shut; the averages beside it) loads too."""
    is_novel = torch.tensor([False, True, True])
    f = PoIFilter(is_novel, "poi", tau_r=10.0, earliest=1, latest=4, tau_quantile=0.5)
    for it in range(3):
        f.step(it, torch.arange(3), torch.tensor([2.0, 1.0, 30.0]), torch.ones(3, dtype=torch.bool))
    g = PoIFilter(is_novel, "poi", tau_r=10.0, earliest=1, latest=4, tau_quantile=0.5)
    g.load_state(f.state())
    assert (g.gate_at, g.mapping_median, g.mapping_quantile, g.active.tolist()) == (1, 2.0, 2.0, [True, True, False])
    old = {"active": f.active.clone(), "rejected_at": f.rejected_at.clone(), "mapping_median": 3.0}
    for warmup, gate in ((1, 1), (11, None)):  # 11: "not yet" (iterations + 1) of a 10-iteration run
        h = PoIFilter(is_novel, "poi", tau_r=10.0, earliest=1, latest=4)
        h.load_state(dict(old, warmup=warmup))
        assert h.gate_at == gate and h.mapping_median == 3.0 and h.mapping_quantile == float("inf")
