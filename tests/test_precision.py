"""Precision and kernel choice: bfloat16 only where the hardware runs it natively, and the hidden
layers' kernel chosen once per inference copy, where it pays."""

import pytest
import torch
from dynamics_helpers import dyn_model, tiny_setup

from qgmg import config
from qgmg.models import gnn, precision
from qgmg.models.gnn_dynamics import GNNDynamics


@pytest.fixture(scope="module")
def tiny():
    return tiny_setup()


def test_model_bf16_means_bf16_only_where_the_cpu_runs_it_natively(tiny, monkeypatch):
    cfg, tree, res = tiny
    model = dyn_model(cfg, tree)
    assert model.model_cfg.bf16
    cases = [({"avx2", "fma"}, False), ({"avx2", "amx_bf16"}, True), ({"avx512_bf16"}, True)]
    for flags, native in cases:
        monkeypatch.setattr(precision, "cpu_flags", lambda flags=flags: frozenset(flags))
        assert precision.native_bf16(torch.device("cpu")) is native
        dyn = GNNDynamics(model, res, cfg.sim, tree, device="cpu")
        assert dyn.bf16 is native
        dtype = next(dyn.model.net.parameters()).dtype
        assert dtype == (torch.bfloat16 if native else torch.float32)
        # an explicit request is obeyed whatever the CPU
        assert GNNDynamics(model, res, cfg.sim, tree, device="cpu", bf16=True).bf16
        assert precision.resolve_bf16(False, cfg.model, "cpu") is False
    off = config.override(cfg, ["model.bf16=false"])
    monkeypatch.setattr(precision, "cpu_flags", lambda: frozenset({"amx_bf16"}))
    model_off = dyn_model(off, tree)
    assert not GNNDynamics(model_off, res, off.sim, tree, device="cpu").bf16
    assert precision.resolve_bf16(None, off.model, "cpu") is False


def test_gnn_dynamics_chooses_its_kernels_once_on_its_own_copy(tiny, monkeypatch):
    cfg, tree, res = tiny
    model = dyn_model(cfg, tree)
    dyn = GNNDynamics(model, res, cfg.sim, tree, device="cpu", bf16=True)
    assert dyn.fused == precision.fused_linear_available(torch.bfloat16)
    kernel = precision.fused_linear if dyn.fused else precision.plain_linear
    assert all(m.linear is kernel for m in dyn.model.modules() if isinstance(m, gnn.MLP))
    # The caller's model is left as it was: float32, plain kernels, so it can still train.
    assert dyn.model is not model and next(model.net.parameters()).dtype == torch.float32
    mlps = [m for m in model.modules() if isinstance(m, gnn.MLP)]
    assert all(m.linear is precision.plain_linear for m in mlps)
    # In float32 the fused kernel pays with AVX-512 only, on large batches only (sized_linear);
    # on AVX2 it is slower on small batches and no faster on large ones.
    cases = (({"avx2", "fma"}, precision.plain_linear), ({"avx512f"}, precision.sized_linear))
    for flags, kernel in cases:
        monkeypatch.setattr(precision, "cpu_flags", lambda flags=flags: frozenset(flags))
        if not precision.fused_linear_available(torch.float32):
            kernel = precision.plain_linear
        f32 = GNNDynamics(model, res, cfg.sim, tree, device="cpu", bf16=False)
        assert f32.fused is (kernel is not precision.plain_linear)
        assert precision.fastest_linear(torch.float32) is kernel
        assert all(m.linear is kernel for m in f32.model.modules() if isinstance(m, gnn.MLP))


def test_sized_kernel_agrees_with_the_plain_one_below_and_above_its_threshold():
    torch.manual_seed(0)
    lin = torch.nn.Linear(16, 8)
    rows_tried = [3, precision._FUSED_F32_MIN_ROWS - 1]
    if precision.fused_linear_available(torch.float32):
        rows_tried += [precision._FUSED_F32_MIN_ROWS, 3000]
    else:  # a torch build without oneDNN's fused linear never gets the sized kernel
        assert precision.fastest_linear(torch.float32) is precision.plain_linear
    for rows in rows_tried:
        x = torch.randn(rows, 16)
        for relu in (True, False):
            with torch.no_grad():
                got = precision.sized_linear(x, lin, relu)
                want = precision.plain_linear(x, lin, relu)
            assert got.shape == (rows, 8)
            torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
