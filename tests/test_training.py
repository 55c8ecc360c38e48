"""The trainer skeleton's own pieces: the weight average."""

import pytest
import torch
from torch import nn

from qgmg.models.training import WeightAverage


def _module(seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 2))


def test_the_average_follows_the_weights_with_its_decay():
    net = _module()
    start = [p.detach().clone() for p in net.parameters()]
    avg = WeightAverage(net, decay=0.5)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(1.0)
    avg.update()  # first step: the warm-up caps the decay at 2/11
    d = 2 / 11
    for a, s, p in zip(avg.shadow, start, net.parameters(), strict=True):
        torch.testing.assert_close(a, d * s + (1 - d) * p.detach())
    for _ in range(200):  # weights held still: the average converges to them
        avg.update()
    for a, p in zip(avg.shadow, net.parameters(), strict=True):
        torch.testing.assert_close(a, p.detach())
    assert avg.steps == 201


def test_swapped_holds_the_average_inside_and_the_own_weights_after():
    net = _module()
    avg = WeightAverage(net, decay=0.9)
    own = [p.detach().clone() for p in net.parameters()]
    with torch.no_grad():
        for a in avg.shadow:
            a.mul_(0.5)
    x = torch.randn(5, 3)
    with avg.swapped() as inside:
        assert inside is net
        for p, a in zip(net.parameters(), avg.shadow, strict=True):
            assert torch.equal(p, a)
        y_avg = net(x)
    for p, w in zip(net.parameters(), own, strict=True):
        assert torch.equal(p, w)  # bit for bit: training goes on from its own weights
    assert not torch.equal(net(x), y_avg)
    with pytest.raises(RuntimeError), avg.swapped():  # restored even when the block fails
        raise RuntimeError("boom")
    for p, w in zip(net.parameters(), own, strict=True):
        assert torch.equal(p, w)


@pytest.mark.parametrize("decay", [0.0, 1.0, -0.1])
def test_a_decay_outside_zero_to_one_is_refused(decay):
    with pytest.raises(ValueError, match="0 < decay < 1"):
        WeightAverage(_module(), decay)
