"""The base fork: a poi run hands a base run of the same settings its state at the gate (a
:class:`pipeline.scr.train.TrainHook`; torch is imported when it trains, not with this module).

With ``hold_novel_until_gate`` a poi run trains exactly as base mode up to its gate: it draws only
mapping entries, which come first in its buffer as in base's (same images, same augmentation
generator), from the same batch generator, and the loss never sees a novel pixel. So at the
iteration its gate opens the poi run holds the state a base run would have there. The demo and the
ablation train poi and base this way: their common part once, with every core
(runner/compare.py, runner/ablation.py).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..core.atomic import write_json_atomic
from ..core.config import schema_default

FORK_SIGNAL = "fork.json"  # in the base run's workspace: written by the poi run when base may start


def forks_to_base(scr: dict, modes) -> bool:
    """Whether a run of ``scr`` settings (a config's ``scr`` section) can hand ``base``, one of
    ``modes``, its state at the gate: a poi run that holds its novel pixels until the gate."""
    scr = scr or {}
    return ("base" in modes and scr.get("mode", schema_default("scr.mode")) == "poi"
            and bool(scr.get("hold_novel_until_gate", schema_default("scr.hold_novel_until_gate"))))


@dataclass
class BaseFork:
    """Train hook of a poi run (:func:`pipeline.scr.train.train_scr`'s ``hooks``): at the iteration
    its gate opens it writes the run's state as the base run's own checkpoint in ``workdir`` (the
    base run's scr/ folder: base resumes from it, bit-identical to a base run from the first
    iteration, tests/test_scr_train.py), then ``signal`` (JSON: ``forked_at``, the iteration base
    resumes at, or null and a ``reason``), and the poi run trains on with ``threads_after`` torch
    threads so that the base run can take the rest of the machine.

    The poi run also hands base its feature buffer (the mapping part of its own), encoded with
    ``threads_after`` threads: the encoder's float rounding depends on the thread count (the
    head's training does not: docs/scr.md), so
    that buffer is the one base would encode on its own share, and base skips encoding it.

    As JSON (a stage's ``scr_fork``, a job's params): :meth:`spec` / :meth:`from_spec`."""

    workdir: Path
    signal: Path
    threads_after: int | None = None
    _path: Path | None = field(default=None, init=False, repr=False, compare=False)  # base's checkpoint, armed

    @classmethod
    def into(cls, base_root: Path, base_scr_dir: Path, threads_after: int | None = None) -> "BaseFork":
        """The fork into the base run of the workspace at ``base_root`` (its scr/ folder
        ``base_scr_dir``; the signal is ``base_root``/fork.json)."""
        return cls(Path(base_scr_dir), Path(base_root) / FORK_SIGNAL, threads_after)

    def spec(self) -> dict:
        return {"workdir": str(self.workdir), "signal": str(self.signal), "threads_after": self.threads_after}

    @classmethod
    def from_spec(cls, spec: dict) -> "BaseFork":
        return cls(Path(spec["workdir"]), Path(spec["signal"]), spec.get("threads_after"))

    def paths(self, cfg, mapping_key: str) -> tuple[Path, Path]:
        """The checkpoint and feature buffer of base mode with ``cfg``'s settings (an SCRConfig) on
        the mapping views of content key ``mapping_key`` (its run key)."""
        import dataclasses

        from .train import _config_key

        key = _config_key(dataclasses.replace(cfg, mode="base"), mapping_key)
        return Path(self.workdir) / f"checkpoint-{key}.pt", Path(self.workdir) / f"buffer-{key}.pt"

    def tell(self, forked_at: int | None, reason: str = "") -> None:
        write_json_atomic(self.signal, {"forked_at": forked_at, "reason": reason})

    def _take_share(self) -> None:
        """Train on with this fork's share of torch threads (``threads_after``), if it names one."""
        if self.threads_after:
            import torch

            torch.set_num_threads(max(1, int(self.threads_after)))

    @staticmethod
    def blocker(state) -> str:
        """Why the run of ``state`` (a TrainState) cannot hand base its state at the gate ("" when it can)."""
        cfg, filt = state.cfg, state.filt
        if not forks_to_base(cfg.to_dict(), ("base",)):
            return "only a poi run that holds the novel pixels until its gate trains as base mode does"
        if not state.buffer.mapping_first():
            return "the buffer's mapping entries do not come first"
        if state.start > 0 and filt.gate_at is not None and filt.gate_at < state.start:
            return f"resumed at iteration {state.start}, after the gate (iteration {filt.gate_at})"
        return ""

    # TrainHook
    def before_encoding(self, cfg) -> None:
        self._take_share()  # base's own buffer is encoded with base's share

    def on_start(self, state) -> None:
        self._path = None
        if state.rank != 0:
            return
        why = self.blocker(state)
        if why:  # base starts now, from its first iteration: this run takes its share from here
            self.tell(None, why)
            state.reporter.log(f"no base fork: {why}")
            self._take_share()
            return
        from ..core.atomic import torch_save_atomic

        self._path, base_buffer = self.paths(state.cfg, state.mapping_key)
        if not base_buffer.is_file():
            torch_save_atomic(state.buffer.mapping_part(state.mapping_views).state(), base_buffer)

    def on_gate_open(self, state) -> None:
        if self._path is not None and self._write(state):
            self._take_share()
        self._path = None

    def on_end(self, state, status: str) -> None:
        if self._path is not None:
            self.tell(None, f"cancelled at iteration {state.iteration}, before the gate" if status == "cancelled"
                      else "the gate did not open")
        self._path = None

    def _write(self, state) -> bool:
        """The base run's checkpoint at ``state.iteration`` (unless that run is there already); True when written."""
        import torch

        from ..core.atomic import torch_save_atomic
        from .poi_filter import PoIFilter

        path, iteration = self._path, state.iteration
        if path.is_file():
            try:
                done = int(torch.load(path, weights_only=True)["iteration"])
            except Exception:  # noqa: BLE001 -- a cut file is replaced
                done = -1
            if done >= iteration:
                self.tell(None, f"the base run is at iteration {done} already")
                return False
        cfg, filt = state.cfg, state.filt
        n_map = int((~state.buffer.is_novel).sum())
        base = PoIFilter(torch.zeros(n_map, dtype=torch.bool), "base", cfg.tau_r, por_count=cfg.por_count,
                         seed=cfg.seed, tau_quantile=cfg.tau_r_quantile)
        base.mapping_median, base.mapping_quantile = filt.mapping_median, filt.mapping_quantile
        torch_save_atomic({"iteration": iteration, "head": state.head.state_dict(), "optimizer": state.opt.state_dict(),
                           "scheduler": state.sched.state_dict(), "generator": state.gen.get_state(),
                           "filter": base.state(),
                           "history": [dict(h, poi_fraction=base.poi_fraction) for h in state.history]}, path)
        self.tell(iteration)
        state.reporter.log(f"base mode forked at iteration {iteration} ({path})")
        return True
