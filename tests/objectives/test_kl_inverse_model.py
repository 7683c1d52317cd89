import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import distributions as D
from torchrl.modules import IndependentNormal, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss

from torchrl_maad.modules import InverseDynamicsModel, RunningObservationNorm
from torchrl_maad.objectives import KLToInverseModelLoss

OBS, ACT, B = 5, 3, 64


def make_actor(distribution_class=IndependentNormal, obs_key="observation", init_std=0.5):
    net = torch.nn.Sequential(
        torch.nn.Linear(OBS, 16),
        torch.nn.Tanh(),
        torch.nn.Linear(16, ACT),
        AddStateIndependentNormalScale(ACT, init_value=math.log(init_std)),
    )
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=[obs_key], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=distribution_class,
        return_log_prob=True,
    )


def make_idm(**kwargs):
    idm = InverseDynamicsModel(OBS, ACT, init_std=0.3, **kwargs)
    with torch.no_grad():  # give the IDM a non-trivial, state-dependent posterior
        for p in idm.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    return idm


def expert_batch(n=B):
    return TensorDict(
        {"observation": torch.randn(n, OBS), "next": {"observation": torch.randn(n, OBS)}}, [n]
    )


def actor_dist(actor, td):
    out = actor.module[0](td.select("observation").clone())
    return D.Independent(D.Normal(out["loc"], out["scale"]), 1)


def idm_dist(idm, td):
    params = idm.module[0](td.select("observation", ("next", "observation")).clone())
    if idm.num_components == 1:
        return D.Independent(D.Normal(params["idm_loc"], params["idm_scale"]), 1)
    return params


class TestClosedForm:
    @pytest.mark.parametrize("direction", ["forward", "reverse"])
    def test_equals_torch_kl_divergence(self, direction):
        actor, idm, td = make_actor(), make_idm(), expert_batch()
        loss = KLToInverseModelLoss(actor, idm, direction=direction, reduction="none")
        got = loss(td)["loss_kl_idm"]
        p, pi = idm_dist(idm, td), actor_dist(actor, td)
        expected = D.kl_divergence(p, pi) if direction == "forward" else D.kl_divergence(pi, p)
        torch.testing.assert_close(got, expected.detach(), rtol=1e-5, atol=1e-6)

    def test_equals_gaussian_formula(self):
        actor, idm, td = make_actor(), make_idm(), expert_batch()
        got = KLToInverseModelLoss(actor, idm, reduction="none")(td)["loss_kl_idm"]
        p, pi = idm_dist(idm, td).base_dist, actor_dist(actor, td).base_dist
        manual = (
            torch.log(pi.scale / p.scale) + (p.scale**2 + (p.loc - pi.loc) ** 2) / (2 * pi.scale**2) - 0.5
        ).sum(-1)
        torch.testing.assert_close(got, manual.detach(), rtol=1e-5, atol=1e-6)

    @pytest.mark.parametrize("direction", ["forward", "reverse"])
    def test_monte_carlo_converges_to_closed_form(self, direction):
        actor, idm, td = make_actor(), make_idm(), expert_batch(8)
        exact = KLToInverseModelLoss(actor, idm, direction=direction)(td)["kl_idm"]
        mc = KLToInverseModelLoss(actor, idm, direction=direction, estimator="mc", num_samples=200_000)
        torch.testing.assert_close(mc(td)["kl_idm"], exact, rtol=0.02, atol=0.01)

    def test_monte_carlo_is_unbiased_with_one_sample(self):
        actor, idm, td = make_actor(), make_idm(), expert_batch(4000)
        exact = KLToInverseModelLoss(actor, idm)(td)["kl_idm"]
        one = KLToInverseModelLoss(actor, idm, estimator="mc", num_samples=1)(td)["kl_idm"]
        per_sample_std = 3.0  # generous bound on the estimator's spread here
        assert abs(one - exact) < 4 * per_sample_std / math.sqrt(4000)


class TestMixture:
    def test_mixture_matches_brute_force(self):
        actor, td = make_actor(), expert_batch(6)
        idm = make_idm(num_components=3)
        got = KLToInverseModelLoss(actor, idm, estimator="mc", num_samples=100_000, reduction="none")(td)
        # Independent computation: sample components by hand, log-density by logsumexp.
        params = idm_dist(idm, td)
        logits, loc, scale = params["idm_logits"], params["idm_loc"], params["idm_scale"]
        n = 100_000
        comp = torch.distributions.Categorical(logits=logits).sample((n,))  # [n, B]
        idx = comp[..., None, None].expand(n, 6, 1, ACT)
        mu = loc.expand(n, *loc.shape).gather(-2, idx).squeeze(-2)
        sd = scale.expand(n, *scale.shape).gather(-2, idx).squeeze(-2)
        a = mu + sd * torch.randn_like(mu)
        comp_logp = D.Normal(loc, scale).log_prob(a.unsqueeze(-2)).sum(-1)  # [n, B, K]
        log_p = torch.logsumexp(comp_logp + torch.log_softmax(logits, -1), -1)
        log_pi = actor_dist(actor, td).log_prob(a)
        brute = (log_p - log_pi).mean(0).detach()
        torch.testing.assert_close(got["loss_kl_idm"], brute, rtol=0.03, atol=0.03)

    def test_analytic_is_refused_for_mixtures(self):
        loss = KLToInverseModelLoss(make_actor(), make_idm(num_components=2), estimator="analytic")
        with pytest.raises(ValueError, match="estimator='mc'"):
            loss(expert_batch())

    def test_auto_uses_monte_carlo_for_mixtures(self):
        loss = KLToInverseModelLoss(make_actor(), make_idm(num_components=2))
        out = loss(expert_batch())
        assert torch.isfinite(out["loss_kl_idm"])


class TestGradients:
    @pytest.mark.parametrize(
        "kwargs",
        [
            {},
            {"estimator": "mc", "num_samples": 4},
            {"direction": "reverse"},
            {"direction": "reverse", "estimator": "mc"},
            {"weight": "policy_variance"},
            {"num_components": 2},
        ],
    )
    def test_gradients_reach_policy_mean_and_scale_only(self, kwargs):
        kwargs = dict(kwargs)
        idm = make_idm(num_components=kwargs.pop("num_components", 1))
        actor = make_actor()
        loss = KLToInverseModelLoss(actor, idm, **kwargs)
        loss(expert_batch())["loss_kl_idm"].backward()
        assert all(p.grad is None for p in idm.parameters())
        mean_net, log_std = actor.module[0].module[:3], actor.module[0].module[3]
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in mean_net.parameters())
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in log_std.parameters())

    def test_parameters_are_the_actors(self):
        actor, idm = make_actor(), make_idm()
        loss = KLToInverseModelLoss(actor, idm)
        assert {id(p) for p in loss.parameters()} == {id(p) for p in actor.parameters()}

    def test_shared_normalizer_gets_no_update_and_no_grad(self):
        norm = RunningObservationNorm(OBS)
        norm.update(torch.randn(100, OBS) * 3)
        before = norm.state_dict()
        idm = InverseDynamicsModel(OBS, ACT, normalizer=norm)
        KLToInverseModelLoss(make_actor(), idm)(expert_batch())["loss_kl_idm"].backward()
        for k, v in norm.state_dict().items():
            torch.testing.assert_close(v, before[k])


class TestWeightAndCoef:
    def test_policy_variance_weight_is_detached_mean_two_sigma_squared(self):
        actor, idm, td = make_actor(init_std=0.2), make_idm(), expert_batch()
        plain = KLToInverseModelLoss(actor, idm, coef=10.0)(td)
        weighted_loss = KLToInverseModelLoss(actor, idm, coef=10.0, weight="policy_variance")
        out = weighted_loss(td)
        torch.testing.assert_close(out["kl_idm_weight"], torch.tensor(2 * 0.2**2), rtol=1e-5, atol=0)
        torch.testing.assert_close(out["loss_kl_idm"], 10.0 * 2 * 0.04 * plain["kl_idm"], rtol=1e-5, atol=1e-6)
        assert not out["kl_idm_weight"].requires_grad
        # Gradient equals coef * w * dKL with w held constant.
        out["loss_kl_idm"].backward()
        log_std = actor.module[0].module[3].state_independent_scale
        got = log_std.grad.clone()
        log_std.grad = None
        (10.0 * 2 * 0.04 * KLToInverseModelLoss(actor, idm)(td)["loss_kl_idm"]).backward()
        torch.testing.assert_close(got, log_std.grad, rtol=1e-4, atol=1e-6)

    def test_coef_scales_loss_not_diagnostic(self):
        actor, idm, td = make_actor(), make_idm(), expert_batch()
        one = KLToInverseModelLoss(actor, idm, coef=1.0)(td)
        ten = KLToInverseModelLoss(actor, idm, coef=10.0)(td)
        torch.testing.assert_close(ten["loss_kl_idm"], 10 * one["loss_kl_idm"])
        torch.testing.assert_close(ten["kl_idm"], one["kl_idm"])


class TestKeysAndComposition:
    def test_unknown_key_raises(self):
        loss = KLToInverseModelLoss(make_actor(), make_idm())
        with pytest.raises(ValueError):
            loss.set_keys(not_a_key="x")

    def test_set_keys_reads_renamed_expert_entries(self):
        actor, idm, td = make_actor(), make_idm(), expert_batch()
        reference = KLToInverseModelLoss(actor, idm)(td)["loss_kl_idm"]
        renamed = TensorDict(
            {"expert": {"s": td["observation"], "s_next": td["next", "observation"]}}, [B]
        )
        loss = KLToInverseModelLoss(actor, idm)
        loss.set_keys(observation=("expert", "s"), next_observation=("expert", "s_next"))
        torch.testing.assert_close(loss(renamed)["loss_kl_idm"], reference)
        assert loss.in_keys == [("expert", "s"), ("expert", "s_next")]

    def test_expert_actions_in_the_batch_are_never_read(self):
        actor, idm, td = make_actor(), make_idm(), expert_batch()
        clean = KLToInverseModelLoss(actor, idm)(td)["loss_kl_idm"]
        td["action"] = torch.full((B, ACT), float("nan"))
        td["idm_action"] = torch.full((B, ACT), float("nan"))
        torch.testing.assert_close(KLToInverseModelLoss(actor, idm)(td)["loss_kl_idm"], clean)

    def test_composes_with_clip_ppo_loss(self):
        actor, idm = make_actor(), make_idm()
        critic = ValueOperator(torch.nn.Linear(OBS, 1), in_keys=["observation"])
        ppo = ClipPPOLoss(actor, critic, entropy_coeff=0.0, critic_coeff=0.5)
        kl = KLToInverseModelLoss(actor, idm, coef=10.0)
        with torch.no_grad():
            rollout = actor(TensorDict({"observation": torch.randn(B, OBS)}, [B]))
        rollout["advantage"] = torch.randn(B, 1)
        rollout["value_target"] = torch.randn(B, 1)
        total = sum(v for k, v in {**ppo(rollout), **kl(expert_batch())}.items() if k.startswith("loss_"))
        total.backward()
        assert all(p.grad is None for p in idm.parameters())
        assert actor.module[0].module[3].state_independent_scale.grad is not None

    def test_reductions(self):
        actor, idm, td = make_actor(), make_idm(), expert_batch()
        none = KLToInverseModelLoss(actor, idm, reduction="none")(td)["loss_kl_idm"]
        assert none.shape == (B,)
        torch.testing.assert_close(KLToInverseModelLoss(actor, idm, reduction="sum")(td)["loss_kl_idm"], none.sum())
        torch.testing.assert_close(KLToInverseModelLoss(actor, idm)(td)["loss_kl_idm"], none.mean())

    @pytest.mark.parametrize("bad", [{"direction": "sideways"}, {"estimator": "exact"}, {"weight": "x"}, {"num_samples": 0}])
    def test_bad_arguments(self, bad):
        with pytest.raises(ValueError):
            KLToInverseModelLoss(make_actor(), make_idm(), **bad)


class TestTanhPolicy:
    def test_tanh_normal_uses_clamped_monte_carlo(self):
        actor, idm, td = make_actor(distribution_class=TanhNormal), make_idm(), expert_batch()
        loss = KLToInverseModelLoss(actor, idm, num_samples=8)
        out = loss(td)
        assert torch.isfinite(out["loss_kl_idm"])
        out["loss_kl_idm"].backward()
        assert actor.module[0].module[3].state_independent_scale.grad is not None
        with pytest.raises(ValueError, match="estimator='mc'"):
            KLToInverseModelLoss(actor, idm, estimator="analytic")(td)


class TestAnnotatedTeacher:
    # With a one-component IDM the annotated batch takes the closed-form tensor path; the plain
    # batch goes through torch.distributions, so these compare the two routes.
    @pytest.mark.parametrize(
        "kwargs, loss_kwargs",
        [
            ({}, {}),
            ({}, {"direction": "reverse"}),
            ({}, {"weight": "policy_variance", "coef": 3.0}),
            ({}, {"reduction": "sum"}),
            ({"num_components": 2}, {}),
        ],
    )
    def test_annotated_teacher_gives_the_same_loss_and_gradients(self, kwargs, loss_kwargs):
        actor, idm, td = make_actor(), make_idm(**kwargs), expert_batch()
        loss = KLToInverseModelLoss(actor, idm, **loss_kwargs)
        annotated = loss.annotate_teacher(td)
        assert all(k in annotated.keys() for k in idm.dist_params_keys)
        assert set(td.keys()) < set(annotated.keys())  # the input is not modified
        torch.manual_seed(1)
        plain = loss(td)["loss_kl_idm"]
        plain.backward()
        grads = [p.grad.clone() for p in actor.parameters()]
        actor.zero_grad()
        torch.manual_seed(1)
        cached = loss(annotated[:])["loss_kl_idm"]
        cached.backward()
        torch.testing.assert_close(cached, plain)
        for g, p in zip(grads, actor.parameters()):
            torch.testing.assert_close(p.grad, g)
        assert all(p.grad is None for p in idm.parameters())

    def test_policy_params_from_a_shared_actor_pass(self):
        actor, td = make_actor(), expert_batch()
        loss = KLToInverseModelLoss(actor, make_idm())
        assert loss.tensor_policy is actor.module[0]
        obs, loc_t, scale_t = loss.tensor_inputs(loss.annotate_teacher(td))
        own = loss.forward_tensors(obs, loc_t, scale_t)
        grads = torch.autograd.grad(own["loss_kl_idm"], list(actor.parameters()))
        extra = torch.randn(5, obs.shape[-1])  # e.g. the PPO minibatch, first in the joint batch
        module = actor.module[0]
        loc, scale = module.module(torch.cat([extra, obs]))
        shared = loss.forward_tensors(obs, loc_t, scale_t, policy_params=(loc[5:], scale[5:]))
        for key in own:
            torch.testing.assert_close(shared[key], own[key], msg=key)
        for g, r in zip(torch.autograd.grad(shared["loss_kl_idm"], list(actor.parameters())), grads):
            torch.testing.assert_close(g, r)

    def test_tensor_path_is_taken_only_where_it_applies(self):
        actor, td = make_actor(), expert_batch()
        one = KLToInverseModelLoss(actor, make_idm())
        assert one.tensor_inputs(td) is None  # not annotated
        assert len(one.tensor_inputs(one.annotate_teacher(td))) == 3
        mc = KLToInverseModelLoss(actor, make_idm(), estimator="mc")
        assert mc.tensor_inputs(mc.annotate_teacher(td)) is None
        mixture = KLToInverseModelLoss(actor, make_idm(num_components=2))
        assert mixture.tensor_inputs(mixture.annotate_teacher(td)) is None

    def test_annotation_skips_the_inverse_model(self, monkeypatch):
        actor, idm, td = make_actor(), make_idm(), expert_batch()
        loss = KLToInverseModelLoss(actor, idm)
        annotated = loss.annotate_teacher(td)
        monkeypatch.setattr(idm.module[0], "forward", lambda *a, **k: (_ for _ in ()).throw(AssertionError("ran")))
        assert torch.isfinite(loss(annotated[:16])["loss_kl_idm"])


@pytest.mark.parametrize("kwargs", [{}, {"estimator": "mc", "num_samples": 3}, {"weight": "policy_variance"}])
def test_tensor_fast_path_equals_the_tensordict_path(kwargs):
    actor, idm, td = make_actor(), make_idm(), expert_batch()
    fast = KLToInverseModelLoss(actor, idm, **kwargs)
    slow = KLToInverseModelLoss(actor, idm, **kwargs)
    slow._fast_policy = None
    assert fast._fast_policy is not None
    results = []
    for loss in (fast, slow):
        actor.zero_grad()
        torch.manual_seed(5)
        out = loss(td)
        out["loss_kl_idm"].backward()
        results.append((out["loss_kl_idm"].detach(), [p.grad.clone() for p in actor.parameters()]))
    torch.testing.assert_close(results[0][0], results[1][0])
    for a, b in zip(results[0][1], results[1][1]):
        torch.testing.assert_close(a, b)
