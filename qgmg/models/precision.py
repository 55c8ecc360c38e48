"""Precision and kernel choice for inference: bfloat16 where it runs natively, and the hidden
layers' linear kernel (plain ``nn.Linear`` + ReLU, or oneDNN's fused call where it pays).

Both are resolved once per model copy (``GNNDynamics``, ``EncodeProcessDecode.use_fused_kernels``)
from what this machine's CPU or GPU can do; nothing here holds weights.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import torch
from torch import nn

from qgmg.config import ModelConfig

Linear = Callable[[torch.Tensor, nn.Linear, bool], torch.Tensor]
"""A hidden layer's kernel: (input, layer, ReLU after it?) -> output."""


def plain_linear(x: torch.Tensor, lin: nn.Linear, relu: bool) -> torch.Tensor:
    """lin(x), ReLU'd if asked: the path that trains and runs anywhere."""
    y = lin(x)
    return torch.relu_(y) if relu else y


def fused_linear(x: torch.Tensor, lin: nn.Linear, relu: bool) -> torch.Tensor:
    """The same as ``plain_linear`` in one oneDNN call (CPU, inference only, bias required).

    The fused call adds the bias (and applies ReLU) inside the matmul instead of a separate bias
    copy and activation pass over the output: in bf16 linear+ReLU runs about 2x faster.
    """
    act = "relu" if relu else "none"
    return torch.ops.mkldnn._linear_pointwise(x, lin.weight, lin.bias, act, [], "")


@functools.cache
def fused_linear_available(dtype: torch.dtype = torch.float32) -> bool:
    """Whether this torch build and CPU run oneDNN's fused linear in ``dtype`` (probed once per
    dtype): in bfloat16 it needs a CPU with bf16 instructions, and refuses elsewhere."""
    try:
        x = torch.ones(2, 2, dtype=dtype)
        eye, zero = torch.eye(2, dtype=dtype), torch.zeros(2, dtype=dtype)
        torch.ops.mkldnn._linear_pointwise(x, eye, zero, "relu", [], "")
        return True
    except (AttributeError, RuntimeError):
        return False


@functools.cache
def cpu_flags() -> frozenset[str]:
    """This machine's CPU feature flags (Linux /proc/cpuinfo; empty where it cannot be read)."""
    try:
        with open("/proc/cpuinfo") as fh:
            return frozenset(next((ln for ln in fh if ln.startswith("flags")), "").split()[2:])
    except OSError:
        return frozenset()


# Rows below which float32's fused call loses to the plain one: it costs ~20 us whatever the
# size (AVX-512, 1 thread: 64 rows 24 against 9 us, 512 rows 35 against 34, 1458 rows 64 against
# 90, 8000 rows 223 against 475).
_FUSED_F32_MIN_ROWS = 1024


def sized_linear(x: torch.Tensor, lin: nn.Linear, relu: bool) -> torch.Tensor:
    """``fused_linear`` on batches large enough for it to pay, ``plain_linear`` below (the two
    agree to rounding): the float32 kernel of AVX-512 CPUs."""
    if x.shape[0] >= _FUSED_F32_MIN_ROWS:
        return fused_linear(x, lin, relu)
    return plain_linear(x, lin, relu)


def fastest_linear(dtype: torch.dtype) -> Linear:
    """The hidden layers' fastest CPU inference kernel in ``dtype`` on this machine.

    In bfloat16 the fused call runs linear+ReLU about 2x faster at every size. In float32 it pays
    only with AVX-512, and only on large batches (``sized_linear``): there (Zen 5, 1 thread) a
    full local-preset episode took 3.2 s against 4.1 s plain, while a generator sample, on
    ~1.5K-row graphs, took 27-32 ms fused against 24 ms plain. On an AVX2 CPU it was no faster on
    9.5K-row batches and 2x slower on the 300-row ones of coarse graphs (a full episode 4.90 s
    fused against 4.31 s plain, a minimal one 0.92 against 0.76 s).
    """
    if not fused_linear_available(dtype):
        return plain_linear
    if dtype == torch.bfloat16:
        return fused_linear
    return sized_linear if "avx512f" in cpu_flags() else plain_linear


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` runs bfloat16 matmuls natively: CUDA with bf16 support, or a CPU with
    AMX or AVX512-BF16. Elsewhere bf16 is emulated: on an AVX2 CPU a 4096x128 @ 128x128
    linear+ReLU measured 18x slower than in float32."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    return device.type == "cpu" and bool({"amx_bf16", "avx512_bf16"} & cpu_flags())


def resolve_bf16(bf16: bool | None, model_cfg: ModelConfig, device: str | torch.device) -> bool:
    """The rollout precision: an explicit ``bf16`` as given (the bf16 benchmarks compare both);
    None: ``model.bf16`` where the hardware runs bfloat16 natively, float32 elsewhere."""
    if bf16 is None:
        return bool(model_cfg.bf16 and native_bf16(torch.device(device)))
    return bool(bf16)
