"""FisherRF next-best-view selection.

Part 1 tests the scoring maths (probe estimate of diag(J^T J), greedy accumulation) with a tiny
differentiable stand-in renderer defined below: it is NOT the project's renderer, only a smooth
function of the same four parameter groups, small enough for an exact Jacobian.
Part 2 uses the real renderer (pipeline.gaussians.render.render) on a constructed scene where half
of the Gaussians are seen by few mapping views.
"""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from pipeline.core.camera import PinholeCamera, look_at_pose  # noqa: E402
from pipeline.core.capture import Capture, View  # noqa: E402
from pipeline.core.errors import StageError  # noqa: E402
from pipeline.views.fisher import FISHER_PARAMETERS, information_gain, select_next_best_views, view_fisher  # noqa: E402
from pipeline.gaussians.model import GaussianModel  # noqa: E402
from pipeline.views.sampling import frustum_counts  # noqa: E402

torch.set_num_threads(2)
CAM = PinholeCamera(16, 12, 14.0, 14.0, 8.0, 6.0)


def stand_in_render(model, camera, R, t):
    """Stand-in renderer for the maths tests only: additive isotropic splats, no occlusion."""
    R = torch.as_tensor(R, dtype=torch.float32)
    t = torch.as_tensor(t, dtype=torch.float32)
    Xc = model.means @ R.T + t
    z = Xc[:, 2].clamp_min(1e-3)
    u = camera.fx * Xc[:, 0] / z + camera.cx
    v = camera.fy * Xc[:, 1] / z + camera.cy
    sigma = camera.fx * model.log_scales.mean(1).exp() / z
    ys, xs = torch.meshgrid(torch.arange(camera.height) + 0.5, torch.arange(camera.width) + 0.5, indexing="ij")
    d2 = (xs[..., None] - u) ** 2 + (ys[..., None] - v) ** 2
    w = torch.sigmoid(model.opacity_logits) * torch.exp(-0.5 * d2 / sigma**2)  # (H, W, N)
    rgb = w @ (0.28 * model.sh[:, 0] + 0.5)
    alpha = 1 - torch.exp(-w.sum(-1))
    return {"rgb": rgb, "alpha": alpha, "depth": (w * z).sum(-1) / (w.sum(-1) + 1e-8)}


def random_model(n, seed, centre=(0, 0, 3.0), spread=0.6, scale=0.15):
    g = torch.Generator().manual_seed(seed)
    means = torch.tensor(centre, dtype=torch.float32) + spread * (torch.rand(n, 3, generator=g) - 0.5) * 2
    quats = torch.zeros(n, 4)
    quats[:, 0] = 1
    log_scales = torch.full((n, 3), float(np.log(scale)))
    return GaussianModel(means, quats, log_scales, torch.zeros(n), torch.randn(n, 1, 3, generator=g), 0)


def look(eye, target, name="v", cam=CAM):
    R, t = look_at_pose(eye, target, up=(0, -1, 0))
    return View(name, cam, R, t)


def exact_fisher(model, view):
    """diag(J^T J) from the full Jacobian of the stand-in render."""
    base = model.detach()
    flat = [getattr(base, n).reshape(-1) for n in FISHER_PARAMETERS]
    sizes = [f.numel() for f in flat]

    def f(*xs):
        parts = {n: x.reshape(getattr(base, n).shape) for n, x in zip(FISHER_PARAMETERS, xs)}
        m = GaussianModel(parts["means"], base.quats, parts["log_scales"], parts["opacity_logits"], parts["sh"], 0)
        return stand_in_render(m, view.camera, view.R, view.t)["rgb"].reshape(-1)

    J = torch.autograd.functional.jacobian(f, tuple(flat))
    assert [j.shape[1] for j in J] == sizes
    return torch.cat([(j**2).sum(0) for j in J])


def test_probe_estimate_matches_exact_diagonal_fisher():
    model = random_model(6, seed=0)
    view = look([0.2, -0.1, 0.0], [0, 0, 3.0])
    exact = exact_fisher(model, view)
    est = view_fisher(model, view, render_fn=stand_in_render, long_side=16, probes=600, seed=1)
    assert est.shape == exact.shape
    assert float(est.sum()) == pytest.approx(float(exact.sum()), rel=0.05)
    big = exact > exact.max() * 1e-2
    rel = (est[big] - exact[big]).abs() / exact[big]
    assert float(rel.median()) < 0.1  # per-entry error ~ sqrt(2 / probes)
    assert np.corrcoef(est.numpy(), exact.numpy())[0, 1] > 0.98


def test_probe_estimate_is_deterministic_per_seed():
    model = random_model(6, seed=0)
    view = look([0.0, 0.0, 0.0], [0, 0, 3.0])
    a = view_fisher(model, view, render_fn=stand_in_render, long_side=16, probes=2, seed=5)
    b = view_fisher(model, view, render_fn=stand_in_render, long_side=16, probes=2, seed=5)
    c = view_fisher(model, view, render_fn=stand_in_render, long_side=16, probes=2, seed=6)
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_information_gain_formula():
    Hc = torch.tensor([[1.0, 0.0, 2.0], [0.0, 3.0, 0.0]]).to(torch.bfloat16)
    Ht = torch.tensor([1.0, 0.0, 3.0], dtype=torch.float64)
    np.testing.assert_allclose(information_gain(Hc, Ht, lam=1.0), [1 / 2 + 2 / 4, 3.0])


def test_greedy_adds_each_pick_to_the_accumulated_information():
    """Three clusters; the mapping view sees A. After picking one of two views of B, the other view
    of B adds little, so the view of the unseen cluster C comes next, although alone it scores
    below both B views."""
    parts = [random_model(8, seed=s, centre=(x, 0, 4), spread=0.4) for s, x in ((1, -4.0), (2, 0.0), (3, 4.0))]
    model = GaussianModel(*(torch.cat([getattr(p, n) for p in parts]) for n in GaussianModel.PARAMETER_NAMES),
                          sh_degree=0)
    model.opacity_logits[16:] -= 1.0  # C is fainter: alone it is worth less than a B view
    see_a = look([-4, 0, 2], [-4, 0, 4], "A")
    cands = [look([-4.05, 0, 2], [-4, 0, 4], "A2"), look([0, 0, 2], [0, 0, 4], "B"),
             look([0.05, 0.02, 2], [0, 0, 4], "B2"), look([4, 0, 2], [4, 0, 4], "C")]
    assert frustum_counts(model.means.numpy(), [cands[1]]).tolist() == [0] * 8 + [1] * 8 + [0] * 8
    kw = dict(render_fn=stand_in_render, long_side=16, probes=8, seed=0)
    alone = [select_next_best_views(model, [see_a], [c], 1, return_scores=True, **kw)[1][0] for c in cands]
    assert min(alone[1], alone[2]) > alone[3] > 100 * alone[0]
    picks, scores = select_next_best_views(model, [see_a], cands, 3, return_scores=True, **kw)
    names = [cands[i].name for i in picks]
    assert names[0] in ("B", "B2") and names[1] == "C"
    assert scores[0] > scores[1] > scores[2]


def test_memory_budget_is_a_clear_error():
    model = random_model(6, seed=0)
    with pytest.raises(StageError, match="use fewer candidates"):
        select_next_best_views(model, [], [look([0, 0, 0], [0, 0, 3])] * 10, 2, render_fn=stand_in_render,
                               memory_budget=100)


# ---------------------------------------------------------------- real renderer

from pipeline.views.sampling import SamplingSettings, make_constraints, rendered_geometry, sample_novel_views, sample_poses  # noqa: E402

SMALL = PinholeCamera(40, 30, 36.0, 36.0, 20.0, 15.0)
A_CENTRE, B_CENTRE = np.array([-2.0, 0.0, 4.0]), np.array([2.0, 0.0, 4.0])


def two_cluster_model(n_per_cluster=60, seed=0):
    a = random_model(n_per_cluster, seed, centre=tuple(A_CENTRE), spread=0.5, scale=0.08)
    b = random_model(n_per_cluster, seed + 1, centre=tuple(B_CENTRE), spread=0.5, scale=0.08)
    model = GaussianModel(*(torch.cat([getattr(a, n), getattr(b, n)]) for n in GaussianModel.PARAMETER_NAMES),
                          sh_degree=0)
    model.opacity_logits += 1.5
    return model


def two_cluster_capture(model):
    """Seven mapping views: six look at cluster A, one at cluster B (B is seen by few views)."""
    rng = np.random.default_rng(0)
    views = []
    for i in range(6):
        eye = A_CENTRE + np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3), -2.5])
        views.append(look(eye, A_CENTRE + rng.uniform(-0.1, 0.1, 3), f"map_a{i}", SMALL))
    views.append(look(B_CENTRE + np.array([0.0, 0.0, -2.5]), B_CENTRE, "map_b", SMALL))
    return Capture(views=views, points=model.means.numpy().astype(np.float64), source="two clusters")


def looks_at_b(views, model):
    n = model.num_gaussians // 2
    means = model.means.numpy()
    return np.array([frustum_counts(means[n:], [v]).sum() > frustum_counts(means[:n], [v]).sum() for v in views])


def test_fisher_views_look_at_the_rarely_seen_half_more_often_than_random_candidates():
    """Real renderer: FisherRF picks favour the cluster few mapping views see."""
    from pipeline.gaussians.render import render

    model = two_cluster_model()
    capture = two_cluster_capture(model)
    mapping = capture.views
    settings = SamplingSettings(max_translation=1.2, max_rotation_deg=20, margin=1.5, min_distance=0.5,
                                min_coverage=0.02, fisher_resolution=40)
    cons = make_constraints(capture, mapping, settings)
    candidates = sample_poses(mapping, 28, cons, np.random.default_rng(1), neighbours=0, rotation_weight=0.5,
                              max_translation=1.2, max_rotation_deg=20, max_tries=2000)
    random_fraction = looks_at_b(candidates, model).mean()
    picks = select_next_best_views(model, mapping, candidates, 6, render_fn=render, long_side=40, probes=2, seed=0)
    fisher_fraction = looks_at_b([candidates[i] for i in picks], model).mean()
    print(f"views looking at the rarely seen half: Fisher {fisher_fraction:.2f}, random {random_fraction:.2f}")
    assert 0 < random_fraction < 0.4
    assert fisher_fraction >= 2.0 * random_fraction


def test_fisher_strategy_end_to_end_obeys_the_rendered_constraints():
    from pipeline.gaussians.render import render

    model = two_cluster_model()
    capture = two_cluster_capture(model)
    settings = SamplingSettings(strategy="fisher", count=4, candidates=16, seed=3, max_translation=0.6,
                                max_rotation_deg=10, margin=1.0, min_distance=1.0, min_coverage=0.05,
                                fisher_resolution=40, fisher_probes=1)
    novel = sample_novel_views(capture, settings, model=model)
    again = sample_novel_views(capture, settings, model=model)
    assert [v.name for v in novel] == [f"novel_{i:05d}" for i in range(4)]
    assert all(v.kind == "novel" for v in novel)
    np.testing.assert_array_equal([v.t for v in novel], [v.t for v in again])
    lo = capture.centres.min(0) - 1.0
    hi = capture.centres.max(0) + 1.0
    for v in novel:
        assert np.all(v.centre >= lo) and np.all(v.centre <= hi)
        nearest, coverage = rendered_geometry(model, v, render, 40)
        assert nearest >= 1.0 and coverage >= 0.05


def test_fisher_job_entry_writes_the_picked_views(tmp_path):
    """The background job's entry point (``sampling.run_fisher_job``), run in-process with the real job reporter
    and a real .ply: reads its input file, writes the picked views atomically, reports progress."""
    import json

    from pipeline.views.sampling import run_fisher_job as run_job, write_fisher_job_input
    from pipeline.gaussians.model import write_ply
    from pipeline.workspace.job import JobReporter
    from pipeline.views.sampling import views_from_json

    model = two_cluster_model(30)
    capture = two_cluster_capture(model)
    write_ply(tmp_path / "model.ply", model)
    settings = SamplingSettings(strategy="fisher", count=2, candidates=6, seed=1, max_translation=0.5, margin=1.0,
                                min_distance=0.5, min_coverage=0.02, fisher_resolution=24, fisher_probes=1)
    keep = capture.views[:1]
    keep = [View("novel_00007", v.camera, v.R, v.t, kind="novel") for v in keep]
    write_fisher_job_input(tmp_path / "in.json", capture, settings, keep)
    reporter = JobReporter(tmp_path, kind="fisher_views")
    result = run_job({"input": str(tmp_path / "in.json"), "model": str(tmp_path / "model.ply"),
                      "output": str(tmp_path / "out.json")}, reporter)
    views = views_from_json(json.loads((tmp_path / "out.json").read_text()))
    assert result["count"] == 1 and [v.name for v in views] == ["novel_00008"]  # count includes the kept view
    assert views[0].camera == SMALL and views[0].kind == "novel"
    steps = [json.loads(line) for line in (tmp_path / "progress.jsonl").read_text().splitlines()]
    assert any(s["type"] == "progress" for s in steps)
    with pytest.raises(Exception, match="needs a Gaussian model"):
        run_job({"input": str(tmp_path / "in.json"), "model": str(tmp_path / "none.ply"),
                 "output": str(tmp_path / "out2.json")}, reporter)
    assert not (tmp_path / "out2.json").exists()
