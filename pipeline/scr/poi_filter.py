"""The PoI filter: progressive rejection of inconsistent novel-view pixels (bpy-free, torch).

All novel buffer entries start in the PoI set. The filter owns its gate: :meth:`PoIFilter.step`,
called once per training iteration with the batch's reprojection errors, keeps a running average
of the mapping pixels' median error (and of a quantile of it), opens the gate at the first
iteration from ``earliest`` on at which that median is under the threshold (at ``latest`` in any
case), and from then on every novel entry seen in a batch whose prediction fails
``G = valid and reprojection error < tau`` (error under its own novel camera, in working-resolution
pixels) leaves the set for good (``rule = "first"``, the paper's), or (``rule = "majority"``) once
its failed checks outnumber its passed ones by ``MAJORITY_MARGIN``, so that a cell whose median
error is under the threshold stays however often it is checked. ``tau`` is ``tau_r``, or (``tau_quantile``, ``scr.tau_r_quantile``)
the larger of ``tau_r`` and that quantile of the mapping pixels' errors, so a novel pixel is judged
against what the mapping pixels achieve. Mapping entries are never filtered. Modes (``MODES``):

* ``base``: novel entries never train;  * ``poa``: all novel entries train, no filter;
* ``por``: a random subset of novel entries of a given count trains (the count PoI kept);
* ``poi``: the progressive filter above.

``hold_until_gate`` (poi): novel entries stay out of training until the gate opens, so the gate
first judges them with a head trained on mapping pixels only (the paper trains every novel pixel
from the start; docs/scr.md has both measured).
"""
from __future__ import annotations

import numpy as np
import torch

from ..core.errors import InputError

MODES = ("base", "poa", "por", "poi")
RULES = ("first", "majority")
# majority: a cell leaves when its failures minus its passes reach this; 2 rather than 1 so that a
# single unlucky first check does not decide (a cell failing a share p < 1/2 of its checks is
# rejected with probability about (p / (1 - p)) ** 2 however long it trains).
MAJORITY_MARGIN = 2


def _running(average: float, value: float) -> float:
    """Running average over batches (0.9 / 0.1), started by the first value."""
    return value if not np.isfinite(average) else 0.9 * average + 0.1 * value


class PoIFilter:
    """``earliest`` / ``latest``: the iterations between which the gate opens (``latest`` None: at
    ``earliest``, whatever the mapping error); ``gate_at``: the iteration it opened (None while shut;
    only poi opens it)."""

    def __init__(self, is_novel: torch.Tensor, mode: str = "poi", tau_r: float = 10.0, earliest: int = 0,
                 por_count: int | None = None, seed: int = 0, hold_until_gate: bool = False,
                 latest: int | None = None, tau_quantile: float | None = None, rule: str = "first"):
        if mode not in MODES:
            raise InputError("mode", f"unknown mode {mode!r}; choose one of {MODES}")
        if rule not in RULES:
            raise InputError("gate_rule", f"unknown gate rule {rule!r}; choose one of {RULES}")
        self.rule = rule
        self.mode, self.tau_r = mode, float(tau_r)
        self.earliest = int(earliest)
        self.latest = max(self.earliest, int(latest)) if latest is not None else self.earliest
        self.tau_quantile = None if tau_quantile is None else float(tau_quantile)
        self.gate_at: int | None = None
        self.mapping_median = float("inf")  # running average of the batches' median mapping error (px)
        self.mapping_quantile = float("inf")  # ... and of their tau_quantile quantile
        self.hold_until_gate = bool(hold_until_gate) and mode == "poi"
        self.is_novel = is_novel.bool()
        n_novel = int(self.is_novel.sum())
        if mode != "base" and n_novel == 0:
            raise InputError("novel views", f"mode {mode!r} needs novel pixels but the novel set is empty "
                                            "(no novel views, or every pixel below the opacity threshold)")
        self.active = torch.ones(len(is_novel), dtype=torch.bool)
        self.rejected_at = torch.full((len(is_novel),), -1, dtype=torch.int32)
        self.tally = torch.zeros(len(is_novel), dtype=torch.int16)  # majority: failures minus passes
        novel_idx = torch.nonzero(self.is_novel).flatten()
        if mode == "base":
            self.active[novel_idx] = False
        elif mode == "por":
            if por_count is None:
                raise InputError("por_count", "mode 'por' needs the number of novel pixels to keep "
                                              "(the poi_kept figure of a poi run)")
            count = min(int(por_count), n_novel)
            g = torch.Generator().manual_seed(seed + 7919)
            drop = novel_idx[torch.randperm(n_novel, generator=g)[count:]]
            self.active[drop] = False
        self._indices = self._held = None

    @property
    def filtering(self) -> bool:
        return self.mode == "poi"

    def is_open(self, iteration: int) -> bool:
        """Whether the gate judges novel pixels at ``iteration`` (it opened there or before)."""
        return self.gate_at is not None and iteration >= self.gate_at

    @property
    def threshold(self) -> float:
        """The gate's threshold now (px): ``tau_r``, or the larger of it and the mapping quantile."""
        return self.tau_r if self.tau_quantile is None else max(self.tau_r, self.mapping_quantile)

    def active_indices(self, iteration: int) -> torch.Tensor:
        """Buffer indices that train at ``iteration``."""
        if self.hold_until_gate and not self.is_open(iteration):
            if self._held is None:
                self._held = torch.nonzero(self.active & ~self.is_novel).flatten()
            return self._held
        if self._indices is None:
            self._indices = torch.nonzero(self.active).flatten()
        return self._indices

    def step(self, iteration: int, batch: torch.Tensor, errors: torch.Tensor, valid: torch.Tensor,
             log=None, agree=None) -> float:
        """One training iteration's batch (buffer indices, their reprojection errors in px and
        validity, on any device): follow the mapping pixels' error, open the gate when its rule says
        so (``log(line)`` says so), and once open reject the failing novel entries. ``agree``
        (distributed training): takes an int32 tensor and returns its minimum over the ranks, so
        that all ranks open the gate at the same iteration and keep the same set. Returns the threshold of this iteration (px)."""
        with torch.no_grad():
            m_err = errors[~self.is_novel[batch].to(errors.device)]
            if len(m_err):
                self.mapping_median = _running(self.mapping_median, float(m_err.median()))
                if self.tau_quantile is not None:
                    self.mapping_quantile = _running(self.mapping_quantile,
                                                     float(torch.quantile(m_err.float(), self.tau_quantile)))
        tau = self.threshold
        if self.filtering and self.gate_at is None and iteration >= self.earliest:
            opens = self.mapping_median < tau or iteration >= self.latest
            if agree is not None:  # each rank follows its own slice: open only when every rank says so
                opens = bool(agree(torch.tensor([int(opens)], dtype=torch.int32))[0])
            if opens:
                self.gate_at = iteration
            if opens and log is not None:
                log(f"PoI gate opens at iteration {iteration}: mapping median error {self.mapping_median:.1f} px"
                    + ("" if self.mapping_median < self.tau_r else
                       f", still above tau_r = {self.tau_r:g} px (the head is undertrained: "
                       "consider more iterations or a larger tau_r)"))
        if self.filtering and self.is_open(iteration):
            self.update(batch, errors.cpu(), valid.cpu(), iteration, tau)
            if agree is not None:
                self.merge(agree(self.active.to(torch.int32)).bool(), iteration)
        return tau

    def update(self, batch: torch.Tensor, errors: torch.Tensor, valid: torch.Tensor, iteration: int,
               tau: float | None = None) -> int:
        """Reject the novel entries of a batch (buffer indices) that fail the gate with threshold
        ``tau`` (px; default ``tau_r``), whether it is open or not (:meth:`step` calls it once it
        is); returns how many entries left the set."""
        if not self.filtering:
            return 0
        tau = self.tau_r if tau is None else float(tau)
        judged = self.is_novel[batch] & self.active[batch]
        fail = judged & ~(valid & (errors < tau))
        if self.rule == "majority":
            # a cell drawn twice in one batch counts twice (index_add_ sums duplicates)
            vote = torch.where(fail, 1, -1).to(torch.int16)[judged]
            self.tally.index_add_(0, batch[judged], vote)
            fail = judged & (self.tally[batch] >= MAJORITY_MARGIN)
        idx = batch[fail].unique()
        if len(idx):
            self.active[idx] = False
            self.rejected_at[idx] = iteration
            self._indices = None
        return int(len(idx))

    def merge(self, other_active: torch.Tensor, iteration: int) -> None:
        """Intersect with another copy's set (distributed training: all ranks agree)."""
        newly = self.active & ~other_active
        if newly.any():
            self.active &= other_active
            self.rejected_at[newly] = iteration
            self._indices = None

    @property
    def novel_total(self) -> int:
        return int(self.is_novel.sum())

    @property
    def novel_kept(self) -> int:
        return int((self.active & self.is_novel).sum())

    @property
    def poi_fraction(self) -> float:
        n = self.novel_total
        return self.novel_kept / n if n else 0.0

    def state(self) -> dict:
        return {"active": self.active.clone(), "rejected_at": self.rejected_at.clone(), "gate_at": self.gate_at,
                "tally": self.tally.clone(),
                "mapping_median": self.mapping_median, "mapping_quantile": self.mapping_quantile}

    def load_state(self, state: dict) -> None:
        """Resume from :meth:`state`, or from an older checkpoint's: its ``warmup`` was the gate's
        iteration once open, a number past ``latest`` while shut, and its running averages lay
        beside the filter's state (the caller merges them in: scr/train.py)."""
        self.active = state["active"].clone()
        self.rejected_at = state["rejected_at"].clone()
        self.tally = state["tally"].clone() if "tally" in state else torch.zeros_like(self.tally)
        if "gate_at" in state:
            self.gate_at = None if state["gate_at"] is None else int(state["gate_at"])
        elif "warmup" in state:
            w = int(state["warmup"])
            self.gate_at = w if self.filtering and w <= self.latest else None
        self.mapping_median = float(state.get("mapping_median", self.mapping_median))
        self.mapping_quantile = float(state.get("mapping_quantile", self.mapping_quantile))
        self._indices = self._held = None

    def kept_pixels(self, buffer, only_kept: bool = True) -> dict:
        """Per novel view index: ``(k, 2)`` int array of kept cells ``(row, col)`` (with
        ``only_kept=False``: every cell that entered the buffer)."""
        out = {}
        keep = (self.active & self.is_novel) if only_kept else self.is_novel
        views = buffer.frame_view[buffer.frame]
        for vi in buffer.novel_grids:
            sel = keep & (views == vi)
            out[vi] = buffer.cell[sel].numpy().astype(np.int64)
        return out

    def masks(self, buffer, only_kept: bool = True) -> dict:
        """Per novel view index: ``(h, w)`` bool mask of the cells in the final PoI set (with
        ``only_kept=False``: of the cells that entered training)."""
        out = {}
        for vi, cells in self.kept_pixels(buffer, only_kept).items():
            m = np.zeros(buffer.novel_grids[vi], bool)
            m[cells[:, 0], cells[:, 1]] = True
            out[vi] = m
        return out
