"""scr.gate_rule = "majority": a novel pixel leaves the PoI set once its failed checks outnumber its
passed ones by MAJORITY_MARGIN, instead of at its first failure, so a pixel that passes most of its
checks stays however often it is checked while a persistently wrong one still leaves."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from pipeline.core.errors import InputError
from pipeline.scr.poi_filter import MAJORITY_MARGIN, PoIFilter
from pipeline.scr.train import SCRConfig, _config_key

torch.set_num_threads(1)


def _checks(filt: PoIFilter, fail_patterns: list[list[bool]], tau: float = 10.0) -> None:
    """Check every novel cell once per round: cell i (buffer index i + 1) fails where its pattern says."""
    n = len(fail_patterns)
    batch = torch.arange(1, n + 1)
    valid = torch.ones(n, dtype=torch.bool)
    for r in range(len(fail_patterns[0])):
        errors = torch.tensor([20.0 if p[r] else 5.0 for p in fail_patterns])
        filt.update(batch, errors, valid, r, tau)


def test_majority_keeps_a_mostly_consistent_pixel_that_the_first_failure_rule_drops():
    is_novel = torch.tensor([False, True, True, True])
    patterns = [[i % 4 == 1 for i in range(40)],   # fails 1 check in 4, spread out: consistent
                [i % 4 != 1 for i in range(40)],   # fails 3 in 4: wrong
                [False] * 40]                      # never fails
    first = PoIFilter(is_novel, "poi", tau_r=10.0)
    _checks(first, patterns)
    assert first.active.tolist() == [True, False, False, True]
    assert first.rejected_at.tolist() == [-1, 1, 0, -1]
    majority = PoIFilter(is_novel, "poi", tau_r=10.0, rule="majority")
    _checks(majority, patterns)
    assert majority.active.tolist() == [True, True, False, True]
    # the wrong cell: fail, pass, fail, fail -> tally 1, 0, 1, 2 = MAJORITY_MARGIN at its fourth check
    assert MAJORITY_MARGIN == 2 and majority.rejected_at.tolist() == [-1, -1, 3, -1]
    assert majority.tally[1].item() == 10 - 30 and majority.tally[3].item() == -40


def test_majority_counts_invalid_predictions_and_repeated_draws_as_checks():
    is_novel = torch.tensor([True, True])
    filt = PoIFilter(is_novel, "poi", tau_r=10.0, rule="majority")
    # cell 0 drawn twice in one batch, both invalid: two failures at once; cell 1 once, valid and good
    left = filt.update(torch.tensor([0, 0, 1]), torch.tensor([1.0, 1.0, 1.0]), torch.tensor([False, False, True]), 7)
    assert left == 1 and filt.active.tolist() == [False, True] and filt.rejected_at.tolist() == [7, -1]
    # a rejected cell is no longer counted
    filt.update(torch.tensor([0]), torch.tensor([1.0]), torch.tensor([True]), 8)
    assert filt.tally.tolist() == [2, -1]


def test_tally_survives_a_checkpoint_and_old_checkpoints_load():
    is_novel = torch.tensor([True, True])
    filt = PoIFilter(is_novel, "poi", rule="majority")
    filt.update(torch.tensor([0, 1]), torch.tensor([50.0, 1.0]), torch.ones(2, dtype=torch.bool), 3)
    again = PoIFilter(is_novel, "poi", rule="majority")
    again.load_state(filt.state())
    assert again.tally.tolist() == [1, -1]
    old = {k: v for k, v in filt.state().items() if k != "tally"}
    again.load_state(old)
    assert again.tally.tolist() == [0, 0]


def test_unknown_rule_is_refused_and_the_papers_rule_keeps_its_run_keys():
    with pytest.raises(InputError, match="gate rule"):
        PoIFilter(torch.tensor([True]), "poi", rule="vote")
    cfg = SCRConfig.from_dict({"mode": "poi"})
    assert cfg.gate_rule == "first" and "gate_rule" in cfg.to_dict()
    with_rule = dataclasses.replace(cfg, gate_rule="majority")
    assert _config_key(cfg, "v") != _config_key(with_rule, "v")
    # a run of the paper's rule keys as the runs from before the option did (the key of the code before it)
    assert _config_key(cfg, "v") == "e6272a77b24d3f6a"
