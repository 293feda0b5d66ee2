"""Difix3D+ refinement backend (torch, diffusers, transformers; imported only when used).

What the model is (from Difix3D's public description; implemented here in our own code):

* SD-Turbo components in a diffusers folder (``nvidia/difix``, ``nvidia/difix_ref``): ``vae``
  (AutoencoderKL), ``unet`` (UNet2DConditionModel), ``text_encoder`` + ``tokenizer`` (CLIP),
  ``scheduler`` (DDPM). The image is *not* noised: its VAE latent is treated as the sample at
  timestep 199, the UNet predicts the noise once (prompt "remove degradation", guidance 0) and the
  scheduler step to the end gives the clean latent.
* VAE skip connections: the encoder's activations entering each down block are kept, and before
  decoder up block ``i`` the decoder adds ``skip_conv_{i+1}(act[-1 - i] * gamma)`` (1x1 convs
  without bias, gamma 1). The decoder was fine-tuned with LoRA (rank 4); weights saved in peft's
  layout (``X.base_layer.weight`` + ``X.lora_A.<adapter>.weight`` / ``X.lora_B.<adapter>.weight``)
  are merged into plain weights on load: ``W += (alpha / r) * B @ A``.
* Reference view (``difix_ref``): target and reference are stacked along a view dimension
  (batch ``(b v)``); every UNet self-attention attends over the tokens of both views jointly
  (``(b v) n c -> b (v n) c``); cross-attention and all other layers act per view. Only the target
  is decoded, with the target's skip activations.
"""
from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..core.errors import InputError, StageError
from .refiner_base import (DIFIX_LICENCE, Refiner, batches, from_model_size, model_size, resize_image,
                           to_model_size)

DEFAULT_MODEL = "nvidia/difix"
DEFAULT_PROMPT = "remove degradation"
DEFAULT_TIMESTEP = 199
COMPONENTS = ("vae", "unet", "text_encoder", "tokenizer", "scheduler")
SUPPORTED_SCHEDULERS = ("DDPMScheduler", "EulerDiscreteScheduler")
#: peft's default ``lora_alpha``; Difix3D trains its VAE LoRA with ``r=4`` and this default.
PEFT_DEFAULT_LORA_ALPHA = 8.0
_REPO_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")


# ---------------------------------------------------------------- locating the weights


def resolve_model_folder(model: str = DEFAULT_MODEL, cache_dir: str | os.PathLike | None = None,
                         allow_download: bool = False, revision: str | None = None) -> Path:
    """A local folder with the diffusers layout for ``model`` (folder path or Hugging Face repo id).

    Nothing is downloaded unless ``allow_download``; the hub cache is used as it is.
    """
    path = Path(model).expanduser()
    if path.is_dir():
        return check_model_folder(path)
    if not _REPO_ID.match(str(model)):
        raise InputError(model, "is neither a model folder nor a Hugging Face repo id like 'nvidia/difix'")
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import LocalEntryNotFoundError

    try:
        folder = snapshot_download(repo_id=model, cache_dir=cache_dir, revision=revision,
                                   local_files_only=not allow_download)
    except LocalEntryNotFoundError:
        where = Path(cache_dir) if cache_dir else "the Hugging Face cache"
        raise StageError(
            f"Difix weights {model!r} are not in {where} and downloads are off. Get them with "
            f"`huggingface-cli download {model}` (about 5 GB; research-only licence), set the model to a "
            f"local folder, or allow downloads (allow_download=True; in Blender also enable "
            f"Preferences > System > Network > Allow Online Access)."
        ) from None
    except Exception as exc:  # network failure, gated repository, ...
        raise StageError(f"could not download Difix weights {model!r}: {exc}") from exc
    return check_model_folder(Path(folder))


def check_model_folder(folder: Path) -> Path:
    missing = [c for c in COMPONENTS if not (folder / c).is_dir()]
    if missing:
        raise InputError(folder, f"missing subfolder(s) {', '.join(missing)}; expected the diffusers layout "
                                 f"of nvidia/difix ({', '.join(COMPONENTS)})")
    return folder


def read_state_dict(folder: Path, variant: str | None = None) -> dict[str, torch.Tensor]:
    """The weights of one component folder (safetensors preferred, torch .bin otherwise)."""
    stem = "diffusion_pytorch_model" + (f".{variant}" if variant else "")
    st = folder / f"{stem}.safetensors"
    if st.is_file():
        from safetensors.torch import load_file

        return load_file(str(st))
    bin_file = folder / f"{stem}.bin"
    if bin_file.is_file():
        return torch.load(str(bin_file), map_location="cpu", weights_only=True)
    raise InputError(folder, f"no weights ({stem}.safetensors or .bin)")


# ---------------------------------------------------------------- VAE with skip connections + LoRA

_LORA_KEY = re.compile(r"^(?P<module>.+)\.lora_(?P<ab>[AB])(?:\.(?P<adapter>[^.]+))?\.weight$")


def merge_lora(state: dict[str, torch.Tensor], lora_alpha: float | None = None) -> tuple[dict[str, torch.Tensor], int]:
    """Merge peft-style LoRA pairs into their base weights; returns the plain state dict and the count.

    ``W' = W + (lora_alpha / r) * B @ A`` for Linear (A: r x in, B: out x r) and Conv2d (A: r x in x
    kh x kw, B: out x r x 1 x 1) layers; ``lora_alpha`` defaults to peft's 8.
    """
    alpha = PEFT_DEFAULT_LORA_ALPHA if lora_alpha is None else float(lora_alpha)
    plain: dict[str, torch.Tensor] = {}
    pairs: dict[str, dict[str, torch.Tensor]] = {}
    for key, value in state.items():
        m = _LORA_KEY.match(key)
        if m:
            pairs.setdefault(m["module"], {})[m["ab"]] = value
        elif ".lora_" in key:
            raise InputError(key, "unsupported LoRA tensor (only plain lora_A / lora_B pairs are supported)")
        else:
            plain[key.replace(".base_layer.", ".")] = value
    for module, ab in pairs.items():
        if set(ab) != {"A", "B"} or f"{module}.weight" not in plain:
            raise InputError(module, "incomplete LoRA weights (need lora_A, lora_B and the base weight)")
        A, B = ab["A"].float(), ab["B"].float()
        base = plain[f"{module}.weight"]
        rank = A.shape[0]
        delta = (B.reshape(B.shape[0], rank) @ A.reshape(rank, -1)).reshape(base.shape)
        plain[f"{module}.weight"] = (base.float() + (alpha / rank) * delta).to(base.dtype)
    return plain, len(pairs)


def skip_conv_channels(block_out_channels) -> list[tuple[int, int]]:
    """(in, out) channels of ``skip_conv_1..n`` for a VAE with these block widths.

    Encoder activation ``j`` (input of down block ``j``) has ``boc[max(j-1, 0)]`` channels; decoder
    up block ``i`` takes ``rev[max(i-1, 0)]`` channels (``rev`` = reversed widths); skip ``i`` joins
    activation ``n-1-i`` to up block ``i``.
    """
    boc = list(block_out_channels)
    rev = boc[::-1]
    n = len(boc)
    enc = [boc[max(j - 1, 0)] for j in range(n)]
    dec = [rev[max(i - 1, 0)] for i in range(n)]
    return [(enc[n - 1 - i], dec[i]) for i in range(n)]


def add_skip_convs(vae) -> None:
    """Give ``vae.decoder`` the 1x1 ``skip_conv_1..n`` layers Difix adds (zero-initialised)."""
    for i, (cin, cout) in enumerate(skip_conv_channels(vae.config.block_out_channels)):
        conv = torch.nn.Conv2d(cin, cout, kernel_size=1, bias=False)
        torch.nn.init.zeros_(conv.weight)
        setattr(vae.decoder, f"skip_conv_{i + 1}", conv)


def load_skip_vae(folder: Path, dtype=torch.float32, variant: str | None = None):
    """AutoencoderKL from ``folder`` with Difix's decoder skip convs and merged LoRA.

    Returns ``(vae, has_skips)``; a plain SD VAE (no ``skip_conv`` weights) loads with ``has_skips`` False.
    """
    from diffusers import AutoencoderKL

    config = json.loads((folder / "config.json").read_text())
    lora_alpha = config.get("lora_alpha")
    adapter_cfg = folder / "adapter_config.json"
    if lora_alpha is None and adapter_cfg.is_file():
        lora_alpha = json.loads(adapter_cfg.read_text()).get("lora_alpha")
    vae = AutoencoderKL.from_config(config)  # extra keys (e.g. lora_alpha) are ignored
    state, _ = merge_lora(read_state_dict(folder, variant), lora_alpha)
    has_skips = any(k.startswith("decoder.skip_conv_") for k in state)
    if has_skips:
        add_skip_convs(vae)
    try:
        vae.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise InputError(folder, f"VAE weights do not match its config.json: {str(exc).splitlines()[0]}") from None
    return vae.to(dtype).eval(), has_skips


def encode_with_skips(vae, x: torch.Tensor):
    """VAE posterior of ``x`` (-1..1) and the activations entering each encoder down block."""
    from diffusers.models.autoencoders.vae import DiagonalGaussianDistribution

    enc = vae.encoder
    h = enc.conv_in(x)
    skips = []
    for block in enc.down_blocks:
        skips.append(h)
        h = block(h)
    h = enc.conv_out(enc.conv_act(enc.conv_norm_out(enc.mid_block(h))))
    if vae.quant_conv is not None:
        h = vae.quant_conv(h)
    return DiagonalGaussianDistribution(h), skips


def decode_with_skips(vae, z: torch.Tensor, skips: list[torch.Tensor] | None, gamma: float = 1.0) -> torch.Tensor:
    """Decode latents ``z`` (unscaled); with ``skips`` the decoder adds Difix's skip connections."""
    if vae.post_quant_conv is not None:
        z = vae.post_quant_conv(z)
    dec = vae.decoder
    h = dec.mid_block(dec.conv_in(z), None)
    for i, block in enumerate(dec.up_blocks):
        if skips is not None:
            h = h + getattr(dec, f"skip_conv_{i + 1}")(skips[-1 - i] * gamma)
        h = block(h, None)
    return dec.conv_out(dec.conv_act(dec.conv_norm_out(h)))


# ---------------------------------------------------------------- UNet attention across views


class MultiViewSelfAttention:
    """Attention processor for UNet self-attention layers: tokens of the views of a sample attend jointly.

    The batch is ordered ``(b v)`` (target, reference, target, reference, ...). With ``num_views``
    1 it is the ordinary processor.
    """

    def __init__(self):
        from diffusers.models.attention_processor import AttnProcessor2_0

        self.base = AttnProcessor2_0()
        self.num_views = 1

    def __call__(self, attn, hidden_states, encoder_hidden_states=None, attention_mask=None, temb=None, **kwargs):
        views = self.num_views
        if views == 1 or encoder_hidden_states is not None or hidden_states.ndim != 3:
            return self.base(attn, hidden_states, encoder_hidden_states, attention_mask, temb)
        bv, n, c = hidden_states.shape
        joint = hidden_states.reshape(bv // views, views * n, c)
        return self.base(attn, joint, None, attention_mask, temb).reshape(bv, n, c)


def install_multiview_attention(unet) -> MultiViewSelfAttention:
    """Route every ``attn1`` (self-attention) of the UNet through one shared multi-view processor."""
    from diffusers.models.attention_processor import AttnProcessor2_0

    shared = MultiViewSelfAttention()
    processors = {name: (shared if name.endswith("attn1.processor") else AttnProcessor2_0())
                  for name in unet.attn_processors}
    unet.set_attn_processor(processors)
    return shared


# ---------------------------------------------------------------- the refiner


def pick_device(device: str = "auto") -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise StageError("device 'cuda' was asked for but torch sees no CUDA GPU (use 'cpu' or 'auto')")
    return torch.device(device)


class DifixRefiner(Refiner):
    """Difix3D+ single-step refinement. See the module docstring for the model.

    Options: ``model`` (folder or repo id, default ``nvidia/difix``; ``nvidia/difix_ref`` for the
    reference-view model), ``cache_dir``, ``allow_download`` (False: local files only), ``revision``,
    ``device`` ('auto' | 'cpu' | 'cuda[:n]'), ``fp16`` (None: on CUDA only), ``batch_size``,
    ``size_mode`` ('pad' to the next multiple of 8, or 'resize'), ``size`` ((H, W) for 'resize',
    e.g. Difix's 576 x 1024), ``timestep`` (199), ``prompt``, ``seed`` (latent sampling),
    ``progress`` (tqdm bar).
    """

    name = "difix"
    licence = DIFIX_LICENCE
    uses_references = True

    def __init__(self, model: str = DEFAULT_MODEL, cache_dir: str | None = None, allow_download: bool = False,
                 revision: str | None = None, device: str = "auto", fp16: bool | None = None,
                 batch_size: int = 4, size_mode: str = "pad", size: tuple[int, int] | None = None,
                 timestep: int = DEFAULT_TIMESTEP, prompt: str = DEFAULT_PROMPT, seed: int = 0,
                 progress: bool = False):
        import diffusers
        from transformers import AutoTokenizer, CLIPTextModel

        model_size(8, 8, size_mode, size)  # validates size_mode early
        self.folder = resolve_model_folder(model, cache_dir, allow_download, revision)
        self.model = model
        self.device = pick_device(device)
        use_fp16 = (self.device.type == "cuda") if fp16 is None else bool(fp16)
        self.dtype = torch.float16 if use_fp16 else torch.float32
        self.batch_size, self.size_mode, self.size = int(batch_size), size_mode, size
        self.timestep, self.prompt, self.seed, self.progress = int(timestep), prompt, int(seed), progress

        sched_cfg = json.loads((self.folder / "scheduler" / "scheduler_config.json").read_text())
        sched_name = sched_cfg.get("_class_name", "DDPMScheduler")
        if sched_name not in SUPPORTED_SCHEDULERS:
            raise InputError(self.folder / "scheduler", f"scheduler {sched_name} is not supported "
                                                        f"({', '.join(SUPPORTED_SCHEDULERS)})")
        self.scheduler = getattr(diffusers, sched_name).from_config(sched_cfg)
        if not 0 <= self.timestep < self.scheduler.config.num_train_timesteps:
            raise StageError(f"timestep {self.timestep} outside 0..{self.scheduler.config.num_train_timesteps - 1}")

        self.vae, self.has_skips = load_skip_vae(self.folder / "vae", self.dtype)
        self.unet = diffusers.UNet2DConditionModel.from_pretrained(
            str(self.folder), subfolder="unet", torch_dtype=self.dtype).eval()
        self.views_attention = install_multiview_attention(self.unet)
        tokenizer = AutoTokenizer.from_pretrained(str(self.folder / "tokenizer"))
        text_encoder = CLIPTextModel.from_pretrained(str(self.folder / "text_encoder"), torch_dtype=self.dtype).eval()
        self.vae.to(self.device)
        self.unet.to(self.device)
        text_encoder.to(self.device)
        with torch.no_grad():
            ids = tokenizer(prompt, padding="max_length", max_length=tokenizer.model_max_length,
                            truncation=True, return_tensors="pt").input_ids.to(self.device)
            self.prompt_embeds = text_encoder(ids)[0]
        del text_encoder  # the prompt is fixed: its embedding is all we need

    # -------------------------------------------------------------- batches

    def _refine_batch(self, images, references):
        shapes = [model_size(im.shape[0], im.shape[1], self.size_mode, self.size) for im in images]
        groups: dict[tuple, list[int]] = {}
        for i, s in enumerate(shapes):
            groups.setdefault(s, []).append(i)
        out: list[np.ndarray | None] = [None] * len(images)
        work = [(s, b) for s, idx in groups.items() for b in batches(idx, self.batch_size)]
        for shape, idx in tqdm(work, desc="Difix refine", unit="batch", disable=not self.progress):
            x = np.stack([to_model_size(images[i], shape, self.size_mode) for i in idx])
            refs = None
            if references is not None:
                refs = np.stack([self._fit_reference(references[i], images[i], shape) for i in idx])
            y = self._run(x, refs)
            for k, i in enumerate(idx):
                out[i] = from_model_size(y[k], images[i].shape[:2], self.size_mode)
        return out

    def _fit_reference(self, ref: np.ndarray, image: np.ndarray, shape) -> np.ndarray:
        if ref.shape[:2] != image.shape[:2]:
            ref = resize_image(ref, image.shape[:2])
        return to_model_size(ref, shape, self.size_mode)

    def _to_tensor(self, arr: np.ndarray) -> torch.Tensor:
        t = torch.from_numpy(np.ascontiguousarray(arr.transpose(0, 3, 1, 2)))
        return (t * 2.0 - 1.0).to(self.device, self.dtype)

    @torch.no_grad()
    def _run(self, images: np.ndarray, references: np.ndarray | None) -> np.ndarray:
        """One Difix step on a batch (B, H, W, 3) in 0..1 with H, W multiples of 8."""
        x = self._to_tensor(images)
        views = 1
        if references is not None:
            x = torch.stack([x, self._to_tensor(references)], dim=1).flatten(0, 1)  # (b v) c h w
            views = 2
        self.views_attention.num_views = views
        posterior, skips = encode_with_skips(self.vae, x)
        # Per-image noise from the same seed: results do not depend on the batch an image is in.
        noise = torch.stack([
            torch.randn(posterior.mean.shape[1:], generator=torch.Generator().manual_seed(self.seed))
            for _ in range(x.shape[0])]).to(self.device, posterior.mean.dtype)
        z = (posterior.mean + posterior.std * noise) * self.vae.config.scaling_factor

        self.scheduler.set_timesteps(timesteps=[self.timestep], device=self.device)
        t = self.scheduler.timesteps[0]
        z_in = self.scheduler.scale_model_input(z, t)
        text = self.prompt_embeds.expand(z.shape[0], -1, -1)
        eps = self.unet(z_in, t, encoder_hidden_states=text).sample
        z0 = self.scheduler.step(eps, t, z, generator=torch.Generator(device=self.device).manual_seed(self.seed)).prev_sample

        z0 = z0[::views]  # targets only
        target_skips = [s[::views] for s in skips] if self.has_skips else None
        y = decode_with_skips(self.vae, z0 / self.vae.config.scaling_factor, target_skips)
        y = ((y.float().clamp(-1.0, 1.0) + 1.0) / 2.0).permute(0, 2, 3, 1).cpu().numpy()
        return y.astype(np.float32)

    def close(self) -> None:
        for name in ("vae", "unet", "prompt_embeds"):
            if hasattr(self, name):
                delattr(self, name)
        if torch.cuda.is_available():
            torch.cuda.empty_cache()
