"""Mixed precision by the hardware (pipeline/scr/precision.py): scr.autocast unset computes in
bfloat16 only on a CPU that has it natively, because emulated bfloat16 is 16-24x slower than float32
(benchmarks/bench_precision.py on an AVX2 EPYC). No GPU here: the CUDA answers are the dtype alone."""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.core.config import build_config, schema_default
from pipeline.core.errors import ConfigError
from pipeline.scr.buffer import BufferConfig
from pipeline.scr.encoder import encode, load_encoder
from pipeline.scr.precision import amp_dtype, autocast_context, cpu_has_native_bf16, describe, precision_name
from pipeline.scr.train import SCRConfig

ROOT = Path(__file__).resolve().parents[1]


def _cpuinfo_flags() -> set[str] | None:
    info = Path("/proc/cpuinfo")
    if not info.is_file():
        return None
    line = next((ln for ln in info.read_text().splitlines() if ln.startswith("flags")), None)
    return set(line.split(":", 1)[1].split()) if line else None


def test_native_bfloat16_is_read_from_the_cpu_as_the_kernel_reports_it():
    flags = _cpuinfo_flags()
    if flags is None:
        pytest.skip("no /proc/cpuinfo flags on this system to compare with")
    capped = not torch.backends.cpu.get_cpu_capability().upper().startswith(("AVX512", "AMX"))
    assert cpu_has_native_bf16() == (bool(flags & {"avx512_bf16", "amx_bf16", "amx_tile"}) and not capped)


def test_kernels_capped_at_avx2_choose_float32_as_an_avx2_only_cpu(tmp_path):
    """A bfloat16 CPU run with ``ATEN_CPU_CAPABILITY=avx2`` picks float32 by itself (what the suite's
    no-bfloat16 run relies on)."""
    import subprocess
    import sys

    code = ("from pipeline.scr.precision import cpu_has_native_bf16, precision_name; "
            "print(cpu_has_native_bf16(), precision_name('cpu', None))")
    env = {k: v for k, v in os.environ.items() if k != "POI_AUTOCAST"}
    env.update(ATEN_CPU_CAPABILITY="avx2", ONEDNN_MAX_CPU_ISA="AVX2", PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "float32"]


def test_explicit_settings_win_and_unset_follows_the_hardware():
    assert amp_dtype("cpu", False) is None and amp_dtype("cuda:1", False) is None
    assert amp_dtype("cpu", True) is torch.bfloat16
    assert amp_dtype("cuda", None) is torch.float16 and amp_dtype(torch.device("cuda", 0), True) is torch.float16
    assert amp_dtype(torch.device("cpu"), None) is (torch.bfloat16 if cpu_has_native_bf16() else None)
    assert amp_dtype("mps", None) is None
    line = describe("cpu", None)
    assert ("bfloat16" if cpu_has_native_bf16() else "float32") in line and "scr.autocast" in line
    assert "chosen by the hardware" in line and line.count("(") == 1
    assert describe("cpu", False) == "precision: float32" and precision_name("cuda", None) == "float16"
    assert precision_name("cpu", True) == "bfloat16" and precision_name("cpu", False) == "float32"


def test_the_autocast_context_computes_in_the_picked_precision():
    x = torch.randn(8, 16)
    w = torch.randn(16, 4)
    with autocast_context("cpu", True):
        assert torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") is torch.bfloat16
        assert (x @ w).dtype is torch.bfloat16
    with autocast_context("cpu", False):
        assert not torch.is_autocast_enabled("cpu") and (x @ w).dtype is torch.float32
    with autocast_context(torch.device("cpu"), None):
        assert torch.is_autocast_enabled("cpu") is cpu_has_native_bf16()
        assert (x @ w).dtype is (torch.bfloat16 if cpu_has_native_bf16() else torch.float32)


def test_the_keys_default_to_the_hardware_and_take_true_false_or_null():
    assert schema_default("scr.autocast") is None and schema_default("scr.buffer.autocast") is None
    assert SCRConfig().autocast is None and BufferConfig().autocast is None
    cfg = build_config(overrides=["scr.autocast=false", "scr.buffer.autocast=true"])
    assert cfg["scr"]["autocast"] is False and cfg["scr"]["buffer"]["autocast"] is True
    assert "autocast" not in build_config()["scr"]  # optional: unset is not written into config.json
    with pytest.raises(ConfigError, match=re.escape("scr.autocast")):
        build_config(overrides=["scr.autocast=fast"])


def test_unset_encodes_exactly_as_the_precision_it_picks():
    enc = load_encoder("xfeat")
    gray = np.random.default_rng(1).random((64, 96), dtype=np.float32)
    auto = encode(enc, gray, autocast=None)
    picked = encode(enc, gray, autocast=cpu_has_native_bf16())
    assert torch.equal(auto, picked)
    if not cpu_has_native_bf16():  # float32 here: the reference model's features, not bfloat16's
        assert not torch.equal(auto, encode(enc, gray, autocast=True))
