"""3DGS trainer: losses, exposure model, densification, checkpoints, and end-to-end quality."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from pipeline.core.camera import PinholeCamera, look_at_pose
from pipeline.core.errors import ConfigError, InputError
from pipeline.gaussians.exposure import ExposureModel, load_exposure_model, luminance_histogram, save_exposure_model
from pipeline.gaussians import config as gc
from pipeline.gaussians import losses
from pipeline.gaussians import train as gt
from pipeline.gaussians.strategy import DefaultStrategy, DensifyStats, reset_opacity
from pipeline.io.images import load_image

# The 150-iteration trainer tests' own schedule (densifying from step 2, every 20) and SH degree:
# the pipeline's short-run floors (gaussians.config.schedule) would not densify a 150-step run at all.
SHORT_RUN = dict(sh_degree=3, densify_from=2, densify_every=20, max_side=0)

torch.set_num_threads(2)


# ----------------------------------------------------------------------------- losses

def _ssim_opencv(a: np.ndarray, b: np.ndarray) -> float:
    """Independent SSIM: OpenCV filtering with the same 11x11 / 1.5 Gaussian and zero borders."""
    g = cv2.getGaussianKernel(11, 1.5)
    k = g @ g.T
    f = lambda x: cv2.filter2D(x, cv2.CV_64F, k, borderType=cv2.BORDER_CONSTANT)  # noqa: E731
    a, b = a.astype(np.float64), b.astype(np.float64)
    mu1, mu2 = f(a), f(b)
    s1, s2, s12 = f(a * a) - mu1 ** 2, f(b * b) - mu2 ** 2, f(a * b) - mu1 * mu2
    C1, C2 = 0.01 ** 2, 0.03 ** 2
    m = ((2 * mu1 * mu2 + C1) * (2 * s12 + C2)) / ((mu1 ** 2 + mu2 ** 2 + C1) * (s1 + s2 + C2))
    return float(m.mean())


def test_ssim_matches_an_independent_opencv_implementation():
    rng = np.random.default_rng(0)
    a = cv2.GaussianBlur(rng.uniform(0, 1, (40, 56, 3)), (5, 5), 1.0)
    b = np.clip(a + rng.normal(0, 0.05, a.shape), 0, 1)
    ours = float(losses.ssim(torch.tensor(a, dtype=torch.float64), torch.tensor(b, dtype=torch.float64)))
    assert ours == pytest.approx(_ssim_opencv(a, b), abs=1e-9)
    assert 0.3 < ours < 0.99
    assert float(losses.ssim(torch.tensor(a), torch.tensor(a))) == pytest.approx(1.0, abs=1e-9)


def test_photometric_loss_is_l1_plus_weighted_dssim():
    rng = np.random.default_rng(1)
    a = torch.tensor(rng.uniform(0, 1, (24, 32, 3)), dtype=torch.float64)
    b = (a + 0.1).clamp(0, 1)
    l1 = float((a - b).abs().mean())
    s = float(losses.ssim(a, b))
    assert float(losses.photometric_loss(a, b, 0.2)) == pytest.approx(0.8 * l1 + 0.2 * (1 - s), rel=1e-12)
    assert float(losses.photometric_loss(a, a, 0.2)) == pytest.approx(0.0, abs=1e-12)
    assert losses.psnr(np.zeros((4, 4, 3)), np.full((4, 4, 3), 0.1)) == pytest.approx(20.0)


def test_masked_psnr_counts_only_the_masked_pixels():
    target = np.full((4, 4, 3), 0.1)
    render = target.copy()
    render[:, :2] = 0.0  # wrong by 0.1 on the left half, exact on the right
    mask = np.zeros((4, 4), bool)
    mask[:, 2:] = True
    assert losses.psnr(render, target, mask) == float("inf")
    assert losses.psnr(render, target, ~mask) == pytest.approx(20.0)
    assert losses.psnr(render, target) == pytest.approx(20.0 + 10 * np.log10(2))
    assert np.isnan(losses.psnr(render, target, np.zeros((4, 4), bool)))
    with pytest.raises(ValueError, match="mask of shape"):
        losses.psnr(render, target, np.ones((2, 2), bool))


# ----------------------------------------------------------------------------- schedule and images

def test_depth_loss_is_the_relative_error_where_target_and_render_exist():
    depth = torch.tensor([[2.0, 3.0], [1.0, 5.0]], requires_grad=True)
    alpha = torch.tensor([[1.0, 0.9], [0.2, 1.0]])
    target = torch.tensor([[2.5, 3.0], [4.0, 0.0]])  # (1, 0): barely covered; (1, 1): unknown depth
    loss = losses.depth_loss(depth, alpha, target)
    assert loss.item() == pytest.approx((0.5 / 2.5 + 0.0) / 2)
    loss.backward()
    assert depth.grad[1, 0] == 0 and depth.grad[1, 1] == 0 and depth.grad[0, 0] < 0
    assert losses.depth_loss(depth, alpha, torch.zeros(2, 2)).item() == 0.0
    cfg = gt.TrainConfig(iterations=100, lambda_depth=0.5)
    assert gc.depth_weight(cfg, 0) == pytest.approx(0.5) and gc.depth_weight(cfg, 100) == pytest.approx(0.005)
    assert gc.depth_weight(gt.TrainConfig(iterations=100), 50) == 0.0


def test_schedule_compresses_inria_fractions_and_lr_decays_to_final():
    cfg = gt.TrainConfig.for_iterations(3000, sh_degree=3)
    assert (cfg.densify_from, cfg.densify_until, cfg.densify_every, cfg.opacity_reset_every,
            cfg.sh_increase_every) == (50, 1500, 50, 500, 100)
    assert gt.TrainConfig(iterations=3000, sh_degree=3) == cfg  # unset schedule fields follow iterations
    full = gt.TrainConfig.for_iterations(30_000)
    assert (full.densify_every, full.opacity_reset_every, full.densify_until) == (100, 3000, 15_000)
    assert [gc.active_sh_degree(cfg, i) for i in (0, 99, 100, 250, 2999)] == [0, 0, 1, 2, 3]
    assert gc.position_lr(cfg, 0, 2.0) == pytest.approx(1.6e-4 * 2.0)
    assert gc.position_lr(cfg, 3000, 2.0) == pytest.approx(1.6e-6 * 2.0)
    assert gc.position_lr(cfg, 1500, 2.0) == pytest.approx(math.sqrt(1.6e-4 * 1.6e-6) * 2.0)
    with pytest.raises(ConfigError, match="unknown training settings: bogus"):
        gt.TrainConfig.from_dict({"bogus": 1})


def test_load_image_at_reduced_resolution_and_bad_files(tmp_path):
    img = np.zeros((48, 64, 3), np.uint8)
    img[:, :32] = (255, 0, 0)  # left half red (RGB)
    cv2.imwrite(str(tmp_path / "a.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    cfg = gt.TrainConfig(max_side=32)
    cam = PinholeCamera(64, 48, 50, 50, 32, 24)
    assert gt.training_size(cam, cfg) == (32, 24)
    small = load_image(tmp_path / "a.png", gt.training_size(cam, cfg))
    assert small.shape == (24, 32, 3) and small.dtype == np.float32
    assert np.allclose(small[:, :16], (1, 0, 0)) and np.allclose(small[:, 16:], 0)
    (tmp_path / "bad.png").write_bytes(b"not an image")
    with pytest.raises(InputError, match="bad.png: cannot decode image"):
        load_image(tmp_path / "bad.png")
    with pytest.raises(InputError, match="missing.png: image file not found"):
        load_image(tmp_path / "missing.png")


# ----------------------------------------------------------------------------- exposure model

def test_luminance_histogram_bins_rec601_luma():
    img = np.zeros((2, 5, 3), np.float32)
    img[0, :] = (1.0, 1.0, 1.0)  # Y = 1.0 -> last bin
    img[1, :2] = (1.0, 0.0, 0.0)  # Y = 0.299 -> bin 2
    img[1, 2:4] = (0.0, 1.0, 0.0)  # Y = 0.587 -> bin 5
    img[1, 4] = (0.0, 0.0, 1.0)  # Y = 0.114 -> bin 1
    h = luminance_histogram(img).numpy()
    assert h.shape == (10,)
    assert np.allclose(h, np.array([0, 1, 2, 0, 0, 2, 0, 0, 0, 5]) / 10.0)


def test_exposure_model_starts_at_identity_and_learns_exposure_from_histograms():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    base = torch.tensor(rng.uniform(0.1, 0.6, (16, 16, 3)), dtype=torch.float32)
    model = ExposureModel()
    assert torch.equal(model(base, luminance_histogram(base)), base)
    # images of one scene under different exposure gains; the render (base) must be mapped to each
    gains = [0.7, 0.85, 1.15, 1.3]
    targets = [(base * g).clamp(0, 1) for g in gains]
    hists = [luminance_histogram(t) for t in targets]
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    for _ in range(300):
        opt.zero_grad()
        loss = sum(((model(base, h) - t) ** 2).mean() for h, t in zip(hists, targets))
        loss.backward()
        opt.step()
    with torch.no_grad():
        for g, h, tgt in zip(gains, hists, targets):
            err = float((model(base, h) - tgt).abs().mean())
            assert err < 0.2 * float((base - tgt).abs().mean()), g
            A = model.affine(h)
            assert float(torch.diagonal(A[:, :3]).mean()) == pytest.approx(g, abs=0.06)


def test_exposure_model_file_round_trip_and_bad_file(tmp_path):
    torch.manual_seed(1)
    model = ExposureModel(hidden=16)
    for p in model.parameters():
        torch.nn.init.normal_(p)
    model.centre.normal_()
    path = save_exposure_model(model, tmp_path / "sub" / "exposure.pt")
    back = load_exposure_model(path)
    h = luminance_histogram(np.random.default_rng(0).uniform(0, 1, (8, 8, 3)))
    assert torch.equal(back.affine(h), model.affine(h)) and torch.equal(back.centre, model.centre)
    rgb = torch.rand(4, 4, 3)
    assert torch.equal(back(rgb, h), model(rgb, h))
    assert [p.name for p in (tmp_path / "sub").iterdir()] == ["exposure.pt"]  # no temp files left
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(InputError, match="junk.pt: not a readable exposure model"):
        load_exposure_model(tmp_path / "junk.pt")


def test_exposure_transforms_are_centred_on_the_training_images():
    """The training images' mean transform is the identity at every step (colours carry the
    capture's average exposure, so plain renders are not colour-shifted), and freezing the centre
    for rendering changes no transform."""
    torch.manual_seed(2)
    rng = np.random.default_rng(2)
    hists = [luminance_histogram(rng.uniform(0, g, (12, 12, 3))) for g in (0.4, 0.7, 1.0, 1.0)]
    model = ExposureModel(hidden=16)
    for p in model.parameters():
        torch.nn.init.normal_(p, std=0.5)
    uncentred = torch.stack([model.affine(h) for h in hists]).mean(0)
    assert (uncentred - torch.eye(3, 4)).abs().max().item() > 1e-3  # random weights: not centred
    model.set_reference(hists)
    affines = torch.stack([model.affine(h) for h in hists])
    assert torch.allclose(affines.mean(0), torch.eye(3, 4), atol=1e-6)
    assert (affines[0] - affines[2]).abs().max().item() > 1e-3  # the images still differ
    affines.sum().backward()  # the centre follows the MLP (gradients flow through it)
    assert model.mlp[0].weight.grad is not None
    other = luminance_histogram(rng.uniform(0, 0.5, (12, 12, 3)))
    before = [model.affine(h).detach() for h in hists + [other]]
    model.freeze_centre()
    for h, a in zip(hists + [other], before):
        assert torch.allclose(model.affine(h), a, atol=1e-6)


# ----------------------------------------------------------------------------- densification

def _params(means, log_scale, opacity=0.5, degree=1):
    n = len(means)
    q = torch.zeros(n, 4)
    q[:, 0] = 1
    return {"means": torch.nn.Parameter(torch.tensor(means, dtype=torch.float32)),
            "quats": torch.nn.Parameter(q),
            "log_scales": torch.nn.Parameter(torch.tensor(log_scale, dtype=torch.float32).reshape(n, 1).repeat(1, 3)),
            "opacity_logits": torch.nn.Parameter(torch.logit(torch.tensor(opacity, dtype=torch.float32)).expand(n).clone()),
            "sh_dc": torch.nn.Parameter(torch.arange(n, dtype=torch.float32).reshape(n, 1, 1).repeat(1, 1, 3)),
            "sh_rest": torch.nn.Parameter(torch.zeros(n, (degree + 1) ** 2 - 1, 3))}


def test_densify_clones_small_splits_large_and_prunes_transparent():
    extent = 1.0
    cfg = gt.TrainConfig(densify_grad_threshold=1e-3, percent_dense=0.01, prune_opacity=0.005)
    # 0: small + high gradient (clone), 1: large + high gradient (split), 2: low gradient (kept),
    # 3: transparent (pruned)
    params = _params([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], [math.log(0.005), math.log(0.1), math.log(0.005), math.log(0.005)])
    with torch.no_grad():
        params["opacity_logits"][3] = float(torch.logit(torch.tensor(0.001)))
    opt = gt.make_optimizer(params, cfg, extent)
    # one real Adam step so that moments exist
    loss = sum((p ** 2).sum() for p in params.values())
    loss.backward()
    opt.step()
    opt.zero_grad()
    big_scale = params["log_scales"][1].detach().exp().clone()
    stats = DensifyStats.zeros(4)
    stats.add(torch.tensor([2e-3, 2e-3, 1e-4, 1e-4]), torch.ones(4, dtype=torch.bool), torch.ones(4))
    stats.add(torch.tensor([2e-3, 2e-3, 1e-4, 1e-4]), torch.tensor([True, True, True, False]), torch.ones(4))
    res = DefaultStrategy.from_config(cfg).densify_and_prune(params, opt, stats, extent, prune_screen=False,
                                                             generator=torch.Generator().manual_seed(0))
    assert (res["cloned"], res["split"], res["pruned"], res["count"]) == (1, 1, 1, 5)
    ids = params["sh_dc"][:, 0, 0].detach().round().int().tolist()
    assert sorted(ids) == [0, 0, 1, 1, 2]  # the clone's copy, two halves of the split, the rest
    split = [i for i, v in enumerate(ids) if v == 1]
    assert torch.allclose(params["log_scales"][split].exp(), (big_scale / 1.6).expand(2, 3))
    d = (params["means"][split] - torch.tensor([1.0, 0, 0])).norm(dim=1)
    assert 1e-3 < d.max().item() < 0.5  # samples of the large Gaussian
    clones = [i for i, v in enumerate(ids) if v == 0]
    assert torch.equal(params["means"][clones[0]], params["means"][clones[1]])
    # the optimizer holds exactly the new tensors, with moments resized
    for group in opt.param_groups:
        p = group["params"][0]
        assert p is params[group["name"]]
        assert opt.state[p]["exp_avg"].shape == p.shape
    loss = sum((p ** 2).sum() for p in params.values())
    loss.backward()
    opt.step()  # still a valid optimizer


def test_densify_respects_the_gaussian_cap_and_screen_pruning():
    cfg = gt.TrainConfig(densify_grad_threshold=1e-3, max_gaussians=5, max_screen_size=20)
    params = _params([[i, 0, 0] for i in range(4)], [math.log(0.005)] * 4)
    opt = gt.make_optimizer(params, cfg, 1.0)
    stats = DensifyStats.zeros(4)
    stats.add(torch.tensor([2e-3, 5e-3, 3e-3, 4e-3]), torch.ones(4, dtype=torch.bool),
              torch.tensor([1.0, 1.0, 30.0, 1.0]))
    res = DefaultStrategy.from_config(cfg).densify_and_prune(params, opt, stats, 1.0, prune_screen=True)
    # only one clone fits under the cap: the largest gradient (id 1); id 2 is too big on screen
    assert res["cloned"] == 1
    assert sorted(params["sh_dc"][:, 0, 0].detach().round().int().tolist()) == [0, 1, 1, 3]


def test_opacity_reset_caps_opacity_and_clears_its_moments():
    cfg = gt.TrainConfig()
    params = _params([[0, 0, 0], [1, 0, 0]], [-3.0, -3.0], opacity=0.9)
    with torch.no_grad():
        params["opacity_logits"][1] = float(torch.logit(torch.tensor(0.001)))
    opt = gt.make_optimizer(params, cfg, 1.0)
    sum((p ** 2).sum() for p in params.values()).backward()
    opt.step()
    before = params["opacity_logits"].detach().clone()
    reset_opacity(params, opt)
    op = torch.sigmoid(params["opacity_logits"].detach())
    assert op[0].item() == pytest.approx(0.01, rel=1e-5)
    assert params["opacity_logits"][1].item() == pytest.approx(float(before[1]))
    assert float(opt.state[params["opacity_logits"]]["exp_avg"].abs().sum()) == 0
    assert float(opt.state[params["means"]]["exp_avg"].abs().sum()) > 0


def test_strategy_reads_the_same_statistics_from_each_backends_meta_and_densifies_on_schedule():
    """DefaultStrategy takes dL/d(means2d) and radii from render()'s meta: the fused kernel (one row
    per Gaussian) and the plain-torch path (projected rows only) give the same statistics; on the
    schedule's step it densifies and starts fresh statistics."""
    from pipeline.gaussians.render import render

    torch.manual_seed(0)
    cam = PinholeCamera(64, 48, 60.0, 60.0, 32.0, 24.0)
    R, t = look_at_pose(np.array([0.0, -3.0, 0.5]), np.zeros(3))
    n = 80
    params = _params(torch.randn(n, 3).mul(0.5).tolist(), [-2.5] * n)
    cfg = gt.TrainConfig(densify_from=0, densify_every=2, densify_until=10, opacity_reset_every=100,
                         densify_grad_threshold=1e-6)
    strategy = DefaultStrategy.from_config(cfg)
    target = torch.rand(48, 64, 3, generator=torch.Generator().manual_seed(1))
    states = []
    for backend in ("cpu", "torch"):
        state = strategy.initialize_state(n)
        out = render(gt.model_from_params(params, 1), cam, R, t, backend=backend)
        strategy.step_pre_backward(out["meta"])
        (out["rgb"] - target).abs().mean().backward()
        strategy.update_state(state, out["meta"], n)
        states.append(state)
        for p in params.values():
            p.grad = None
    a, b = states
    assert int(a.denom.sum()) > 40 and torch.equal(a.denom, b.denom)
    torch.testing.assert_close(a.grad_accum, b.grad_accum, rtol=1e-4, atol=1e-9)
    torch.testing.assert_close(a.max_radii, b.max_radii)
    # step 1 (iteration 2 of the schedule): densify every Gaussian above the tiny threshold
    opt = gt.make_optimizer(params, cfg, 1.0)
    out = render(gt.model_from_params(params, 1), cam, R, t, backend="torch")
    strategy.step_pre_backward(out["meta"])
    (out["rgb"] - target).abs().mean().backward()
    opt.step()
    counts = strategy.step_post_backward(params, opt, a, 1, out["meta"], extent=1.0,
                                         generator=torch.Generator().manual_seed(0))
    assert counts["cloned"] + counts["split"] > 0
    assert len(params["means"]) == len(a.denom) and float(a.denom.sum()) == 0  # fresh statistics
    assert strategy.step_post_backward(params, opt, a, 10, out["meta"], extent=1.0) == {"cloned": 0, "split": 0,
                                                                                         "pruned": 0}


# ----------------------------------------------------------------------------- end to end (tiny room)

@pytest.fixture(scope="module")
def tiny_room(tmp_path_factory):
    """The demo room rendered by Blender (Cycles, bpy module) at 64x48 from known cameras."""
    from pipeline.blender.demo_room import render_synthetic_capture
    from pipeline.core.demo_capture import SyntheticCaptureConfig

    out = tmp_path_factory.mktemp("room")
    return render_synthetic_capture(out, SyntheticCaptureConfig(n_mapping=16, n_query=4, width=64, height=48,
                                                                sparse_points=2000, gap_views=0), progress=lambda name: None)


def _images(capture, views):
    from pipeline.io.datasets import load_rgb

    return {v.name: load_rgb(capture.image_path(v)) for v in views}


@pytest.mark.slow
def test_training_reaches_heldout_psnr_and_learns_exposure_changes(tiny_room, tmp_path):
    """Held-out (query) PSNR of a short CPU run, with half of the training photos 40 % darker.

    An untrained model (the sparse-point initialisation) scores ~10 dB; a trainer whose
    optimisation, densification or loss is broken stays far below the threshold. The darker
    photos force the exposure model to work: matched through their histograms, both the normal
    and the darkened queries must render well, which one raw render cannot do.
    """
    mapping, queries = tiny_room.views_of_kind("mapping"), tiny_room.views_of_kind("query")
    images = _images(tiny_room, mapping)
    for v in mapping[1::2]:
        images[v.name] = (images[v.name].astype(np.float32) * 0.6).astype(np.uint8)
    cfg = gt.TrainConfig.for_iterations(150, max_gaussians=6000, num_threads=2, lr_exposure=1e-2, **SHORT_RUN)
    model, exposure, stats = gt.train_gaussians(tiny_room, cfg, images=images, progress=lambda *a, **k: None)
    assert stats["status"] == "finished" and stats["iteration"] == 150
    assert stats["cloned"] + stats["split"] > 0 and model.num_gaussians > 2000
    initial, _ = gt.initial_model(tiny_room, mapping, cfg)
    q_images = _images(tiny_room, queries)
    before = gt.evaluate_views(initial, None, queries, q_images, cfg)["psnr"]
    after = gt.evaluate_views(model, exposure, queries, q_images, cfg)
    print(f"held-out PSNR {before:.2f} -> {after['psnr_exposure']:.2f} dB (raw {after['psnr']:.2f})")
    # measured 9.3 -> 17.9 dB on the room's photo mosaics (their native detail is harder for 150
    # iterations than the single upsampled photograph per wall was)
    assert after["psnr_exposure"] > 17.0 and after["psnr_exposure"] > before + 8.0
    dark = {k: (v.astype(np.float32) * 0.6).astype(np.uint8) for k, v in q_images.items()}
    matched = gt.evaluate_views(model, exposure, queries, dark, cfg)
    print(f"darkened queries: raw {matched['psnr']:.2f} dB, exposure-matched {matched['psnr_exposure']:.2f} dB")
    # one model renders both exposures: histogram-matched it fits the normal and the darkened
    # queries, while its raw render fits at most one of them (which one the split of brightness
    # between colours and exposure happened to favour)
    assert min(after["psnr_exposure"], matched["psnr_exposure"]) > 17.0  # the bound above
    assert max(after["psnr_exposure"] - after["psnr"], matched["psnr_exposure"] - matched["psnr"]) > 2.0
    # the saved INRIA .ply and exposure file reproduce the render
    from pipeline.gaussians.model import read_ply, write_ply
    from pipeline.gaussians.exposure import load_exposure_model, save_exposure_model

    write_ply(tmp_path / "m.ply", model)
    save_exposure_model(exposure, tmp_path / "e.pt")
    q = queries[0]
    cam = q.camera
    a = gt.render_with_exposure(model, exposure, cam, q.R, q.t, dark[q.name])["rgb"]
    b = gt.render_with_exposure(read_ply(tmp_path / "m.ply"), load_exposure_model(tmp_path / "e.pt"), cam, q.R, q.t,
                                dark[q.name])["rgb"]
    assert torch.allclose(a, b, atol=1e-5)


class _StoppingReporter:
    """The job contract (progress/log/should_stop/workdir) that asks to stop after ``stop_at`` steps."""

    def __init__(self, workdir, stop_at=None):
        self.workdir, self.stop_at = workdir, stop_at
        self.steps, self.logs = [], []

    def progress(self, step, total, **metrics):
        self.steps.append((step, total, metrics))

    def log(self, msg):
        self.logs.append(msg)

    def should_stop(self):
        return self.stop_at is not None and bool(self.steps) and self.steps[-1][0] >= self.stop_at


@pytest.mark.slow
def test_run_job_cancel_saves_checkpoint_and_resume_matches_an_uninterrupted_run(tiny_room, tmp_path):
    from pipeline.gaussians.model import read_ply
    from pipeline.core.capture import write_capture_json

    write_capture_json(tmp_path / "capture.json", tiny_room)
    for v in tiny_room.views:  # images beside the capture file, as read_capture_json expects
        (tmp_path / "images").mkdir(exist_ok=True)
        (tmp_path / v.image_path).write_bytes(tiny_room.image_path(v).read_bytes())
    params = {"capture_json": str(tmp_path / "capture.json"), "holdout_every": 8,
              "config": {"iterations": 40, "num_threads": 2, "log_every": 5, "max_gaussians": 6000}}
    # interrupted: cancel after 20 iterations, then the same job again resumes from the checkpoint
    (tmp_path / "a").mkdir()
    rep = _StoppingReporter(tmp_path / "a", stop_at=20)
    res = gt.run_job(params, rep)
    assert res["status"] == "cancelled" and res["iteration"] == 20
    assert gt.load_checkpoint(tmp_path / "a" / "checkpoint.pt")["iteration"] == 20
    assert not (tmp_path / "a" / "model.ply").exists()
    rep2 = _StoppingReporter(tmp_path / "a")
    res2 = gt.run_job(params, rep2)
    assert res2["status"] == "finished" and rep2.steps[0][0] == 25 and rep2.steps[-1][:2] == (40, 40)
    assert any("checkpoint at iteration 20" in m for m in rep2.logs)
    # uninterrupted
    (tmp_path / "b").mkdir()
    res3 = gt.run_job(params, _StoppingReporter(tmp_path / "b"))
    a, b = read_ply(res2["ply"]), read_ply(res3["ply"])
    assert a.num_gaussians == b.num_gaussians == res3["gaussians"]
    # same result up to float summation order in the parallel rasterizer (a resume that lost the
    # optimizer moments or the densification statistics differs by orders of magnitude more)
    dm, ds = (a.means - b.means).abs(), (a.sh - b.sh).abs()
    print(f"resumed vs uninterrupted: means max {float(dm.max()):.2e} mean {float(dm.mean()):.2e}; "
          f"sh max {float(ds.max()):.2e} mean {float(ds.mean()):.2e}")
    assert float(dm.max()) < 2e-3 and float(ds.max()) < 5e-2  # single coefficients of rarely seen Gaussians
    assert float(dm.mean()) < 1e-4 and float(ds.mean()) < 1e-4
    assert res3["heldout"]["views"] == 2 and res3["heldout"]["psnr"] > 10
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == ["checkpoint.pt", "exposure.pt", "model.ply"]
    with pytest.raises(InputError, match="c.pt: not a readable checkpoint"):
        (tmp_path / "c.pt").write_bytes(b"x")
        gt.load_checkpoint(tmp_path / "c.pt")


@pytest.mark.slow
def test_depth_supervision_improves_heldout_depth(tiny_room, tmp_path):
    """With the demo room's exact depth maps as targets, held-out rendered depth is closer to the
    truth than without (same run otherwise); ``registered_depths`` finds the maps and names a bad
    file."""
    from pipeline.core.errors import InputError
    from pipeline.core.depth import registered_depths
    from pipeline.core.depth import load_depth

    mapping, queries = tiny_room.views_of_kind("mapping"), tiny_room.views_of_kind("query")
    depths = registered_depths(tiny_room, mapping)
    assert sorted(depths) == sorted(v.name for v in mapping)
    errors = {}
    for weight in (0.0, 1.0):
        cfg = gt.TrainConfig.for_iterations(150, max_gaussians=6000, num_threads=2, lambda_depth=weight, **SHORT_RUN)
        model, _, _ = gt.train_gaussians(tiny_room, cfg, depths=depths, progress=lambda *a, **k: None)
        rel = []
        for q in queries:
            w, h = gt.training_size(q.camera, cfg)
            out = gt.render_with_exposure(model, None, q.camera.scaled(w, h), q.R, q.t)
            truth = cv2.resize(load_depth(tiny_room, q).astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST)
            ok = (truth > 0) & (out["alpha"].numpy() > 0.5)
            rel.append(np.abs(out["depth"].numpy()[ok] - truth[ok]) / truth[ok])
        errors[weight] = float(np.median(np.concatenate(rel)))
    print(f"held-out median relative depth error: {errors[0.0]:.4f} without, {errors[1.0]:.4f} with depth loss")
    # measured 0.049 vs 0.060 on the CPUs the bound was set on, 0.0565 vs 0.0583 on a Zen 5 (AVX-512,
    # 2 threads): the gain is CPU-dependent in size, its sign is what the test is about
    assert errors[1.0] < errors[0.0]
    bad = tmp_path / "cap"
    (bad / "depth").mkdir(parents=True)
    (bad / "depth" / f"{mapping[0].name}.npy").write_bytes(b"junk")
    tiny_room_copy = type(tiny_room)(views=mapping[:1], image_dir=str(bad))
    with pytest.raises(InputError, match=r"\.npy: not a readable depth map"):
        registered_depths(tiny_room_copy, mapping[:1])
