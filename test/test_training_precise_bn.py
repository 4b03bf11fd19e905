"""Precise BN: running statistics recomputed under the dropout-free eval forward."""
import pytest
import torch
from torch import nn

from scafusion_core.training import precise_bn


class _Net(nn.Module):
    """Dropout in front of a BatchNorm: the train-time statistics are inflated."""

    def __init__(self):
        super().__init__()
        self.drop = nn.Dropout(0.5)
        self.bn = nn.BatchNorm1d(4)
        self.unused_bn = nn.BatchNorm1d(4)           # like CATB: not on the eval path
        self.unused_bn.running_mean.fill_(3.0)

    def forward(self, batch):
        return self.bn(self.drop(batch['x']))


class _Data:
    def __init__(self, xs):
        self.xs = xs

    def __len__(self):
        return len(self.xs)

    def __getitem__(self, i):
        return {'x': self.xs[i]}


def test_recalibrated_stats_match_the_eval_activations(monkeypatch):
    # collate stacks one sample; the real collate builds a SCAFusion batch
    monkeypatch.setattr(precise_bn, 'collate', lambda items: {'x': items[0]['x']})
    torch.manual_seed(0)
    xs = [torch.randn(64, 4) * torch.tensor([1.0, 2.0, 3.0, 4.0]) + 5.0 for _ in range(8)]
    net = _Net().train()
    net.bn.momentum = None
    with torch.no_grad():
        for x in xs:                       # "training": dropout on, BN accumulates
            net({'x': x})
    trained_var = net.bn.running_var.clone()
    allx = torch.cat(xs)
    assert (trained_var > 1.5 * allx.var(0)).all()          # dropout inflated the variance
    weight = net.bn.weight.detach().clone()
    assert precise_bn.recalibrate_bn(net, _Data(xs), num_samples=8) == 1
    assert float(net.unused_bn.running_mean.min()) == 3.0           # left as it was
    assert not net.training and not net.bn.training and net.bn.momentum is None
    mean_of_vars = torch.stack([x.var(0) for x in xs]).mean(0)     # cumulative average
    torch.testing.assert_close(net.bn.running_mean, allx.mean(0), rtol=0, atol=1e-5)
    torch.testing.assert_close(net.bn.running_var, mean_of_vars, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(net.bn.weight, weight)               # nothing else touched
    with pytest.raises(ValueError, match='>= 1 sample'):
        precise_bn.recalibrate_bn(net, _Data(xs), num_samples=0)
