"""Mixed precision of SCR's torch work (the encoder, the head's training and prediction).

``scr.autocast`` / ``scr.buffer.autocast``: true forces mixed precision, false turns it off, unset
(None, the default) chooses by the hardware: float16 on CUDA; bfloat16 on a CPU that computes it
natively (AVX512-BF16 or AMX), float32 on any other CPU. Emulated bfloat16 is far slower than
float32: measured on a 2-vCPU AMD EPYC (Zen 3, AVX2 only, one thread), XFeat at 640x480 took
1.77 s in bfloat16 against 0.074 s in float32 and a head step of 5120 pixels 5.6 s against 0.34 s
(`benchmarks/bench_precision.py`); on the Xeon with AMX the project measured before, bfloat16 is
the fast one. ``$POI_AUTOCAST`` (``1``/``true`` or ``0``/``false``) stands in for an unset setting, so
that a whole test suite can be run at either precision on any CPU; ``$ATEN_CPU_CAPABILITY=avx2``
(with ``$ONEDNN_MAX_CPU_ISA=AVX2``) makes a bfloat16 CPU choose and compute as an AVX2-only one.
"""
from __future__ import annotations

import os


def env_autocast() -> bool | None:
    """``$POI_AUTOCAST`` as a setting: True, False, or None when unset or empty."""
    text = os.environ.get("POI_AUTOCAST", "").strip().lower()
    if not text:
        return None
    if text in ("1", "true", "yes", "on"):
        return True
    if text in ("0", "false", "no", "off"):
        return False
    from ..core.errors import ConfigError

    raise ConfigError("$POI_AUTOCAST", f"expected 1/true or 0/false, got {text!r}")


def cpu_has_native_bf16() -> bool:
    """Whether this CPU computes bfloat16 in hardware (AVX512-BF16 or AMX tiles) and torch's kernels
    may use it: ``$ATEN_CPU_CAPABILITY`` capped below AVX-512 (e.g. ``avx2``) means the AVX2 kernels,
    which emulate bfloat16, so such a run computes in float32 as an AVX2-only CPU does."""
    import torch

    cpu = torch.cpu
    checks = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    if not any(bool(getattr(cpu, name)()) for name in checks if hasattr(cpu, name)):
        return False
    capability = getattr(getattr(torch.backends, "cpu", None), "get_cpu_capability", lambda: "AVX512")()
    return str(capability).upper().startswith(("AVX512", "AMX"))


def amp_dtype(device, autocast: bool | None):
    """The torch dtype autocast uses for ``device`` (``"cpu"``, ``"cuda[:N]"``, ``"mps"`` or a
    ``torch.device``), or None for plain float32. ``autocast``: True, False, or None (auto, above)."""
    import torch

    if autocast is None:
        autocast = env_autocast()
    if autocast is False:
        return None
    kind = str(device).split(":")[0]
    if kind == "cuda":
        return torch.float16
    if kind == "cpu":
        return torch.bfloat16 if (autocast or cpu_has_native_bf16()) else None
    return torch.bfloat16 if autocast else None  # mps: the CPU autocast of before only when asked for


def autocast_context(device, autocast: bool | None):
    """The ``torch.autocast`` context for ``device`` at the precision :func:`amp_dtype` picks
    (disabled, plain float32, where it picks none). Every SCR forward pass runs under it."""
    import torch

    dtype = amp_dtype(device, autocast)
    kind = "cuda" if str(device).startswith("cuda") else "cpu"
    return torch.autocast(kind, dtype=dtype or torch.bfloat16, enabled=dtype is not None)


def precision_name(device, autocast: bool | None) -> str:
    """``"float32"``, ``"bfloat16"`` or ``"float16"``: what :func:`amp_dtype` picks, as text."""
    dtype = amp_dtype(device, autocast)
    return "float32" if dtype is None else str(dtype).replace("torch.", "")


def describe(device, autocast: bool | None) -> str:
    """One line for the logs: which precision the run computes in, and why."""
    name = precision_name(device, autocast)
    if autocast is None and env_autocast() is not None:
        return f"precision: {name}, forced by $POI_AUTOCAST"
    if autocast is None and str(device).split(":")[0] == "cpu":
        why = ("this CPU computes bfloat16 natively" if name == "bfloat16" else
               "this CPU has no native bfloat16, and emulated it is ~20x slower than float32")
        return f"precision: {name}, chosen by the hardware: {why} (scr.autocast = true / false forces it)"
    return f"precision: {name}"
