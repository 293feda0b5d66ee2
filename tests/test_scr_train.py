"""Training loop plumbing: resume after a kill equals an uninterrupted run, the job entry point
(progress, cancel, outputs; mapping images only), and DistributedDataParallel over 2 CPU processes (real torchrun)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.io.datasets import load_7scenes
from pipeline.core.errors import InputError
from pipeline.scr.buffer import ViewImage
from pipeline.scr.head import head_from_state
from pipeline.scr.train import SCRConfig, run_job, train_scr
from test_scr_synthetic import render, room_view

torch.set_num_threads(1)  # the test machine is shared: one thread is faster than two under load
ROOT = Path(__file__).resolve().parents[1]

TINY = dict(mode="base", iterations=30, batch_size=256, head_width=32, head_blocks=1, checkpoint_every=10, report_every=5,
            threads=1, warmup_fraction=0.2, tau_r=30.0,
            buffer=dict(image_height=96, samples_per_image=128))


@pytest.fixture(scope="module")
def tiny_scene():
    mapping = [ViewImage(v, render(v)[0]) for v in (room_view(i, 4) for i in range(4))]
    novel = [ViewImage(v, render(v)[0]) for v in (room_view(i, 2, "novel", phase=0.3) for i in range(2))]
    return mapping, novel


class Reporter:
    def __init__(self, workdir, stop_after_checks=None):
        self.workdir = Path(workdir)
        self.steps, self.messages, self.checks = [], [], 0
        self.stop_after = stop_after_checks

    def progress(self, step, total, **metrics):
        self.steps.append((step, total, metrics))

    def log(self, message):
        self.messages.append(message)

    def should_stop(self):
        self.checks += 1
        return self.stop_after is not None and self.checks > self.stop_after


def test_resume_after_cancel_equals_uninterrupted_run(tiny_scene, tmp_path):
    mapping, novel = tiny_scene
    cfg = dict(TINY, mode="poi")
    full = train_scr(cfg, mapping, novel, workdir=tmp_path / "a")
    assert full.status == "finished" and full.novel_total > 0

    rep = Reporter(tmp_path / "b", stop_after_checks=13)  # stops at iteration 13, after filter warm-up (6)
    part = train_scr(cfg, mapping, novel, reporter=rep)
    assert part.status == "cancelled" and part.iterations == 13
    assert list((tmp_path / "b").glob("checkpoint-*.pt"))
    resumed = train_scr(cfg, mapping, novel, reporter=Reporter(tmp_path / "b"))
    assert resumed.status == "finished"
    for k, v in full.head.state_dict().items():
        assert torch.equal(v, resumed.head.state_dict()[k]), k
    assert resumed.poi_kept == full.poi_kept
    assert [h["loss"] for h in resumed.history] == [h["loss"] for h in full.history]
    assert not list((tmp_path / "b").glob(".*tmp*"))  # atomic saves leave no temporaries


def test_a_rerender_under_the_same_names_trains_afresh_not_from_the_old_checkpoint(tiny_scene, tmp_path):
    """Novel views re-rendered (another refiner, other poses) keep their names; the run key is
    over their pixels and poses, so the finished run of the old pixels is neither resumed nor its
    feature buffer reused, and with ``prune`` (the train stage) its files are deleted."""
    from dataclasses import replace

    mapping, novel = tiny_scene
    cfg = dict(TINY, mode="poa")
    first = train_scr(cfg, mapping, novel, reporter=Reporter(tmp_path / "w"))
    def run_files():
        return sorted(p.name for p in (tmp_path / "w").glob("*-*.pt"))

    old_files = run_files()
    assert len(old_files) == 2  # checkpoint-<key>.pt, buffer-<key>.pt
    same = Reporter(tmp_path / "w")
    train_scr(cfg, mapping, novel, reporter=same)
    assert any(m.startswith("resumed from iteration 30") for m in same.messages)  # same content: resumes
    moved = room_view(0, 2, "novel", phase=0.7)
    rerendered = [ViewImage(replace(moved, name=novel[0].view.name), render(moved)[0]), novel[1]]
    assert [v.view.name for v in rerendered] == [v.view.name for v in novel]
    rep = Reporter(tmp_path / "w")
    second = train_scr(cfg, mapping, rerendered, reporter=rep, prune=True)
    assert not any("resumed" in m or "loaded feature buffer" in m for m in rep.messages), rep.messages
    assert any(m.startswith("feature buffer:") for m in rep.messages)
    assert second.history[-1]["loss"] != first.history[-1]["loss"]
    new_files = run_files()
    assert len(new_files) == 2 and not set(new_files) & set(old_files)


def test_views_digest_follows_pose_pixels_and_image_files(tiny_scene, tmp_path):
    from dataclasses import replace

    from pipeline.core.capture import views_digest

    mapping, _ = tiny_scene
    d = views_digest(mapping)
    assert views_digest(mapping) == d
    moved = [ViewImage(replace(mapping[0].view, t=mapping[0].view.t + 1e-9), mapping[0].rgb)] + mapping[1:]
    assert views_digest(moved) != d
    brighter = [ViewImage(mapping[0].view, np.clip(mapping[0].rgb + 1, 0, 255).astype(mapping[0].rgb.dtype))]
    assert views_digest(brighter + mapping[1:]) != d
    img = tmp_path / "a.jpg"
    img.write_bytes(b"x" * 10)
    on_disk = [replace(mapping[0].view, image_path="a.jpg")]
    k = views_digest(on_disk, tmp_path)
    img.write_bytes(b"y" * 11)  # the photo replaced under the same name
    assert views_digest(on_disk, tmp_path) != k


def test_observer_sees_every_batch_with_mapping_and_novel_errors(tiny_scene):
    """The hook behind benchmarks/bench_poi_errors.py: one call per iteration with the batch's
    errors, validity and novel flags (poa: novel entries train alongside mapping ones)."""
    mapping, novel = tiny_scene
    seen = []
    cfg = dict(TINY, mode="poa", iterations=12)
    train_scr(cfg, mapping, novel, observer=lambda it, e, v, n: seen.append((it, e, v, n)))
    assert [s[0] for s in seen] == list(range(12))
    it, e, v, n = seen[-1]
    assert e.shape == v.shape == n.shape == (256,) and n.dtype == torch.bool
    assert 0 < int(n.sum()) < 256  # both kinds in a batch
    assert torch.isfinite(e[v]).all() and float(e[v].min()) >= 0


def test_held_novel_pixels_wait_for_the_gate(tiny_scene):
    """scr.hold_novel_until_gate: no novel entry trains before the gate opens; from then on they
    do, and the gate judges them (the default trains them from the first iteration)."""
    mapping, novel = tiny_scene
    seen = {}
    cfg = dict(TINY, mode="poi", iterations=20, warmup_fraction=0.25, tau_r=1e6, hold_novel_until_gate=True)
    res = train_scr(cfg, mapping, novel, observer=lambda it, e, v, n: seen.__setitem__(it, int(n.sum())))
    gate = res.gate_opened_at
    assert gate is not None and gate >= 5  # tau_r so large the gate opens at the earliest iteration
    assert all(seen[it] == 0 for it in range(gate + 1))
    assert all(seen[it] > 0 for it in range(gate + 1, 20))
    assert 0 < res.poi_kept <= res.novel_total  # only invalid predictions fail a 1e6 px gate
    plain = {}
    train_scr(dict(cfg, hold_novel_until_gate=False), mapping, novel,
              observer=lambda it, e, v, n: plain.__setitem__(it, int(n.sum())))
    assert plain[0] > 0


def test_decay_from_the_gate_reaches_training(tiny_scene):
    """scr.w_decay_from = "gate": the novel weight's decay starts where the gate opened (poi), so the
    trained head differs from the paper's decay over the run; modes without a gate train as before."""
    from pipeline.scr.poi_filter import PoIFilter
    from pipeline.scr.train import decay_start

    cfg = SCRConfig.from_dict({"mode": "poi", "w_decay_from": "gate", "iterations": 20})
    filt = PoIFilter(torch.tensor([False, True]), "poi", earliest=6, latest=16)
    assert filt.gate_at is None
    assert [decay_start(cfg, filt, it) for it in (0, 7)] == [0, 7]  # shut: start = now, the weight is w_max
    filt.gate_at = 9  # opened at 9
    assert [decay_start(cfg, filt, it) for it in (9, 15)] == [9, 9]
    assert decay_start(SCRConfig.from_dict({"mode": "poi", "iterations": 20}), filt, 15) == 0  # default: start
    with pytest.raises(Exception, match="w_decay_from"):
        SCRConfig.from_dict({"w_decay_from": "middle"})

    mapping, novel = tiny_scene
    poi = dict(TINY, mode="poi", iterations=20, warmup_fraction=0.25, tau_r=1e6, hold_novel_until_gate=True)
    run = train_scr(poi, mapping, novel)
    gated = train_scr(dict(poi, w_decay_from="gate"), mapping, novel)
    assert gated.gate_opened_at == run.gate_opened_at is not None
    diff = [not torch.equal(v, gated.head.state_dict()[k]) for k, v in run.head.state_dict().items()]
    assert any(diff)  # after the gate the novel pixels weigh more: another head
    base = dict(TINY, mode="base", iterations=12)
    a, b = train_scr(base, mapping, novel), train_scr(dict(base, w_decay_from="gate"), mapping, novel)
    for k, v in a.head.state_dict().items():
        assert torch.equal(v, b.head.state_dict()[k]), k


def test_hooks_see_the_encoding_the_gate_and_the_end(tiny_scene):
    """train_scr's hooks: before the buffer is encoded, at the start, at the end of the iteration
    at which the gate opened (its state: the iterations done, the filter's gate_at) and at the end;
    a hook that does nothing leaves the run as it is."""
    from pipeline.scr.train import TrainHook

    class Record(TrainHook):
        def __init__(self):
            self.seen = []

        def before_encoding(self, cfg):
            self.seen.append("encoding")

        def on_start(self, state):
            self.seen.append(("start", state.start, state.iteration))

        def on_gate_open(self, state):
            self.seen.append(("gate", state.iteration, state.filt.gate_at))

        def on_end(self, state, status):
            self.seen.append((status, state.iteration))

    mapping, novel = tiny_scene
    cfg = dict(TINY, mode="poi", iterations=20, warmup_fraction=0.25, tau_r=1e6, hold_novel_until_gate=True)
    rec = Record()
    res = train_scr(cfg, mapping, novel, hooks=[rec, TrainHook()])
    gate = res.gate_opened_at
    assert gate == 5  # tau_r so large the gate opens at the earliest iteration
    assert rec.seen == ["encoding", ("start", 0, 0), ("gate", gate + 1, gate), ("finished", 20)]
    plain = train_scr(cfg, mapping, novel)
    for k, v in plain.head.state_dict().items():
        assert torch.equal(v, res.head.state_dict()[k]), k


@pytest.mark.slow
def test_base_fork_at_the_gate_equals_a_base_run_from_the_start(tiny_scene, tmp_path):
    """BaseFork: a poi run that holds its novel pixels trains as base mode up to its gate, so the
    state it hands over there is base's own: base resumes from it (its key's checkpoint) and ends
    bit-identical to a base run from the first iteration, history included (one thread throughout:
    thread counts may change float rounding). Where no fork is possible the signal says why."""
    import json as _json

    from pipeline.scr.base_fork import BaseFork

    mapping, novel = tiny_scene
    poi = dict(TINY, mode="poi", iterations=20, warmup_fraction=0.25, tau_r=1e6, hold_novel_until_gate=True)
    fork = BaseFork(tmp_path / "base", tmp_path / "fork.json", threads_after=1)
    rep = Reporter(tmp_path / "poi")
    forked = train_scr(poi, mapping, novel, reporter=rep, hooks=[fork])
    gate = forked.gate_opened_at
    assert gate is not None and 0 < gate < 19
    assert _json.loads(fork.signal.read_text()) == {"forked_at": gate + 1, "reason": ""}
    assert [p.name for p in fork.workdir.glob("checkpoint-*.pt")] and any("forked at" in m for m in rep.messages)
    plain = train_scr(poi, mapping, novel)  # the fork does not change the poi run
    for k, v in plain.head.state_dict().items():
        assert torch.equal(v, forked.head.state_dict()[k]), k

    base = dict(poi, mode="base")
    rep_b = Reporter(fork.workdir)
    resumed = train_scr(base, mapping, [], reporter=rep_b)
    assert f"resumed from iteration {gate + 1}" in rep_b.messages
    assert any(m.startswith("loaded feature buffer") for m in rep_b.messages)  # handed over, not encoded
    scratch = train_scr(base, mapping, [], workdir=tmp_path / "scratch")
    for k, v in scratch.head.state_dict().items():
        assert torch.equal(v, resumed.head.state_dict()[k]), k
    assert resumed.history == scratch.history
    own, = (tmp_path / "scratch").glob("buffer-*.pt")
    handed = fork.workdir / own.name  # the same key: base's own buffer file name
    a, b = torch.load(own, weights_only=False), torch.load(handed, weights_only=False)
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], torch.Tensor):
            assert torch.equal(a[k].nan_to_num(), b[k].nan_to_num()), k
        else:
            assert a[k] == b[k], k

    # a base run already past the gate keeps its checkpoint; the poi run says so and keeps its threads
    train_scr(poi, mapping, novel, hooks=[BaseFork(fork.workdir, fork.signal, threads_after=2)])
    assert torch.get_num_threads() == 1
    assert _json.loads(fork.signal.read_text())["forked_at"] is None
    assert "already" in _json.loads(fork.signal.read_text())["reason"]
    for mode_cfg, why in ((dict(poi, hold_novel_until_gate=False), "holds the novel pixels"),
                          (dict(poi, mode="poa"), "holds the novel pixels")):
        train_scr(mode_cfg, mapping, novel, hooks=[BaseFork(tmp_path / "x", tmp_path / "no.json")])
        assert why in _json.loads((tmp_path / "no.json").read_text())["reason"]
        assert not (tmp_path / "x").exists() or not list((tmp_path / "x").glob("checkpoint-*"))


def test_bad_config_and_missing_novel_views(tiny_scene):
    mapping, _ = tiny_scene
    with pytest.raises(InputError, match="unknown settings.*head_depth"):
        SCRConfig.from_dict({"head_depth": 3})
    with pytest.raises(InputError, match="mode 'poi' needs novel views"):
        train_scr(dict(TINY, mode="poi"), mapping, [])
    with pytest.raises(InputError, match=r"scr\.mode: must be one of base, poa, por, poi \(got 'all'\)"):
        SCRConfig.from_dict({"mode": "all"})


def _write_npz(path, rgb, view, alpha=None):
    arrays = dict(rgb=rgb, K=view.camera.K, R=view.R, t=view.t)
    if alpha is not None:
        arrays["alpha"] = alpha
    np.savez(path, **arrays)


def test_job_entry_point_progress_cancel_and_outputs(redkitchen, tmp_path):
    params = {"dataset_7scenes": str(redkitchen), "mapping_frames": [0, 50, 200],
              "config": dict(TINY, mode="base", buffer=dict(image_height=120, samples_per_image=128))}
    cancel = Reporter(tmp_path / "job1", stop_after_checks=0)
    assert run_job(params, cancel) == {"status": "cancelled", "iteration": 0}

    rep = Reporter(tmp_path / "job2")
    out = run_job(params, rep)
    assert out["status"] == "finished" and out["iterations"] == 30
    steps = [s for s, _, _ in rep.steps]
    assert steps == list(range(5, 31, 5)) and all(t == 30 for _, t, _ in rep.steps)
    assert {"loss", "poi_fraction"} <= set(rep.steps[-1][2])
    assert out["novel_total"] == 0 and "poi_exports" not in out
    head = head_from_state(torch.load(out["head"], weights_only=False))
    assert torch.isfinite(head(torch.randn(3, 64))).all()
    with pytest.raises(InputError, match="mode 'poi' needs novel views"):  # PoI runs through the train stage
        run_job(dict(params, config=dict(params["config"], mode="poi")), Reporter(tmp_path / "job3"))
    with pytest.raises(InputError, match="missing 'capture'"):
        run_job({"config": {}}, Reporter(tmp_path / "job4"))


def test_job_reads_a_capture_json(redkitchen, tmp_path):
    from pipeline.core.capture import Capture, write_capture_json

    cap = load_7scenes(redkitchen, frames=[0, 40])
    for v in cap.views:
        v.image_path = str(redkitchen / v.image_path)  # absolute: the JSON lives elsewhere
    path = write_capture_json(tmp_path / "capture.json", Capture(views=cap.views))
    rep = Reporter(tmp_path / "job")
    out = run_job({"capture": str(path), "config": dict(TINY, iterations=10, buffer=dict(image_height=120,
                                                                                       samples_per_image=64))}, rep)
    assert out["status"] == "finished" and out["novel_total"] == 0
    from pipeline.scr.buffer import BufferConfig, resolved_passes

    passes = resolved_passes(BufferConfig(image_height=120, samples_per_image=64), 2)
    assert passes > 1  # auto: ACE-style augmented passes fill a small capture's buffer
    assert any(f"{2 * 64 * passes} entries" in m for m in rep.messages)  # 2 images x 64 samples x passes


@pytest.mark.slow
def test_distributed_two_cpu_processes_match_single_process(tiny_scene, tmp_path):
    mapping, novel = tiny_scene
    files = []
    for i, vi in enumerate(mapping):
        p = tmp_path / f"m{i}.npz"
        _write_npz(p, vi.rgb, vi.view)
        files.append(str(p))
    # fp32 for a tight comparison: DDP changes only the order of the gradient sums.
    cfg = dict(TINY, iterations=20, autocast=False)
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    results = {}
    for name, launcher in (("ddp", [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2",
                                    "--master_port=29517"]),
                           ("single", [sys.executable])):
        spec = tmp_path / f"{name}.json"
        spec.write_text(json.dumps({"config": cfg, "mapping": files, "workdir": str(tmp_path / name)}))
        proc = subprocess.run([*launcher, "-m", "pipeline.scr.train", str(spec)], cwd=ROOT, env=env,
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-3000:]
        head = head_from_state(torch.load(tmp_path / name / "head.pt", weights_only=False))
        (ckpt,) = (tmp_path / name).glob("checkpoint-*.pt")  # final fp32 weights
        head.load_state_dict(torch.load(ckpt, weights_only=False)["head"])
        results[name] = head
    x = torch.randn(500, 64, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        a, b = results["ddp"](x), results["single"](x)
    # Tolerance: 1 mm on predicted coordinates after 20 fp32 steps (only summation order differs).
    assert (a - b).abs().max() < 1e-3, float((a - b).abs().max())
    assert (a - results["single"].mean).abs().max() > 0.01  # the heads did train away from the mean


@pytest.mark.slow
def test_depth_term_teaches_the_depth_that_reprojection_leaves_open(tiny_scene):
    """scr.depth_weight on a capture with registered depth (here the synthetic room's exact depth):
    the head's mapping predictions end up much nearer their depth points than with ACE's loss
    alone, at the same reprojection quality; without depth maps the setting says so and trains RGB only."""
    from pipeline.scr.buffer import BufferConfig, build_buffer
    from pipeline.scr.encoder import load_encoder

    mapping, _ = tiny_scene
    depths = {m.view.name: render(m.view)[1] for m in mapping}
    cfg = dict(TINY, iterations=600, batch_size=1024, head_width=128, checkpoint_every=0)
    buf = build_buffer(load_encoder("xfeat"), mapping, [], BufferConfig(**cfg["buffer"]), seed=0, depths=depths)
    has = torch.isfinite(buf.target).all(1)
    assert float(has.float().mean()) > 0.9

    def distance_to_depth(depth_weight):
        res = train_scr(dict(cfg, depth_weight=depth_weight), mapping, [], buffer=buf)
        with torch.no_grad():
            pred = res.head(buf.features[has].float())
        final = res.history[-1]["median_error_px"]
        return float((pred - buf.target[has]).norm(dim=1).median()), final

    plain, plain_px = distance_to_depth(0.0)
    with_depth, depth_px = distance_to_depth(1.0)
    print(f"median distance to the depth point: ACE's loss {plain:.3f} m ({plain_px:.1f} px), "
          f"with the depth term {with_depth:.3f} m ({depth_px:.1f} px)")
    assert with_depth < 0.5 * plain and with_depth < 0.15
    assert depth_px < 2 * plain_px + 2  # the rays are not given up for it
    rep = Reporter("/nonexistent")
    train_scr(dict(TINY, iterations=5, checkpoint_every=0, depth_weight=1.0), mapping, [], reporter=rep)
    assert any("no mapping view has a registered depth map" in m for m in rep.messages)
