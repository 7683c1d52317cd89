import pytest
import torch
from tensordict import TensorDict
from torch import distributions as D
from torchrl.modules import TanhNormal
from torchrl.objectives import ClipPPOLoss

from torchrl_maad.modules import RunningObservationNorm, make_gaussian_actor, make_value_network
from torchrl_maad.objectives import LeanClipPPOLoss
from torchrl_maad.objectives._gaussian import diagonal_normal_entropy, diagonal_normal_kl, diagonal_normal_log_prob

OBS, ACT, BATCH = 5, 3, 64


@pytest.fixture
def nets():
    torch.manual_seed(0)
    norm = RunningObservationNorm(OBS)
    norm.update(torch.randn(100, OBS) * 3 + 1)
    actor = make_gaussian_actor(OBS, ACT, normalizer=norm, num_cells=(16, 16))
    critic = make_value_network(OBS, normalizer=norm, num_cells=(16, 16))
    return actor, critic


def _data(actor, generator_seed=1):
    torch.manual_seed(generator_seed)
    data = TensorDict({"observation": torch.randn(BATCH, OBS) * 2}, [BATCH])
    with torch.no_grad():
        data = actor(data)
    # Move the policy away from the behaviour one so that ratios are clipped.
    data["action_log_prob"] = data["action_log_prob"] + 0.3 * torch.randn(BATCH)
    data["advantage"] = torch.randn(BATCH, 1)
    data["value_target"] = torch.randn(BATCH, 1)
    return data


def _grads(loss_td, params):
    total = sum(v for k, v in loss_td.items() if k.startswith("loss_"))
    return torch.autograd.grad(total, params)


CONFIGS = [
    dict(loss_critic_type="l2"),
    dict(loss_critic_type="smooth_l1", critic_coeff=0.5),
    dict(loss_critic_type="l1", entropy_bonus=True, entropy_coeff=0.01),
    dict(loss_critic_type="l2", clip_epsilon=(0.1, 0.3)),
    dict(loss_critic_type="l2", reduction="sum"),
]


class TestMatchesClipPPOLoss:
    @pytest.mark.parametrize("kwargs", CONFIGS)
    def test_values_and_gradients(self, nets, kwargs):
        actor, critic = nets
        lean = LeanClipPPOLoss(actor, critic, functional=False, **kwargs)
        reference = ClipPPOLoss(actor, critic, functional=False, **kwargs)
        assert lean.lean_unsupported is None
        data = _data(actor)
        out, ref = lean(data), reference(data)
        assert set(out.keys()) == set(ref.keys())
        for key in ref.keys():
            torch.testing.assert_close(out[key], ref[key], rtol=1e-5, atol=1e-6, msg=key)
        assert ref["clip_fraction"] > 0  # the clipped branch is exercised
        params = list(actor.parameters()) + list(critic.parameters())
        for g, r in zip(_grads(out, params), _grads(ref, params)):
            torch.testing.assert_close(g, r, rtol=1e-5, atol=1e-7)

    def test_forward_tensors_is_forward(self, nets):
        actor, critic = nets
        loss = LeanClipPPOLoss(actor, critic, functional=False, loss_critic_type="l2")
        data = _data(actor)
        out = loss.forward_tensors(
            data["observation"], data["action"], data["action_log_prob"], data["advantage"], data["value_target"]
        )
        for key, value in loss(data).items():
            torch.testing.assert_close(out[key], value)

    def test_one_actor_pass_shared_with_another_loss(self, nets):
        # policy_params computed by the caller on a larger batch (agent rows first) give the same
        # loss and gradients as the loss's own actor pass.
        actor, critic = nets
        loss = LeanClipPPOLoss(actor, critic, functional=False, loss_critic_type="l2")
        assert loss.tensor_policy is actor.module[0]
        data = _data(actor)
        args = (data["observation"], data["action"], data["action_log_prob"], data["advantage"], data["value_target"])
        params = list(actor.parameters()) + list(critic.parameters())
        own = loss.forward_tensors(*args)
        loc, scale = loss.policy_params(torch.cat([data["observation"], torch.randn(7, OBS)]))
        shared = loss.forward_tensors(*args, policy_params=(loc[:BATCH], scale[:BATCH]))
        for key in own:
            torch.testing.assert_close(shared[key], own[key], msg=key)
        for g, r in zip(_grads(shared, params), _grads(own, params)):
            torch.testing.assert_close(g, r)

    def test_actor_only(self, nets):
        actor, _ = nets
        lean = LeanClipPPOLoss(actor, functional=False)
        data = _data(actor)
        torch.testing.assert_close(lean(data)["loss_objective"], ClipPPOLoss(actor, functional=False)(data)["loss_objective"])


class TestFallback:
    def test_functional_loss_uses_parent_forward(self, nets):
        actor, critic = nets
        lean = LeanClipPPOLoss(actor, critic, loss_critic_type="l2")  # functional=True by default
        assert lean.lean_unsupported == "functional=True"
        with pytest.raises(RuntimeError, match="functional=True"):
            lean.forward_tensors(torch.zeros(1, OBS), torch.zeros(1, ACT), torch.zeros(1), torch.zeros(1, 1))
        data = _data(actor)
        ref = ClipPPOLoss(actor, critic, loss_critic_type="l2")(data)
        torch.testing.assert_close(lean(data)["loss_objective"], ref["loss_objective"])

    def test_tanh_normal_actor_is_not_lean(self):
        from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
        from torchrl.modules import ProbabilisticActor

        net = torch.nn.Sequential(torch.nn.Linear(OBS, ACT), AddStateIndependentNormalScale(ACT))
        actor = ProbabilisticActor(
            TensorDictModule(net, ["observation"], ["loc", "scale"]),
            in_keys=["loc", "scale"],
            distribution_class=TanhNormal,
            return_log_prob=True,
        )
        lean = LeanClipPPOLoss(actor, functional=False)
        assert "TanhNormal" in lean.lean_unsupported

    def test_missing_advantage_is_computed_by_the_parent(self, nets):
        actor, critic = nets
        lean = LeanClipPPOLoss(actor, critic, functional=False, loss_critic_type="l2")
        data = _data(actor).exclude("advantage", "value_target")
        data["next"] = TensorDict(
            {
                "observation": torch.randn(BATCH, OBS),
                "reward": torch.randn(BATCH, 1),
                "done": torch.zeros(BATCH, 1, dtype=torch.bool),
                "terminated": torch.zeros(BATCH, 1, dtype=torch.bool),
            },
            [BATCH],
        )
        out = lean(data.clone())
        ref = ClipPPOLoss(actor, critic, functional=False, loss_critic_type="l2")(data.clone())
        torch.testing.assert_close(out["loss_objective"], ref["loss_objective"])


class TestFormulas:
    def test_against_torch_distributions(self):
        loc, scale, value = torch.randn(7, 4), torch.rand(7, 4) + 0.1, torch.randn(7, 4)
        dist = D.Independent(D.Normal(loc, scale), 1)
        torch.testing.assert_close(diagonal_normal_log_prob(value, loc, scale), dist.log_prob(value))
        torch.testing.assert_close(diagonal_normal_entropy(scale), dist.entropy())
        other = D.Independent(D.Normal(torch.randn(7, 4), torch.rand(7, 4) + 0.1), 1)
        kl = diagonal_normal_kl(loc, scale, other.base_dist.loc, other.base_dist.scale)
        torch.testing.assert_close(kl, D.kl_divergence(dist, other))
