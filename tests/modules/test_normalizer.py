import pytest
import torch

from torchrl_maad.modules import RunningObservationNorm


def test_statistics_equal_a_direct_computation_whatever_the_batching():
    x = torch.randn(1000, 3, dtype=torch.float64) * torch.tensor([4.0, 0.01, 1.0]) + 2
    norm = RunningObservationNorm(3)
    for chunk in x.split(37):
        norm.update(chunk.float())
    torch.testing.assert_close(norm.mean, x.mean(0), rtol=1e-6, atol=1e-6)
    std = x.std(0, unbiased=False).clamp_min(0.1)  # the 0.1 floor of the released code
    torch.testing.assert_close(norm.scale, std, rtol=1e-5, atol=1e-6)


def test_forward_normalises_clamps_and_follows_updates():
    norm = RunningObservationNorm(2, clip=5.0)
    y = torch.tensor([[1.0, -2.0]])
    torch.testing.assert_close(norm(y), y)  # no statistics yet: identity
    norm.update(torch.tensor([[0.0, 0.0], [2.0, 2.0]]))
    torch.testing.assert_close(norm(torch.tensor([[1.0, 3.0]])), torch.tensor([[0.0, 2.0]]))
    assert norm(torch.tensor([[1e6, -1e6]])).abs().max() == 5.0
    norm.update(torch.tensor([[10.0, 10.0]] * 100))  # the cached cast copies are refreshed
    torch.testing.assert_close(norm(norm.mean.float().unsqueeze(0)), torch.zeros(1, 2))


def test_state_dict_roundtrip_refreshes_forward():
    a, b = RunningObservationNorm(2), RunningObservationNorm(2)
    x = torch.randn(50, 2) * 3 + 1
    a.update(x)
    b(x)  # fill b's cache with its (empty) statistics
    b.load_state_dict(a.state_dict())
    torch.testing.assert_close(b(x), a(x))


def test_shape_is_checked():
    with pytest.raises(ValueError):
        RunningObservationNorm(3).update(torch.randn(4, 2))
    with pytest.raises(ValueError):
        RunningObservationNorm(3, clip=0)
