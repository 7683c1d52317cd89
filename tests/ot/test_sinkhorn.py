"""Tests of the batched Sinkhorn solver against POT's ``ot.sinkhorn`` (the reference)."""
from __future__ import annotations

import doctest
import importlib

import gymnasium as gym
import numpy as np
import ot
import pytest
import torch

from torchrl_maad.ot import cost_matrix, ot_rewards, sinkhorn

# the package re-exports the function `sinkhorn`, which hides the submodule of that name
sinkhorn_module = importlib.import_module("torchrl_maad.ot.sinkhorn")

ATOL = 1e-6  # the required agreement with POT (float64, same reg and iterations)


def pot_plan(cost: torch.Tensor, reg: float, num_iters: int, a=None, b=None) -> torch.Tensor:
    """POT's plan after exactly ``num_iters`` iterations (stopThr=0 disables its early stop)."""
    c = cost.double().numpy()
    n, m = c.shape
    a = np.full(n, 1.0 / n) if a is None else a.double().numpy()
    b = np.full(m, 1.0 / m) if b is None else b.double().numpy()
    plan = ot.sinkhorn(
        a, b, c, reg, method="sinkhorn", numItermax=num_iters, stopThr=0.0, warn=False
    )
    return torch.from_numpy(plan)


def assert_close_to(actual: torch.Tensor, expected: torch.Tensor, atol: float = ATOL) -> None:
    """Absolute agreement ``atol``, and the same relative to the scale of ``expected``."""
    assert actual.shape == expected.shape
    assert torch.isfinite(actual).all()
    err = (actual.double() - expected.double()).abs().max().item()
    assert err <= atol, err
    assert err <= atol * expected.abs().max().item(), err


def rollout(seed: int, steps: int) -> torch.Tensor:
    """Hopper-v5 observations under random actions, consecutive episodes concatenated."""
    env = gym.make("Hopper-v5")
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    states = [obs]
    while len(states) < steps:
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        states.append(obs)
        if terminated or truncated:
            obs, _ = env.reset()
            states.append(obs)
    env.close()
    return torch.from_numpy(np.asarray(states[:steps], dtype=np.float64))


@pytest.fixture(scope="module")
def hopper() -> tuple[torch.Tensor, torch.Tensor]:
    """A 250-step agent trajectory (seed 0) and two 200-step "demos" (seeds 1 and 2)."""
    agent = rollout(0, 250)
    experts = torch.stack([rollout(1, 200), rollout(2, 200)])
    return agent, experts


@pytest.fixture()
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(0)


# ------------------------------------------------------------------------------ POT parity


@pytest.mark.parametrize("log_domain", [True, False, None])
@pytest.mark.parametrize("num_iters", [0, 1, 7, 100])
def test_plan_matches_pot_random(gen, log_domain, num_iters):
    cost = 2.0 * torch.rand(40, 30, generator=gen, dtype=torch.float64)
    plan = sinkhorn(cost, reg=0.01, num_iters=num_iters, log_domain=log_domain)
    assert plan.dtype == torch.float64
    assert_close_to(plan, pot_plan(cost, 0.01, num_iters))


@pytest.mark.parametrize("log_domain", [True, False])
def test_plan_matches_pot_non_uniform_marginals(gen, log_domain):
    cost = 2.0 * torch.rand(25, 35, generator=gen, dtype=torch.float64)
    a = torch.rand(25, generator=gen, dtype=torch.float64) + 0.1
    b = torch.rand(35, generator=gen, dtype=torch.float64) + 0.1
    a, b = a / a.sum(), b / b.sum()
    plan = sinkhorn(cost, 0.01, 100, a, b, log_domain=log_domain)
    assert_close_to(plan, pot_plan(cost, 0.01, 100, a, b))


def test_plan_and_rewards_match_pot_hopper(hopper):
    agent, experts = hopper
    for demo in experts:
        cost = cost_matrix(agent, demo)
        expected = pot_plan(cost, 0.01, 100)
        for log_domain in (True, False):
            assert_close_to(sinkhorn(cost, 0.01, 100, log_domain=log_domain), expected)
    rewards = ot_rewards(agent, experts, reg=0.01, num_iters=100)
    reference = ot_rewards(agent, experts, reg=0.01, num_iters=100, backend="pot")
    assert rewards.shape == reference.shape == (2, 250)
    assert (rewards <= 0).all()
    assert_close_to(rewards, reference)
    assert_close_to(ot_rewards(agent, experts, log_domain=True), reference)


@pytest.mark.parametrize(("metric", "reg"), [("euclidean", 0.5), ("sqeuclidean", 5.0)])
def test_rewards_match_pot_other_metrics(hopper, metric, reg):
    agent, experts = hopper
    kwargs = dict(reg=reg, num_iters=100, metric=metric, scale=2.0)
    rewards = ot_rewards(agent[:120], experts[:, :100], **kwargs)
    reference = ot_rewards(agent[:120], experts[:, :100], backend="pot", **kwargs)
    assert_close_to(rewards, reference)


def test_rewards_scale_and_definition(hopper):
    agent, experts = hopper[0][:60], hopper[1][:1, :50]
    rewards = ot_rewards(agent, experts, scale=3.0)
    cost = cost_matrix(agent, experts[0])
    expected = -3.0 * (sinkhorn(cost) * cost).sum(-1)
    torch.testing.assert_close(rewards[0], expected, rtol=1e-12, atol=1e-15)


# ------------------------------------------------------------------------------ marginals


def test_marginals(hopper):
    agent, experts = hopper
    cost = cost_matrix(agent, experts[0])
    n, m = cost.shape
    col_err = {}
    for num_iters in (10, 100, 1000):
        plan = sinkhorn(cost, 0.01, num_iters)
        # u is updated last: the row marginal holds exactly after any number of iterations
        uniform = torch.full((n,), 1.0 / n, dtype=plan.dtype)
        torch.testing.assert_close(plan.sum(-1), uniform, rtol=1e-10, atol=0)
        col_err[num_iters] = (plan.sum(-2) - 1.0 / m).abs().sum().item()
    # the column marginal is only approached, and converges
    assert col_err[100] < col_err[10] < 1.0
    assert col_err[1000] < 1e-8


def test_marginals_non_uniform(gen):
    cost = 2.0 * torch.rand(3, 20, 30, generator=gen, dtype=torch.float64)
    a = torch.rand(3, 20, generator=gen, dtype=torch.float64) + 0.5
    b = torch.rand(3, 30, generator=gen, dtype=torch.float64) + 0.5
    a, b = a / a.sum(-1, keepdim=True), b / b.sum(-1, keepdim=True)
    for log_domain in (True, False):
        plan = sinkhorn(cost, 0.05, 1000, a, b, log_domain=log_domain)
        torch.testing.assert_close(plan.sum(-1), a, rtol=1e-10, atol=0)
        torch.testing.assert_close(plan.sum(-2), b, rtol=1e-6, atol=0)


# ------------------------------------------------------------------------------ numerics


def near_opposite_points(
    gen: torch.Generator, dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cosine costs up to 2: experts cluster around e1; half the agent rows sit around -e1
    (whole cost rows ~2), the other half are exact negatives of expert points."""
    experts = torch.zeros(30, 8, dtype=torch.float64)
    experts[:, 0] = 1.0
    experts += 1e-4 * torch.randn(30, 8, generator=gen, dtype=torch.float64)
    jitter = 1e-6 * torch.randn(15, 8, generator=gen, dtype=torch.float64)
    agent = torch.cat([-experts[:15] + jitter, -experts[15:25]])
    return agent.to(dtype), experts.to(dtype)


@pytest.mark.parametrize("input_dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("log_domain", [True, False, None])
def test_no_nan_with_costs_near_two(gen, input_dtype, log_domain):
    agent, experts = near_opposite_points(gen, input_dtype)
    mixed = torch.cat([agent, experts[:10] + 0.3])  # plus rows with ordinary costs
    for x in (agent, mixed):
        cost = cost_matrix(x, experts)
        assert cost.dtype == input_dtype
        assert cost.max() > 1.999 and cost.min() >= 0
        plan = sinkhorn(cost, 0.01, 100, log_domain=log_domain)
        assert torch.isfinite(plan).all()
        uniform = torch.full((len(x),), 1.0 / len(x), dtype=plan.dtype)
        torch.testing.assert_close(plan.sum(-1), uniform)
        rewards = ot_rewards(x, experts.unsqueeze(0), log_domain=log_domain)
        assert rewards.dtype == input_dtype
        assert torch.isfinite(rewards).all() and (rewards <= 0).all()
        if input_dtype == torch.float64:
            assert_close_to(plan, pot_plan(cost, 0.01, 100))


def test_no_nan_float32_computation(gen):
    agent, experts = near_opposite_points(gen, torch.float32)
    mixed = torch.cat([agent, experts[:10] + 0.3])
    cost = cost_matrix(mixed, experts)
    plan = sinkhorn(cost, 0.01, 100, dtype=torch.float32)  # log domain in float32
    assert plan.dtype == torch.float32 and torch.isfinite(plan).all()
    auto = sinkhorn(cost, 0.01, 100, log_domain=None, dtype=torch.float32)  # auto -> log domain
    assert torch.isfinite(auto).all()
    reference = sinkhorn(cost, 0.01, 100)
    # float32 rounding of -C / reg ~ -200 is ~1e-5 relative: that is the expected agreement
    assert (plan.double() - reference).abs().max() < 1e-4 * reference.max()


def test_tiny_reg_auto_uses_log_domain_and_fallback(gen, monkeypatch):
    agent, experts = near_opposite_points(gen, torch.float64)
    cost = cost_matrix(torch.cat([agent, experts[:10] + 0.3]), experts)
    reference = sinkhorn(cost, 1e-3, 100, log_domain=True)  # range / reg ~ 2000
    assert torch.isfinite(reference).all()
    torch.testing.assert_close(sinkhorn(cost, 1e-3, 100, log_domain=None), reference)
    # even if the range test let the standard domain through, non-finite scalings are caught
    monkeypatch.setattr(sinkhorn_module, "_MAX_STANDARD_RANGE", float("inf"))
    torch.testing.assert_close(sinkhorn(cost, 1e-3, 100, log_domain=None), reference)


# ------------------------------------------------------------------------------ batching


@pytest.mark.parametrize("log_domain", [True, False])
def test_batched_equals_per_pair(gen, log_domain):
    cost = 2.0 * torch.rand(2, 3, 15, 12, generator=gen, dtype=torch.float64)
    a = torch.softmax(torch.randn(3, 15, generator=gen, dtype=torch.float64), -1)  # broadcast
    plans = sinkhorn(cost, 0.05, 50, a=a, log_domain=log_domain)
    assert plans.shape == cost.shape
    for i in range(2):
        for j in range(3):
            single = sinkhorn(cost[i, j], 0.05, 50, a=a[j], log_domain=log_domain)
            torch.testing.assert_close(plans[i, j], single, rtol=1e-10, atol=1e-15)


def test_rewards_batched_episodes_equal_single(hopper):
    agent, experts = hopper
    episodes = torch.stack([agent[:100], agent[100:200], agent[150:]])
    rewards = ot_rewards(episodes, experts)
    assert rewards.shape == (3, 2, 100)
    for k in range(3):
        single = ot_rewards(episodes[k], experts)
        torch.testing.assert_close(rewards[k], single, rtol=1e-10, atol=1e-15)
        for e in range(2):
            cost = cost_matrix(episodes[k], experts[e])
            expected = -(sinkhorn(cost) * cost).sum(-1)
            torch.testing.assert_close(rewards[k, e], expected, rtol=1e-10, atol=1e-15)


def test_rewards_padding_lengths(hopper):
    agent, experts = hopper
    episodes = torch.stack([agent[:80], agent[80:160]])
    agent_lengths, expert_lengths = [80, 55], [200, 140]
    episodes[1, 55:] = 0.0  # padding content must not matter
    experts = experts.clone()
    experts[1, 140:] = 123.0
    kwargs = dict(agent_lengths=agent_lengths, expert_lengths=expert_lengths)
    rewards = ot_rewards(episodes, experts, **kwargs)
    reference = ot_rewards(episodes, experts, backend="pot", **kwargs)
    assert_close_to(rewards, reference)
    assert (rewards[1, :, 55:] == 0).all()
    for k, na in enumerate(agent_lengths):
        for e, nb in enumerate(expert_lengths):
            single = ot_rewards(episodes[k, :na], experts[e : e + 1, :nb])[0]
            torch.testing.assert_close(rewards[k, e, :na], single, rtol=1e-9, atol=1e-15)
    for log_domain in (True, False):
        assert_close_to(ot_rewards(episodes, experts, log_domain=log_domain, **kwargs), reference)


def test_output_dtypes_and_device(gen):
    agent = torch.randn(20, 5, generator=gen)
    experts = torch.randn(3, 10, 5, generator=gen)
    rewards = ot_rewards(agent, experts)
    assert rewards.dtype == torch.float32 and rewards.shape == (3, 20)
    assert sinkhorn(cost_matrix(agent, experts[0])).dtype == torch.float64
    assert ot_rewards(agent, experts, backend="pot").dtype == torch.float32
    # inputs that require grad are fine (the solve runs under no_grad)
    graded = ot_rewards(agent.requires_grad_(), experts)
    assert not graded.requires_grad
    torch.testing.assert_close(graded, rewards)
    cost = cost_matrix(agent, experts[0])
    assert cost.requires_grad and not sinkhorn(cost, log_domain=False).requires_grad
    if torch.cuda.is_available():
        cuda = ot_rewards(agent.cuda(), experts.cuda())
        assert cuda.device.type == "cuda"
        torch.testing.assert_close(cuda.cpu(), rewards)


# ------------------------------------------------------------------------------ cost matrix


def test_cost_matrix_against_direct(gen):
    x = torch.randn(2, 1, 7, 4, generator=gen, dtype=torch.float64)
    y = torch.randn(3, 9, 4, generator=gen, dtype=torch.float64)
    xb, yb = torch.broadcast_tensors(x.unsqueeze(-2), y.unsqueeze(-3))  # [2, 3, 7, 9, 4]
    cos = 1.0 - torch.nn.functional.cosine_similarity(xb, yb, dim=-1)
    dist = torch.cdist(
        x.expand(2, 3, 7, 4), y.expand(2, 3, 9, 4), compute_mode="donot_use_mm_for_euclid_dist"
    )
    torch.testing.assert_close(cost_matrix(x, y), cos, rtol=0, atol=1e-12)
    torch.testing.assert_close(cost_matrix(x, y, metric="euclidean"), dist, rtol=0, atol=1e-10)
    torch.testing.assert_close(cost_matrix(x, y, "sqeuclidean"), dist.square(), rtol=0, atol=1e-10)
    pot_cost = ot.dist(x[0, 0].numpy(), y[1].numpy(), metric="cosine")
    np.testing.assert_allclose(cost_matrix(x[0, 0], y[1]).numpy(), pot_cost, atol=1e-12)


def test_cost_matrix_properties():
    x = torch.tensor([[1.0, 0.0], [0.0, 2.0], [0.0, 0.0]])
    cost = cost_matrix(x, -x)
    # the zero vector has cost 1 to everything
    expected = torch.tensor([[2.0, 1.0, 1.0], [1.0, 2.0, 1.0], [1.0, 1.0, 1.0]])
    torch.testing.assert_close(cost, expected)
    assert cost_matrix(x, x, metric="euclidean").diagonal().abs().max() < 1e-6
    ints = cost_matrix(torch.tensor([[1, 2]]), torch.tensor([[2, 4], [-1, -2]]))
    assert ints.dtype == torch.get_default_dtype()
    torch.testing.assert_close(ints, torch.tensor([[0.0, 2.0]]))


# ------------------------------------------------------------------------------ errors


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(cost=torch.ones(5)), "cost must be"),
        (dict(cost=torch.ones(0, 3)), "at least one row"),
        (dict(reg=0.0), "reg must be"),
        (dict(reg=-0.1), "reg must be"),
        (dict(reg=float("nan")), "reg must be"),
        (dict(num_iters=-1), "num_iters"),
        (dict(num_iters=2.5), "num_iters"),
        (dict(a=torch.ones(3) / 3), r"a must have shape \[..., 4\]"),
        (dict(cost=torch.rand(5, 4, 3), b=torch.ones(2, 3) / 3), r"leading dimensions of b"),
        (dict(a=torch.tensor([0.5, 0.75, -0.25, 0.0])), "non-negative"),
        (dict(cost=torch.full((4, 3), float("nan"))), "finite"),
        (dict(log_domain="yes"), "log_domain"),
        (dict(dtype=torch.int64), "dtype"),
    ],
)
def test_sinkhorn_errors(kwargs, match):
    args = dict(cost=torch.rand(4, 3))
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        sinkhorn(**args)


def test_cost_matrix_errors():
    with pytest.raises(ValueError, match="unknown metric"):
        cost_matrix(torch.ones(2, 3), torch.ones(4, 3), metric="manhattan")
    with pytest.raises(ValueError, match="point dimension"):
        cost_matrix(torch.ones(2, 3), torch.ones(4, 2))
    with pytest.raises(ValueError, match=r"\[..., n, d\]"):
        cost_matrix(torch.ones(3), torch.ones(4, 3))
    with pytest.raises(ValueError, match="do not broadcast"):
        cost_matrix(torch.ones(2, 5, 3), torch.ones(3, 4, 3))


@pytest.mark.parametrize(
    ("agent", "experts", "kwargs", "match"),
    [
        ((5, 3), (2, 4, 3), dict(backend="jax"), "unknown backend"),
        ((5, 3), (2, 4, 3), dict(metric="l1"), "unknown metric"),
        ((5,), (2, 4, 3), {}, "agent must be"),
        ((1, 1, 5, 3), (2, 4, 3), {}, "agent must be"),
        ((5, 3), (4, 3), {}, "experts must be"),
        ((5, 3), (2, 4, 2), {}, "same state dimension"),
        ((5, 3), (2, 4, 3), dict(expert_lengths=[4]), "expert_lengths must hold 2"),
        ((5, 3), (2, 4, 3), dict(expert_lengths=[4, 5]), r"must lie in \[1, 4\]"),
        ((2, 5, 3), (2, 4, 3), dict(agent_lengths=[0, 5]), r"must lie in \[1, 5\]"),
        ((5, 3), (2, 4, 3), dict(reg=0.0), "reg must be"),
        ((5, 3), (2, 4, 3), dict(reg=0.0, backend="pot"), "reg must be"),
    ],
)
def test_ot_rewards_errors(agent, experts, kwargs, match):
    with pytest.raises(ValueError, match=match):
        ot_rewards(torch.rand(agent), torch.rand(experts), **kwargs)


def test_docstring_examples():
    result = doctest.testmod(sinkhorn_module, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0


def test_padded_agent_episodes_match_pot_on_the_truncated_episodes():
    import ot as pot

    g = torch.Generator().manual_seed(3)
    agent = torch.randn(3, 40, 5, generator=g, dtype=torch.float64)
    experts = torch.randn(2, 30, 5, generator=g, dtype=torch.float64)
    lengths = [40, 17, 25]
    from torchrl_maad.ot import cost_matrix, ot_rewards

    got = ot_rewards(agent, experts, agent_lengths=lengths)
    for k, n in enumerate(lengths):
        for e in range(2):
            cost = cost_matrix(agent[k, :n], experts[e]).numpy()
            plan = pot.sinkhorn(np.full(n, 1 / n), np.full(30, 1 / 30), cost, 0.01, numItermax=100, stopThr=0)
            expected = -(plan * cost).sum(-1)
            np.testing.assert_allclose(got[k, e, :n].numpy(), expected, atol=1e-9)
            assert torch.all(got[k, e, n:] == 0)
