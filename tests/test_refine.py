"""Refinement stage: interface, registry, reference-view choice, and the Difix backend.

The real Difix weights (about 5 GB, research-only licence) cannot be fetched here. The Difix tests
build a tiny model with random weights in the same folder layout as ``nvidia/difix``: an
AutoencoderKL whose decoder has Difix's 1x1 skip convs and rank-4 LoRA saved in peft's layout, a
UNet2DConditionModel, a CLIP text encoder with a tokenizer built from a vocab/merges written here,
and a DDPM (or Euler) scheduler. The real loading and inference code runs on it.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from pipeline.core.camera import PinholeCamera, look_at_pose
from pipeline.core.capture import View
from pipeline.core.errors import InputError, StageError
from pipeline.views import refine
from pipeline.views.refine import get_refiner, nearest_reference_view, nearest_reference_views

torch = pytest.importorskip("torch")
torch.set_num_threads(2)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LORA_RANK = 4
# Decoder modules Difix3D puts LoRA on (its published target list, matched by name suffix).
DIFIX_LORA_TARGETS = ("conv1", "conv2", "conv_in", "conv_shortcut", "conv", "conv_out", "skip_conv_1",
                      "skip_conv_2", "skip_conv_3", "skip_conv_4", "to_k", "to_q", "to_v", "to_out.0")


def rng_images(shapes, seed=0):
    g = np.random.default_rng(seed)
    return [g.random((h, w, 3), dtype=np.float32) for h, w in shapes]


# ---------------------------------------------------------------- interface and helpers


def test_none_refiner_is_identity_and_returns_copies():
    r = get_refiner()
    assert r.name == "none" and r.licence is None
    images = rng_images([(5, 7), (16, 9)])
    out = r.refine(images)
    assert len(out) == 2
    for a, b in zip(images, out):
        assert b.dtype == np.float32 and b.shape == a.shape
        np.testing.assert_array_equal(a, b)
        assert not np.shares_memory(a, b)
    assert r.refine([]) == []


def test_unknown_backend_lists_the_available_ones():
    with pytest.raises(StageError) as exc:
        get_refiner("sdxl-magic")
    assert "difix" in str(exc.value) and "none" in str(exc.value)
    assert {b.name for b in refine.available_refiners()} >= {"none", "difix"}
    assert refine.refiner_backend("difix").licence == refine.DIFIX_LICENCE
    assert "research" in refine.DIFIX_LICENCE and "non-commercial" in refine.DIFIX_LICENCE


def test_bad_images_are_input_errors_naming_the_image():
    r = get_refiner("none")
    good = rng_images([(4, 4)])[0]
    with pytest.raises(InputError, match="image 1.*H x W x 3"):
        r.refine([good, good[..., 0]])
    bad = good.copy()
    bad[1, 1, 1] = np.nan
    with pytest.raises(InputError, match="image 0.*NaN"):
        r.refine([bad])
    with pytest.raises(InputError, match="dtype uint8"):
        r.refine([(good * 255).astype(np.uint8)])
    with pytest.raises(InputError, match="1 reference images for 2 images"):
        r.refine([good, good], references=[good])
    # Values outside 0..1 (HDR renders) are clipped, not rejected.
    hdr = good * 3.0 - 1.0
    np.testing.assert_array_equal(r.refine([hdr])[0], np.clip(hdr, 0, 1))


def test_model_sizes_are_multiples_of_8_and_map_back_exactly():
    assert refine.model_size(21, 30) == (24, 32)
    assert refine.model_size(16, 16) == (16, 16)
    assert refine.model_size(480, 640, "resize", (576, 1024)) == (576, 1024)
    assert refine.model_size(21, 30, "resize") == (24, 32)
    assert refine.model_size(3, 2, "resize") == (8, 8)
    with pytest.raises(StageError, match="size mode"):
        refine.model_size(8, 8, "crop")
    im = rng_images([(21, 30)])[0]
    padded = refine.to_model_size(im, (24, 32), "pad")
    assert padded.shape == (24, 32, 3)
    np.testing.assert_array_equal(padded[:21, :30], im)
    np.testing.assert_array_equal(padded[21:, :30], np.repeat(im[-1:], 3, axis=0))  # edge replicated
    np.testing.assert_array_equal(refine.from_model_size(padded, (21, 30), "pad"), im)
    resized = refine.to_model_size(im, (24, 32), "resize")
    back = refine.from_model_size(resized, (21, 30), "resize")
    assert resized.shape == (24, 32, 3) and back.shape == (21, 30, 3)
    # A smooth image survives the resize round trip closely.
    yy, xx = np.mgrid[0:21, 0:30].astype(np.float32)
    smooth = np.stack([xx / 29, yy / 20, 0.5 + 0 * xx], axis=2)
    rt = refine.from_model_size(refine.to_model_size(smooth, (24, 32), "resize"), (21, 30), "resize")
    assert np.abs(rt - smooth)[2:-2, 2:-2].max() < 0.02


def _view(name, eye, target):
    R, t = look_at_pose(np.array(eye, float), np.array(target, float))
    return View(name, PinholeCamera(64, 48, 50, 50, 32, 24), R, t)


def test_nearest_reference_view_adds_centre_distance_and_rotation_angle():
    target = _view("novel", [0, 0, 0], [0, 5, 0])
    same_place_turned = _view("turned", [0, 0, 0], [5, 0, 0])  # 0 m, 90 deg = 1.571
    shifted = _view("shifted", [0.5, 0, 0], [0.5, 5, 0])  # 0.5 m, 0 deg
    far = _view("far", [3, 0, 0], [3, 5, 0])  # 3 m, 0 deg
    mapping = [far, same_place_turned, shifted]
    assert nearest_reference_view(target, mapping) == 2
    # Rotation ignored: the camera at the same place wins; rotation weighted up: same.
    assert nearest_reference_view(target, mapping, angle_weight=0.0) == 1
    # 1.571 rad * 0.3 = 0.47 < 0.5 m: the turned camera wins again.
    assert nearest_reference_view(target, mapping, angle_weight=0.3) == 1
    assert nearest_reference_view(target, mapping, angle_weight=0.33) == 2
    np.testing.assert_array_equal(nearest_reference_views([target, far], mapping), [2, 0])
    with pytest.raises(InputError, match="no mapping views"):
        nearest_reference_view(target, [])


# ---------------------------------------------------------------- Difix building blocks


def test_lora_merge_equals_the_unmerged_lora_forward():
    from pipeline.views.difix import merge_lora

    g = torch.Generator().manual_seed(1)
    conv = torch.nn.Conv2d(6, 5, 3, padding=1)
    A = torch.nn.Conv2d(6, LORA_RANK, 3, padding=1, bias=False)
    B = torch.nn.Conv2d(LORA_RANK, 5, 1, bias=False)
    lin, lA, lB = torch.nn.Linear(7, 3), torch.nn.Linear(7, LORA_RANK, bias=False), torch.nn.Linear(LORA_RANK, 3, bias=False)
    for m in (A, B, lA, lB):
        torch.nn.init.normal_(m.weight, std=0.3, generator=g)
    state = {
        "c.base_layer.weight": conv.weight, "c.base_layer.bias": conv.bias,
        "c.lora_A.vae_skip.weight": A.weight, "c.lora_B.vae_skip.weight": B.weight,
        "l.base_layer.weight": lin.weight, "l.base_layer.bias": lin.bias,
        "l.lora_A.vae_skip.weight": lA.weight, "l.lora_B.vae_skip.weight": lB.weight,
        "other.weight": torch.ones(2),
    }
    merged, n = merge_lora({k: v.detach() for k, v in state.items()})
    assert n == 2 and set(merged) == {"c.weight", "c.bias", "l.weight", "l.bias", "other.weight"}
    scale = 8.0 / LORA_RANK  # peft's default lora_alpha 8 over rank 4
    x = torch.randn(2, 6, 9, 11, generator=g)
    with torch.no_grad():
        expected = conv(x) + scale * B(A(x))
        got = torch.nn.functional.conv2d(x, merged["c.weight"], merged["c.bias"], padding=1)
        torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
        v = torch.randn(4, 7, generator=g)
        torch.testing.assert_close(torch.nn.functional.linear(v, merged["l.weight"], merged["l.bias"]),
                                   lin(v) + scale * lB(lA(v)), rtol=1e-5, atol=1e-5)
        merged2, _ = merge_lora({k: v.detach() for k, v in state.items()}, lora_alpha=4.0)
        got2 = torch.nn.functional.conv2d(x, merged2["c.weight"], merged2["c.bias"], padding=1)
        torch.testing.assert_close(got2, conv(x) + 1.0 * B(A(x)), rtol=1e-5, atol=1e-5)
    with pytest.raises(InputError, match="incomplete LoRA"):
        merge_lora({"c.base_layer.weight": conv.weight.detach(), "c.lora_A.x.weight": A.weight.detach()})


def test_skip_conv_channels_match_difix_on_the_sd_vae():
    from pipeline.views.difix import skip_conv_channels

    # Difix3D's SD-Turbo VAE (widths 128, 256, 512, 512): 512->512, 256->512, 128->512, 128->256.
    assert skip_conv_channels((128, 256, 512, 512)) == [(512, 512), (256, 512), (128, 512), (128, 256)]


# ---------------------------------------------------------------- tiny Difix-layout model


def _tiny_tokenizer(folder):
    from transformers import CLIPTokenizer

    letters = "abcdefghijklmnopqrstuvwxyz"
    vocab = {c: i for i, c in enumerate(letters)}
    vocab.update({c + "</w>": len(letters) + i for i, c in enumerate(letters)})
    vocab["re"] = len(vocab)  # one merge, so the BPE path is exercised
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    src = folder.parent / "tokenizer_src"
    src.mkdir(exist_ok=True)
    (src / "vocab.json").write_text(json.dumps(vocab))
    (src / "merges.txt").write_text("#version: 0.2\nr e\n")
    tok = CLIPTokenizer(str(src / "vocab.json"), str(src / "merges.txt"), model_max_length=32)
    tok.save_pretrained(str(folder))
    return len(vocab)


def build_tiny_difix(root, scheduler="DDPMScheduler", seed=0):
    """A Difix-layout folder with random weights; returns (folder, saved VAE state dict)."""
    import diffusers
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from safetensors.torch import save_file
    from transformers import CLIPTextConfig, CLIPTextModel

    from pipeline.views.difix import add_skip_convs

    torch.manual_seed(seed)
    root.mkdir(parents=True, exist_ok=True)
    vae = AutoencoderKL(down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4,
                        block_out_channels=(8, 8, 16, 16), layers_per_block=1, latent_channels=4,
                        norm_num_groups=4, sample_size=32)
    add_skip_convs(vae)
    for i in range(1, 5):
        torch.nn.init.normal_(getattr(vae.decoder, f"skip_conv_{i}").weight, std=0.2)
    # Save the VAE as peft leaves it after Difix training: LoRA-wrapped decoder layers.
    modules = dict(vae.named_modules())
    targets = [n for n in modules if n.startswith("decoder") and n.endswith(DIFIX_LORA_TARGETS)
               and isinstance(modules[n], (torch.nn.Conv2d, torch.nn.Linear))]
    state = {}
    for key, value in vae.state_dict().items():
        module, _, leaf = key.rpartition(".")
        state[f"{module}.base_layer.{leaf}" if module in targets else key] = value.clone()
    for name in targets:
        m = modules[name]
        if isinstance(m, torch.nn.Conv2d):
            state[f"{name}.lora_A.vae_skip.weight"] = torch.randn(LORA_RANK, m.in_channels, *m.kernel_size) * 0.05
            state[f"{name}.lora_B.vae_skip.weight"] = torch.randn(m.out_channels, LORA_RANK, 1, 1) * 0.05
        else:
            state[f"{name}.lora_A.vae_skip.weight"] = torch.randn(LORA_RANK, m.in_features) * 0.05
            state[f"{name}.lora_B.vae_skip.weight"] = torch.randn(m.out_features, LORA_RANK) * 0.05
    vae.save_config(str(root / "vae"))
    save_file({k: v.contiguous() for k, v in state.items()}, str(root / "vae" / "diffusion_pytorch_model.safetensors"))

    unet = UNet2DConditionModel(sample_size=8, in_channels=4, out_channels=4, layers_per_block=1,
                                block_out_channels=(8, 16), down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
                                up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"), cross_attention_dim=16,
                                attention_head_dim=4, norm_num_groups=4)
    unet.save_pretrained(str(root / "unet"))
    vocab_size = _tiny_tokenizer(root / "tokenizer")
    text = CLIPTextModel(CLIPTextConfig(vocab_size=vocab_size, hidden_size=16, intermediate_size=32,
                                        num_hidden_layers=1, num_attention_heads=2, max_position_embeddings=32,
                                        bos_token_id=vocab_size - 2, eos_token_id=vocab_size - 1,
                                        pad_token_id=vocab_size - 1))
    text.save_pretrained(str(root / "text_encoder"))
    sched_cls = getattr(diffusers, scheduler)
    kwargs = dict(num_train_timesteps=1000, beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear",
                  steps_offset=1, prediction_type="epsilon")
    if scheduler == "DDPMScheduler":
        kwargs.update(clip_sample=False)
    sched_cls(**kwargs).save_pretrained(str(root / "scheduler"))
    (root / "model_index.json").write_text(json.dumps({
        "_class_name": ["pipeline_difix", "DifixPipeline"], "_diffusers_version": diffusers.__version__,
        "vae": ["diffusers", "AutoencoderKL"], "unet": ["diffusers", "UNet2DConditionModel"],
        "text_encoder": ["transformers", "CLIPTextModel"], "tokenizer": ["transformers", "CLIPTokenizer"],
        "scheduler": ["diffusers", scheduler]}))
    return root, state


@pytest.fixture(scope="module")
def tiny_difix(tmp_path_factory):
    pytest.importorskip("diffusers")
    return build_tiny_difix(tmp_path_factory.mktemp("difix") / "difix_tiny")


@pytest.fixture(scope="module")
def difix(tiny_difix):
    return get_refiner("difix", model=str(tiny_difix[0]), device="cpu", batch_size=4)


def test_difix_loads_skip_convs_and_merges_the_decoder_lora(tiny_difix, difix):
    folder, saved = tiny_difix
    assert difix.name == "difix" and difix.licence == refine.DIFIX_LICENCE
    assert difix.has_skips and difix.dtype == torch.float32
    dec = difix.vae.decoder
    torch.testing.assert_close(dec.skip_conv_2.weight, saved["decoder.skip_conv_2.base_layer.weight"]
                               + 2.0 * (saved["decoder.skip_conv_2.lora_B.vae_skip.weight"].flatten(1)
                                        @ saved["decoder.skip_conv_2.lora_A.vae_skip.weight"].flatten(1)).reshape(dec.skip_conv_2.weight.shape))
    key = "decoder.up_blocks.1.resnets.0.conv1"
    A, B = saved[f"{key}.lora_A.vae_skip.weight"], saved[f"{key}.lora_B.vae_skip.weight"]
    delta = torch.einsum("or,rikl->oikl", B[:, :, 0, 0], A)
    torch.testing.assert_close(dec.up_blocks[1].resnets[0].conv1.weight, saved[f"{key}.base_layer.weight"] + 2.0 * delta)
    # Encoder weights are loaded unchanged (no LoRA there).
    torch.testing.assert_close(difix.vae.encoder.conv_in.weight, saved["encoder.conv_in.weight"])
    assert difix.prompt_embeds.shape == (1, 32, 16)


def test_skip_free_encode_decode_match_diffusers_autoencoder(difix):
    from pipeline.views.difix import decode_with_skips, encode_with_skips

    x = torch.rand(2, 3, 16, 24) * 2 - 1
    with torch.no_grad():
        posterior, skips = encode_with_skips(difix.vae, x)
        torch.testing.assert_close(posterior.mean, difix.vae.encode(x).latent_dist.mean)
        assert [s.shape[1:] for s in skips] == [(8, 16, 24), (8, 8, 12), (8, 4, 6), (16, 2, 3)]
        z = posterior.mean
        torch.testing.assert_close(decode_with_skips(difix.vae, z, None), difix.vae.decode(z).sample)
        # The skip connections carry the encoder's detail into the decoder.
        assert (decode_with_skips(difix.vae, z, skips) - difix.vae.decode(z).sample).abs().max() > 1e-3


def test_difix_refines_any_size_to_the_exact_input_size_deterministically(difix):
    images = rng_images([(21, 30), (16, 16), (9, 40), (21, 30)], seed=3)
    out = difix.refine(images)
    assert [o.shape for o in out] == [im.shape for im in images]
    for im, o in zip(images, out):
        assert o.dtype == np.float32 and np.all(np.isfinite(o))
        assert o.min() >= 0.0 and o.max() <= 1.0
        assert np.abs(o - im).mean() > 1e-3  # the model did something
    again = difix.refine(images)
    for a, b in zip(out, again):
        np.testing.assert_array_equal(a, b)
    # Batching does not change results: one at a time gives the same images.
    difix.batch_size = 1
    try:
        single = difix.refine(images)
    finally:
        difix.batch_size = 4
    for a, b in zip(out, single):
        np.testing.assert_allclose(a, b, atol=2e-5)


def test_multiview_attention_is_plain_attention_for_one_view(difix):
    from diffusers.models.attention_processor import AttnProcessor2_0

    z = torch.randn(2, 4, 3, 4)
    text = difix.prompt_embeds.expand(2, -1, -1)
    difix.views_attention.num_views = 1
    with torch.no_grad():
        ours = difix.unet(z, 199, encoder_hidden_states=text).sample
        saved = difix.unet.attn_processors
        difix.unet.set_attn_processor(AttnProcessor2_0())
        try:
            plain = difix.unet(z, 199, encoder_hidden_states=text).sample
        finally:
            difix.unet.set_attn_processor(saved)
        torch.testing.assert_close(ours, plain)
        # Two views: sample 0's first view now depends on its second view only.
        difix.views_attention.num_views = 2
        z4 = torch.cat([z, torch.randn(2, 4, 3, 4)])[[0, 2, 1, 3]]  # (b v): t0, r0, t1, r1
        text4 = difix.prompt_embeds.expand(4, -1, -1)
        joint = difix.unet(z4, 199, encoder_hidden_states=text4).sample
        z4b = z4.clone()
        z4b[3] = torch.randn(4, 3, 4)  # change r1 only
        joint_b = difix.unet(z4b, 199, encoder_hidden_states=text4).sample
        difix.views_attention.num_views = 1
    torch.testing.assert_close(joint[0], joint_b[0])  # t0 does not see r1
    assert (joint[2] - joint_b[2]).abs().max() > 1e-4  # t1 does
    assert (joint[0] - ours[0]).abs().max() > 1e-4  # t0 attends over r0


def test_difix_reference_view_path(difix):
    images = rng_images([(21, 30), (21, 30)], seed=5)
    refs = rng_images([(21, 30), (42, 60)], seed=6)  # a reference of another size is resized
    plain = difix.refine(images)
    with_ref = difix.refine(images, references=refs)
    assert [o.shape for o in with_ref] == [(21, 30, 3)] * 2
    assert all(o.min() >= 0 and o.max() <= 1 for o in with_ref)
    assert np.abs(with_ref[0] - plain[0]).max() > 1e-4
    other = difix.refine(images, references=[refs[0], rng_images([(21, 30)], seed=7)[0]])
    np.testing.assert_allclose(other[0], with_ref[0], atol=2e-5)  # image 0 only sees its own reference
    assert np.abs(other[1] - with_ref[1]).max() > 1e-4
    one = difix.refine(images[1:], references=refs[1:])
    np.testing.assert_allclose(one[0], with_ref[1], atol=2e-5)


def test_difix_resize_mode_and_fp16_on_cpu(tiny_difix):
    r = get_refiner("difix", model=str(tiny_difix[0]), device="cpu", size_mode="resize", size=(24, 32), fp16=True)
    assert r.dtype == torch.float16
    out = r.refine(rng_images([(30, 41)], seed=8))
    assert out[0].shape == (30, 41, 3) and out[0].dtype == np.float32
    assert np.all(np.isfinite(out[0])) and out[0].min() >= 0 and out[0].max() <= 1


def test_difix_runs_with_an_euler_scheduler(tmp_path):
    folder, _ = build_tiny_difix(tmp_path / "euler", scheduler="EulerDiscreteScheduler", seed=1)
    r = get_refiner("difix", model=str(folder), device="cpu")
    out = r.refine(rng_images([(16, 24)], seed=9))
    assert out[0].shape == (16, 24, 3) and 0 <= out[0].min() and out[0].max() <= 1


# ---------------------------------------------------------------- finding weights, clear failures


def _fake_hub_cache(cache, tiny_folder, repo="nvidia/difix", commit="0123abcd"):
    repo_dir = cache / ("models--" + repo.replace("/", "--"))
    shutil.copytree(tiny_folder, repo_dir / "snapshots" / commit)
    (repo_dir / "refs").mkdir(parents=True)
    (repo_dir / "refs" / "main").write_text(commit)
    return repo_dir / "snapshots" / commit


def test_difix_weights_from_the_hugging_face_cache_without_network(tmp_path, tiny_difix, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    snap = _fake_hub_cache(tmp_path / "hub", tiny_difix[0])
    st = refine.refiner_status("difix", model="nvidia/difix", cache_dir=str(tmp_path / "hub"))
    assert st.ready and st.weights == str(snap)
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    assert refine.find_cached_model("nvidia/difix") == snap
    r = get_refiner("difix", model="nvidia/difix", cache_dir=str(tmp_path / "hub"), device="cpu")
    assert r.folder == snap
    assert r.refine(rng_images([(8, 8)]))[0].shape == (8, 8, 3)


def test_missing_weights_say_what_is_missing_and_how_to_get_it(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    (tmp_path / "empty").mkdir()
    with pytest.raises(StageError) as exc:
        get_refiner("difix", model="nvidia/difix_ref", cache_dir=str(tmp_path / "empty"))
    msg = str(exc.value)
    assert "nvidia/difix_ref" in msg and "huggingface-cli download nvidia/difix_ref" in msg
    assert "allow" in msg and "Online Access" in msg
    st = refine.refiner_status("difix", model="nvidia/difix_ref", cache_dir=str(tmp_path / "empty"))
    assert not st.ready and "not in the Hugging Face cache" in st.summary()
    broken = tmp_path / "broken"
    for sub in ("vae", "tokenizer", "text_encoder", "scheduler"):
        (broken / sub).mkdir(parents=True)
    with pytest.raises(InputError, match=r"broken: missing subfolder\(s\) unet"):
        get_refiner("difix", model=str(broken))
    with pytest.raises(InputError, match="neither a model folder nor"):
        get_refiner("difix", model=str(tmp_path / "no" / "such" / "folder"))


def test_cuda_request_without_a_gpu_is_a_clear_error(tiny_difix):
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    with pytest.raises(StageError, match="no CUDA GPU"):
        get_refiner("difix", model=str(tiny_difix[0]), device="cuda")


def test_missing_packages_are_named_with_the_install_command():
    # A real interpreter in which diffusers cannot be imported (sys.modules entry None blocks it).
    code = (
        "import sys; sys.modules['diffusers'] = None\n"
        "from pipeline.views.refine import get_refiner, refiner_status\n"
        "from pipeline.core.errors import StageError\n"
        "print(refiner_status('difix').summary())\n"
        "try:\n    get_refiner('difix')\nexcept StageError as e:\n    print('ERR', e)\n"
        "print('torch' in sys.modules, 'transformers' in sys.modules)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.strip().splitlines()
    assert "missing packages diffusers" in lines[0]
    assert lines[1].startswith("ERR ") and "diffusers" in lines[1] and "pip install diffusers==" in lines[1]
    assert lines[2] == "False False"  # the checks import neither torch nor transformers


def test_check_command_line_reports_json(tiny_difix):
    res = subprocess.run([sys.executable, "-m", "pipeline.views.refine", "--check", "difix", "--model", str(tiny_difix[0])],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    report = json.loads(res.stdout)
    assert report["ready"] is True and report["weights"] == str(tiny_difix[0])


# ---------------------------------------------------------------- Blender side


def _import_ops_refine(tmp_path):
    """The add-on module as Blender imports it: inside the package (here via a symlink)."""
    import importlib

    pkg_root = tmp_path / "pkg"
    pkg_root.mkdir()
    (pkg_root / "poi_filter").symlink_to(ROOT, target_is_directory=True)
    sys.path.insert(0, str(pkg_root))
    try:
        return importlib.import_module("poi_filter.addon.ops_refine")
    finally:
        sys.path.remove(str(pkg_root))


@pytest.fixture
def ops_refine(fresh_bpy, tmp_path):
    bpy = fresh_bpy
    module = _import_ops_refine(tmp_path)
    for cls in module.classes:
        bpy.utils.register_class(cls)
    module.register_extra()
    yield module
    module.unregister_extra()
    for cls in reversed(module.classes):
        bpy.utils.unregister_class(cls)
    for name in [n for n in sys.modules if n == "poi_filter" or n.startswith("poi_filter.")]:
        del sys.modules[name]


def test_refine_panel_settings_licence_gate_and_check_operator(fresh_bpy, ops_refine, tiny_difix, monkeypatch, tmp_path):
    bpy = fresh_bpy
    s = bpy.context.scene.poi_refine
    from pipeline.core.config import SCHEMA

    assert s.backend == SCHEMA["render.refiner"].default  # the panel starts where run.py does
    s.backend = "none"
    assert ops_refine.refine_settings(bpy.context) == {"refiner": "none", "refiner_model": "", "refiner_options": {}}
    s.backend = "difix"
    with pytest.raises(ops_refine.StageError, match="accept the weights. licence"):
        ops_refine.refine_settings(bpy.context)
    s.licence_accepted = True
    s.model = "CUSTOM"
    s.model_folder = str(tiny_difix[0])
    s.size_mode = "resize"
    settings = ops_refine.refine_settings(bpy.context)
    assert settings["refiner"] == "difix" and settings["refiner_model"] == str(tiny_difix[0])
    opts = settings["refiner_options"]
    assert opts["size"] == [576, 1024] and opts["size_mode"] == "resize"
    assert opts["allow_download"] is False  # the add-on is not enabled here: no preference allows it
    # The settings work as they are for the pipeline's refiner.
    r = get_refiner(settings["refiner"], model=settings["refiner_model"], **{**opts, "size": (8, 16), "device": "cpu"})
    assert r.refine(rng_images([(5, 9)]))[0].shape == (5, 9, 3)

    # The check runs in the job Python (a real subprocess) and reports into the panel's status.
    monkeypatch.setenv("POI_PYTHON", sys.executable)
    assert bpy.ops.poi.refine_check() == {"FINISHED"}
    assert s.status == f"difix: ready (weights: {tiny_difix[0]})"
    s.model = "nvidia/difix_ref"
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty_cache"))
    assert bpy.ops.poi.refine_check() == {"FINISHED"}
    assert s.status.startswith("difix: ") and "nvidia/difix_ref" in s.status and "huggingface-cli download" in s.status


@pytest.mark.blender_binary
def test_refine_ui_imports_and_registers_under_blender_34(tmp_path):
    blender = shutil.which("blender")
    if blender is None:
        pytest.fail("no `blender` executable on PATH (Debian's blender 3.4 is expected here)")
    pkg_root = tmp_path / "pkg"
    pkg_root.mkdir()
    (pkg_root / "poi_filter").symlink_to(ROOT, target_is_directory=True)
    script = f"""
import sys, bpy
sys.path.insert(0, {str(pkg_root)!r})
import importlib
m = importlib.import_module('poi_filter.addon.ops_refine')
for c in m.classes:
    bpy.utils.register_class(c)
m.register_extra()
s = bpy.context.scene.poi_refine
s.backend = 'difix'
s.licence_accepted = True
print('SETTINGS:', m.refine_settings(bpy.context))
"""
    proc = subprocess.run([blender, "-b", "--factory-startup", "--python-expr", script],
                          capture_output=True, text=True, timeout=120)
    assert "SETTINGS: {'refiner': 'difix', 'refiner_model': 'nvidia/difix_ref'" in proc.stdout, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stdout + proc.stderr
