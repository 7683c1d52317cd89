"""Tests of the Gaussian actor, the value network and their use of the shared normaliser."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import IndependentNormal
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from torchrl_maad.modules.normalizer import RunningObservationNorm
from torchrl_maad.modules.policies import NormalizedInput, make_gaussian_actor, make_mlp, make_value_network

OBS, ACT = 11, 3


def _obs(n: int = 8) -> TensorDict:
    return TensorDict({"observation": torch.randn(n, OBS)}, [n])


def test_make_mlp_layout_and_init():
    mlp = make_mlp(OBS, ACT, num_cells=(16, 32), layer_norm=True, init_gain=1.0, head_gain=0.01)
    assert [type(m) for m in mlp] == [nn.Linear, nn.LayerNorm, nn.Tanh, nn.Linear, nn.LayerNorm, nn.Tanh, nn.Linear]
    linears = [m for m in mlp if isinstance(m, nn.Linear)]
    assert all((lin.bias == 0).all() for lin in linears)
    w = linears[0].weight  # 16 x 11, orthogonal init: orthonormal columns
    torch.testing.assert_close(w.T @ w, torch.eye(OBS), atol=1e-5, rtol=0)
    assert linears[-1].weight.abs().max() <= 0.01 + 1e-6
    plain = make_mlp(OBS, ACT)
    assert [type(m) for m in plain] == [nn.Linear, nn.Tanh, nn.Linear, nn.Tanh, nn.Linear]
    assert plain[0].out_features == 128 and plain[2].out_features == 128


def test_actor_outputs_and_distribution():
    actor = make_gaussian_actor(OBS, ACT, init_std=0.3)
    td = actor(_obs())
    assert td["action"].shape == (8, ACT)
    assert td["loc"].shape == td["scale"].shape == (8, ACT)
    assert td["action_log_prob"].shape == (8,)
    assert actor.log_prob_keys == ["action_log_prob"]
    dist = actor.get_dist(td)
    assert isinstance(dist, IndependentNormal)
    torch.testing.assert_close(dist.log_prob(td["action"]), td["action_log_prob"])
    torch.testing.assert_close(td["scale"], torch.full((8, ACT), 0.3))


def test_actor_std_is_state_independent_and_learnable():
    actor = make_gaussian_actor(OBS, ACT)
    td = actor(TensorDict({"observation": torch.randn(5, OBS) * 10}, [5]))
    assert (td["scale"] == td["scale"][0]).all()
    log_std = [p for name, p in actor.named_parameters() if "state_independent_scale" in name]
    assert len(log_std) == 1 and log_std[0].shape == (ACT,)
    torch.testing.assert_close(log_std[0].detach(), torch.full((ACT,), math.log(0.5)))


def test_actor_samples_by_default_and_mean_when_deterministic():
    actor = make_gaussian_actor(OBS, ACT, head_gain=1.0)
    obs = _obs()
    a1, a2 = actor(obs.clone())["action"], actor(obs.clone())["action"]
    assert not torch.equal(a1, a2)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = actor(obs.clone())
    torch.testing.assert_close(td["action"], td["loc"])


def test_no_tanh_and_closed_form_kl():
    actor = make_gaussian_actor(OBS, ACT, init_std=5.0)
    td = actor(_obs(256))
    assert td["action"].abs().max() > 1.0  # unbounded Gaussian samples
    dist = actor.get_dist(td)
    other = IndependentNormal(torch.zeros(256, ACT), torch.full((256, ACT), 0.01))
    kl = torch.distributions.kl_divergence(other, dist)
    assert kl.shape == (256,) and torch.isfinite(kl).all()


def test_value_network():
    value = make_value_network(OBS, layer_norm=True)
    td = value(_obs())
    assert td["state_value"].shape == (8, 1)
    assert value.out_keys == ["state_value"]


def test_normalizer_is_shared_by_reference():
    norm = RunningObservationNorm(OBS)
    actor = make_gaussian_actor(OBS, ACT, normalizer=norm, head_gain=1.0)
    value = make_value_network(OBS, normalizer=norm)
    obs = _obs()
    loc0 = actor(obs.clone())["loc"]
    v0 = value(obs.clone())["state_value"]
    norm.update(torch.randn(1000, OBS) * 3 + 2)
    assert not torch.allclose(actor(obs.clone())["loc"], loc0)
    assert not torch.allclose(value(obs.clone())["state_value"], v0)
    # not registered: absent from state_dict / parameters / buffers
    for module in (actor, value):
        assert not any(k.endswith(("mean", "m2", "count")) for k in module.state_dict())
        assert all(b.dtype != torch.float64 for b in module.buffers())
    wrappers = [m for m in actor.modules() if isinstance(m, NormalizedInput)]
    assert len(wrappers) == 1 and wrappers[0].normalizer is norm


def test_normalizer_shape_is_checked():
    with pytest.raises(ValueError, match="shape"):
        make_gaussian_actor(OBS, ACT, normalizer=RunningObservationNorm(OBS + 1))
    with pytest.raises(ValueError, match="shape"):
        make_value_network(OBS, normalizer=RunningObservationNorm(OBS + 1))
    with pytest.raises(ValueError, match="positive"):
        make_gaussian_actor(OBS, ACT, init_std=0.0)


def _fake_rollout(actor, n: int = 32) -> TensorDict:
    td = TensorDict(
        {
            "observation": torch.randn(n, OBS),
            "next": {
                "observation": torch.randn(n, OBS),
                "reward": torch.randn(n, 1),
                "done": torch.zeros(n, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
        names=["time"],
    )
    td["next", "done"][-1] = True
    td["next", "terminated"][-1] = True
    with torch.no_grad():
        actor(td)
    return td


def test_clip_ppo_loss_backward_reaches_actor_and_critic():
    norm = RunningObservationNorm(OBS)
    norm.update(torch.randn(100, OBS))
    actor = make_gaussian_actor(OBS, ACT, normalizer=norm, layer_norm=True)
    critic = make_value_network(OBS, normalizer=norm, layer_norm=True)
    td = _fake_rollout(actor)
    with torch.no_grad():
        GAE(gamma=0.99, lmbda=0.95, value_network=critic)(td)
    loss = ClipPPOLoss(actor, critic, clip_epsilon=0.1, entropy_coeff=0.0)
    losses = loss(td)
    total = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
    total.backward()
    for module in (actor, critic):
        grads = [p.grad for p in module.parameters()]
        assert all(g is not None and torch.isfinite(g).all() for g in grads)
        assert any(g.abs().sum() > 0 for g in grads)
    assert norm.count.item() == 100  # the loss did not touch the shared statistics
