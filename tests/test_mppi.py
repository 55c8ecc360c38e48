"""MPPI on an analytic point mass (x_{t+1} = x_t + a_t, quadratic cost)."""

import dataclasses

import pytest
import torch

from qgmg import config as C
from qgmg.planning.cost import discount_weights
from qgmg.planning.mppi import MPPI, MPPIOptions, mppi_weights, range_scale, unit_scale

OPTS = MPPIOptions(
    horizon=8,
    samples=32,
    noise_var=3.6e-5,
    temperature=0.1,
    max_action=0.02,
    iters_first=5,
    iters_after=3,
    cost_scale="range",
)
GOAL = torch.tensor([0.08, -0.05, 0.03])


def _point_mass_cost(x: torch.Tensor, horizon: int):
    w = discount_weights(horizon, 0.95)
    calls = []

    def evaluate(actions: torch.Tensor) -> torch.Tensor:
        calls.append(actions.shape)
        traj = x + torch.cumsum(actions, dim=1)  # (S, H, 3)
        return (w * (traj - GOAL).square().sum(-1)).sum(-1)

    return evaluate, calls


def _closed_loop(opts: MPPIOptions, seed: int, steps: int = 40, replan: int = 2):
    mppi = MPPI(opts, seed=seed)
    x = torch.zeros(3)
    executed = []
    n_calls = 0
    for _ in range(0, steps, replan):
        evaluate, calls = _point_mass_cost(x, opts.horizon)
        plan = mppi.command(evaluate)
        n_calls += len(calls)
        assert all(c == (opts.samples, opts.horizon, 3) for c in calls)  # one batched call each
        for a in plan[:replan]:
            x = x + a
            executed.append(a)
        mppi.shift(replan)
    return x, torch.stack(executed), n_calls


@pytest.mark.parametrize("scale,temp", [("range", 0.1), ("none", 1e-3)])
def test_point_mass_reaches_goal(scale, temp):
    opts = dataclasses.replace(OPTS, cost_scale=scale, temperature=temp)
    x, actions, n_calls = _closed_loop(opts, seed=0)
    assert float(GOAL.norm()) > 0.09  # starts ~10 cm (>= 5 steps at the bound) away
    assert float((x - GOAL).norm()) < 0.01
    assert float(actions.abs().max()) <= opts.max_action + 1e-7  # bounds respected
    assert n_calls == 5 + 19 * 3  # iters_first once, iters_after for every warm replan


def test_deterministic_with_seed():
    a = _closed_loop(OPTS, seed=3)[1]
    b = _closed_loop(OPTS, seed=3)[1]
    c = _closed_loop(OPTS, seed=4)[1]
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_weights_sum_to_one_and_favour_low_cost():
    mppi = MPPI(OPTS, seed=0)
    evaluate, _ = _point_mass_cost(torch.zeros(3), OPTS.horizon)
    mppi.command(evaluate)
    w, c = mppi.last_weights, mppi.last_costs
    assert w.shape == (OPTS.samples,)
    assert float(w.sum()) == pytest.approx(1.0, abs=1e-6)
    assert int(w.argmax()) == int(c.argmin())
    assert bool((w >= 0).all())


def test_weights_handle_nonfinite_and_flat_costs():
    c = torch.tensor([1.0, float("nan"), 0.5, float("inf")])
    for scale in (unit_scale, range_scale):
        w = mppi_weights(c, 0.1, scale)
        assert float(w.sum()) == pytest.approx(1.0)
        assert float(w[1]) == 0.0 and float(w[3]) == 0.0
        assert float(w[2]) > float(w[0]) > 0.0
    flat = mppi_weights(torch.full((4,), 2.0), 0.1, range_scale)
    assert flat.tolist() == pytest.approx([0.25] * 4)
    dead = mppi_weights(torch.full((3,), float("nan")), 0.1)
    assert dead.tolist() == [1.0, 0.0, 0.0]  # keep the current plan


def test_sample_zero_is_the_plan_and_samples_are_clipped():
    mppi = MPPI(dataclasses.replace(OPTS, noise_var=1.0), seed=0)
    mppi.plan[:] = 0.01
    s = mppi.sample()
    assert torch.equal(s[0], mppi.plan)
    assert float(s.abs().max()) == pytest.approx(OPTS.max_action)


def test_shift_warm_start_fills_tail():
    for fill, tail in [("zero", 0.0), ("repeat", 7.0)]:
        mppi = MPPI(dataclasses.replace(OPTS, warm_fill=fill), seed=0)
        mppi.plan = torch.arange(8, dtype=torch.float32)[:, None].repeat(1, 3)
        mppi.shift(3)
        assert mppi.plan[:, 0].tolist() == [3, 4, 5, 6, 7, tail, tail, tail]


def test_options_from_config_and_validation():
    cfg = C.preset("paper")
    opts = MPPIOptions.from_config(cfg.plan, cfg.sim.max_action)
    assert (opts.horizon, opts.samples, opts.iters_first, opts.iters_after) == (32, 64, 5, 3)
    assert opts.noise_var == pytest.approx(3.6e-5)
    with pytest.raises(ValueError, match="temperature"):
        MPPI(dataclasses.replace(opts, temperature=0.0))
    with pytest.raises(ValueError, match="cost_scale"):
        MPPI(dataclasses.replace(opts, cost_scale="bogus"))
    mppi = MPPI(OPTS)
    with pytest.raises(ValueError, match="expected \\(32,\\)"):
        mppi.refine(lambda a: torch.zeros(3), 1)
