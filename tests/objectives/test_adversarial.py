import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.objectives import GAILLoss

from torchrl_maad.envs.transforms._adversarial import AdversarialRewardTransform
from torchrl_maad.modules.discriminator import Discriminator
from torchrl_maad.modules.normalizer import RunningObservationNorm
from torchrl_maad.objectives.adversarial import AdversarialDiscriminatorLoss

OBS, ACT = 4, 2
S_NEXT = ["observation", ("next", "observation")]


@pytest.fixture(autouse=True)
def _one_thread():
    """Small matrices on a shared 2-core box: intra-op threading only adds contention."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def side(n, shift=0.0):
    return TensorDict(
        {
            "observation": torch.randn(n, OBS) + shift,
            ("next", "observation"): torch.randn(n, OBS) + shift,
            "action": torch.randn(n, ACT),
        },
        [n],
    )


def make_disc(**kwargs):
    return Discriminator(OBS, num_cells=(16, 16), **kwargs)


def make_data(n_expert=8, n_agent=8):
    return TensorDict(expert=side(n_expert, 1.0), agent=side(n_agent))


def logits_of(disc, td):
    return disc(td.clone())["d_logits"].reshape(-1)


def input_grads(disc, inputs):
    """Independent reference: d logit / d inputs, all in_keys concatenated."""
    leaves = {key: value.detach().clone().requires_grad_(True) for key, value in inputs.items()}
    logits = disc(TensorDict(leaves, [next(iter(leaves.values())).shape[0]]))["d_logits"]
    grads = torch.autograd.grad(logits.sum(), list(leaves.values()))
    return torch.cat(grads, -1)


def total(out):
    return sum(value for key, value in out.items() if key.startswith("loss_"))


def test_output_keys():
    loss = AdversarialDiscriminatorLoss(make_disc())
    out = loss(make_data())
    assert set(out.keys()) == set(loss.out_keys) == {
        "loss_discriminator", "loss_entropy", "loss_gradient_penalty",
        "expert_accuracy", "agent_accuracy", "expert_prob", "agent_prob", "entropy", "gradient_penalty",
    }
    assert out.batch_size == torch.Size([])
    for key in ("expert_accuracy", "agent_accuracy", "expert_prob", "agent_prob", "entropy", "gradient_penalty"):
        assert not out[key].requires_grad
    no_gp = AdversarialDiscriminatorLoss(make_disc(), gradient_penalty=None)
    assert "loss_gradient_penalty" not in no_gp(make_data()).keys()
    expected = [(s, *k) for s in ("expert", "agent") for k in (("observation",), ("next", "observation"))]
    assert loss.in_keys == expected


def test_bce_entropy_and_diagnostics_match_torch():
    disc = make_disc().eval()  # eval: spectral norm does not move between the calls below
    loss = AdversarialDiscriminatorLoss(disc, gradient_penalty=None, entropy_coeff=0.01)
    data = make_data(6, 10)
    out = loss(data)
    z_e, z_a = logits_of(disc, data["expert"]), logits_of(disc, data["agent"])
    probs = torch.sigmoid(torch.cat([z_e, z_a]))
    labels = torch.cat([torch.ones(6), torch.zeros(10)])
    torch.testing.assert_close(out["loss_discriminator"], F.binary_cross_entropy(probs, labels))
    entropy = torch.distributions.Bernoulli(logits=torch.cat([z_e, z_a])).entropy().mean()
    torch.testing.assert_close(out["entropy"], entropy)
    torch.testing.assert_close(out["loss_entropy"], -0.01 * entropy)
    torch.testing.assert_close(out["expert_prob"], torch.sigmoid(z_e).mean())
    torch.testing.assert_close(out["agent_prob"], torch.sigmoid(z_a).mean())
    torch.testing.assert_close(out["expert_accuracy"], (z_e > 0).float().mean())
    torch.testing.assert_close(out["agent_accuracy"], (z_a < 0).float().mean())


def test_wgan_gp_matches_direct_autograd(monkeypatch):
    norm = RunningObservationNorm(OBS)
    norm.update(torch.randn(200, OBS) * 2)
    disc = make_disc(normalizer=norm).eval()
    loss = AdversarialDiscriminatorLoss(disc, gp_lambda=3.0)
    data = make_data(8, 8)
    alpha = torch.rand(8, 1, generator=torch.Generator().manual_seed(123))
    monkeypatch.setattr(loss, "_sample_alpha", lambda num, device, dtype: alpha.to(device, dtype))
    out = loss(data)
    mixed = {key: alpha * data["expert", key] + (1 - alpha) * data["agent", key] for key in S_NEXT}
    grads = input_grads(disc, mixed)
    expected = ((grads.norm(dim=-1) - 1) ** 2).mean()
    torch.testing.assert_close(out["gradient_penalty"], expected)
    torch.testing.assert_close(out["loss_gradient_penalty"], 3.0 * expected)


def test_wgan_gp_uses_one_alpha_per_sample(monkeypatch):
    loss = AdversarialDiscriminatorLoss(make_disc())
    shapes = []
    original = loss._sample_alpha
    monkeypatch.setattr(loss, "_sample_alpha", lambda num, **kw: shapes.append(num) or original(num, **kw))
    loss(make_data(5, 5))
    assert shapes == [5]
    assert original(5, device=torch.device("cpu"), dtype=torch.float32).shape == (5, 1)


def test_generator_makes_the_penalty_reproducible():
    disc = make_disc().eval()
    data = make_data(5, 9)  # unequal: the resampling indices come from the generator too
    first = AdversarialDiscriminatorLoss(disc, generator=torch.Generator().manual_seed(7))(data)
    second = AdversarialDiscriminatorLoss(disc, generator=torch.Generator().manual_seed(7))(data)
    torch.testing.assert_close(first["gradient_penalty"], second["gradient_penalty"])


def test_r1_matches_direct_autograd():
    disc = make_disc().eval()
    loss = AdversarialDiscriminatorLoss(disc, gradient_penalty="r1", gp_lambda=0.5)
    data = make_data(7, 3)
    out = loss(data)
    grads = input_grads(disc, {key: data["expert", key] for key in S_NEXT})
    expected = grads.pow(2).sum(-1).mean()
    torch.testing.assert_close(out["gradient_penalty"], expected)
    torch.testing.assert_close(out["loss_gradient_penalty"], 0.5 * expected)


def test_penalty_is_differentiable():
    disc = make_disc(spectral_norm=False)
    loss = AdversarialDiscriminatorLoss(disc)
    out = loss(make_data())
    grads = torch.autograd.grad(out["loss_gradient_penalty"], list(disc.parameters()), allow_unused=True)
    assert any(g is not None and g.abs().sum() > 0 for g in grads)


@pytest.mark.parametrize("n_expert,n_agent", [(4, 12), (12, 4)])
def test_unequal_batch_sizes(n_expert, n_agent):
    loss = AdversarialDiscriminatorLoss(make_disc(), reduction="none")
    out = loss(make_data(n_expert, n_agent))
    assert out["loss_discriminator"].shape == (n_expert + n_agent,)
    assert out["loss_entropy"].shape == (n_expert + n_agent,)
    assert out["loss_gradient_penalty"].shape == (max(n_expert, n_agent),)


def test_multi_dim_batches_are_flattened():
    data = TensorDict(expert=side(12).reshape(3, 4), agent=side(10).reshape(2, 5))
    out = AdversarialDiscriminatorLoss(make_disc(), reduction="none")(data)
    assert out["loss_discriminator"].shape == (22,)


def test_reductions_agree():
    disc = make_disc().eval()
    data = make_data(6, 6)
    kwargs = dict(gradient_penalty="r1")
    none = AdversarialDiscriminatorLoss(disc, reduction="none", **kwargs)(data)
    mean = AdversarialDiscriminatorLoss(disc, reduction="mean", **kwargs)(data)
    summed = AdversarialDiscriminatorLoss(disc, reduction="sum", **kwargs)(data)
    for key in ("loss_discriminator", "loss_entropy", "loss_gradient_penalty"):
        torch.testing.assert_close(none[key].mean(), mean[key])
        torch.testing.assert_close(none[key].sum(), summed[key])


def test_gradients_reach_discriminator_parameters_only():
    norm = RunningObservationNorm(OBS)
    norm.update(torch.randn(50, OBS))
    stats = {k: v.clone() for k, v in norm.state_dict().items()}
    disc = make_disc(normalizer=norm)
    bystander = nn.Linear(OBS, 1)
    data = make_data()
    leaf = torch.randn(8, OBS, requires_grad=True)
    data["agent", "observation"] = leaf * 1.0 + bystander.weight.sum()  # inputs that carry a graph
    loss = AdversarialDiscriminatorLoss(disc)
    assert {id(p) for p in loss.parameters()} == {id(p) for p in disc.parameters()}
    total(loss(data)).backward()
    for name, param in disc.named_parameters():
        assert param.grad is not None and param.grad.abs().sum() > 0, name
    assert leaf.grad is None and bystander.weight.grad is None
    assert all(torch.equal(stats[k], v) for k, v in norm.state_dict().items())


def test_set_keys():
    loss = AdversarialDiscriminatorLoss(make_disc())
    with pytest.raises(ValueError):
        loss.set_keys(not_a_key="x")
    loss.set_keys(expert="demos", agent=("replay", "batch"))
    assert ("demos", "observation") in loss.in_keys and ("replay", "batch", "next", "observation") in loss.in_keys
    data = TensorDict({"demos": side(4), ("replay", "batch"): side(4)})
    assert torch.isfinite(loss(data)["loss_discriminator"])


def test_prediction_key_follows_the_discriminator():
    loss = AdversarialDiscriminatorLoss(make_disc(out_key="logit"))
    assert loss.tensor_keys.discriminator_pred == "logit"
    assert torch.isfinite(loss(make_data())["loss_discriminator"])


def test_gail_bc_keys_and_keyword_call():
    disc = Discriminator([OBS, ACT], in_keys=["observation", "action"], num_cells=(8, 8))
    loss = AdversarialDiscriminatorLoss(disc)
    assert ("expert", "action") in loss.in_keys
    assert torch.isfinite(loss(make_data())["loss_gradient_penalty"])
    _ = loss.select_out_keys("loss_discriminator")
    value = loss(
        expert_observation=torch.randn(3, OBS), expert_action=torch.randn(3, ACT),
        agent_observation=torch.randn(5, OBS), agent_action=torch.randn(5, ACT),
    )
    assert value.shape == () and value.requires_grad


def test_schedulable_coefficients_and_bad_penalty():
    loss = AdversarialDiscriminatorLoss(make_disc())
    loss.entropy_coeff = 0.0
    loss.gp_lambda = 1.0
    assert isinstance(loss.entropy_coeff, torch.Tensor) and float(loss.gp_lambda) == 1.0
    assert float(loss(make_data())["loss_entropy"].detach()) == 0.0
    with pytest.raises(ValueError, match="gradient_penalty"):
        AdversarialDiscriminatorLoss(make_disc(), gradient_penalty="wgan")


class _Sigmoid(nn.Module):
    """GAILLoss wants probabilities: the same network followed by a sigmoid."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, *inputs):
        return torch.sigmoid(self.net(*inputs))


def test_gail_loss_by_key_remapping_and_same_bce():
    disc = make_disc().eval()
    gail = GAILLoss(TensorDictModule(_Sigmoid(disc.module), in_keys=S_NEXT, out_keys=["d_logits"]))
    gail.set_keys(
        expert_action=("next", "observation"),
        collector_observation=("agent", "observation"),
        collector_action=("agent", "next_observation"),
    )
    data = make_data(8, 8)
    flat = data["expert"].select(*S_NEXT).clone()
    flat["agent", "observation"] = data["agent", "observation"]
    flat["agent", "next_observation"] = data["agent", "next", "observation"]
    ours = AdversarialDiscriminatorLoss(disc, gradient_penalty=None)(data)
    theirs = gail(flat)
    # GAILLoss averages (expert + agent) per pair, i.e. twice our mean over the concatenation.
    torch.testing.assert_close(theirs["loss"], 2 * ours["loss_discriminator"])
    gail_gp = GAILLoss(gail.discriminator_network, use_grad_penalty=True)
    remapped = ("expert_action", "collector_observation", "collector_action")
    gail_gp.set_keys(**{key: getattr(gail.tensor_keys, key) for key in remapped})
    assert torch.isfinite(gail_gp(flat)["loss"])


def test_training_separates_shifted_hopper_transitions(random_transitions):
    agent = random_transitions("Hopper-v5", 512, seed=0)
    expert = random_transitions("Hopper-v5", 512, seed=1)
    for key in S_NEXT:
        expert[key] = expert[key] + 0.5
    obs_dim = agent["observation"].shape[-1]
    norm = RunningObservationNorm(obs_dim)
    norm.update(agent["observation"])
    disc = Discriminator(obs_dim, normalizer=norm)
    loss = AdversarialDiscriminatorLoss(disc, generator=torch.Generator().manual_seed(0))
    optim = torch.optim.Adam(loss.parameters(), lr=1e-3)
    for _ in range(300):
        batch = TensorDict(expert=expert[torch.randint(512, (64,))], agent=agent[torch.randint(512, (64,))])
        optim.zero_grad()
        total(loss(batch)).backward()
        optim.step()
    with torch.no_grad():
        out = loss(TensorDict(expert=expert, agent=agent))
    assert out["expert_accuracy"] > 0.9 and out["agent_accuracy"] > 0.9
    reward = AdversarialRewardTransform(disc)
    r_expert = reward(expert.clone())["next", "imitation_reward"]
    r_agent = reward(agent.clone())["next", "imitation_reward"]
    assert r_expert.mean() > r_agent.mean() + 0.5
