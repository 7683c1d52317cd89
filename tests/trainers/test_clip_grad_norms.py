"""clip_grad_norms: per-group clipping from one foreach norm, as nn.utils.clip_grad_norm_ per group."""
import pytest
import torch
from torch import nn

from torchrl_maad.trainers.imitation import clip_grad_norms


@pytest.mark.parametrize("scale", [1e-3, 1.0, 100.0])
def test_matches_clip_grad_norm_per_group(scale):
    torch.manual_seed(0)
    nets = [nn.Sequential(nn.Linear(5, 7), nn.Tanh(), nn.Linear(7, 2)), nn.Linear(5, 1)]
    unused = nn.Parameter(torch.zeros(3))  # no gradient: skipped, as clip_grad_norm_ skips it
    groups = [[*nets[0].parameters(), unused], list(nets[1].parameters())]
    x = torch.randn(16, 5)
    (scale * (nets[0](x).pow(2).sum() + nets[1](x).sum())).backward()
    expected_grads, expected_norms = [], []
    for group in groups:
        copies = [nn.Parameter(p.detach().clone()) for p in group]
        for c, p in zip(copies, group):
            c.grad = None if p.grad is None else p.grad.clone()
        expected_norms.append(nn.utils.clip_grad_norm_(copies, 0.5))
        expected_grads.append([c.grad for c in copies])
    norms = clip_grad_norms(groups, 0.5)
    for norm, expected in zip(norms, expected_norms):
        torch.testing.assert_close(norm, expected)
    for group, grads in zip(groups, expected_grads):
        for p, g in zip(group, grads):
            if g is None:
                assert p.grad is None
            else:
                torch.testing.assert_close(p.grad, g)
    assert all(torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in g if p.grad is not None])) <= 0.5 + 1e-5
               for g in groups)


def test_a_group_without_gradients_gives_a_zero_norm():
    p = nn.Parameter(torch.ones(2))
    assert clip_grad_norms([[p]], 1.0)[0].item() == 0.0
