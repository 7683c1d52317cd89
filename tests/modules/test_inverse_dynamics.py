import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type
from torch import distributions as D
from torchrl.modules import IndependentNormal

from torchrl_maad.modules import GaussianMixture, InverseDynamicsModel, RunningObservationNorm
from torchrl_maad.objectives import InverseDynamicsLoss
from torchrl_maad.trainers import InverseDynamicsTrainer, r2_score


def batch(s, a, s_next):
    return TensorDict({"observation": s, "action": a, "next": {"observation": s_next}}, [len(s)])


def linear_system(n, obs_dim=6, act_dim=3, noise=0.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(obs_dim, obs_dim, generator=g) * 0.3
    Bm = torch.randn(act_dim, obs_dim, generator=g)
    s = torch.randn(n, obs_dim, generator=g) * 2 + 1
    a = torch.rand(n, act_dim, generator=g) * 2 - 1
    s_next = s @ A + a @ Bm + noise * torch.randn(n, obs_dim, generator=g)
    return batch(s, a, s_next)


class TestModule:
    def test_single_component_is_independent_normal(self):
        idm = InverseDynamicsModel(6, 3)
        td = linear_system(10)
        dist = idm.get_dist(td)
        assert isinstance(dist, IndependentNormal)
        assert dist.batch_shape == (10,) and dist.event_shape == (3,)
        assert "idm_logits" not in idm(td.clone()).keys()

    def test_mixture_outputs_and_log_prob(self):
        idm = InverseDynamicsModel(6, 3, num_components=4)
        td = idm(linear_system(10))
        assert td["idm_logits"].shape == (10, 4)
        assert td["idm_loc"].shape == td["idm_scale"].shape == (10, 4, 3)
        dist = idm.get_dist(td)
        assert isinstance(dist, GaussianMixture)
        a = torch.randn(10, 3)
        comp = D.Normal(td["idm_loc"], td["idm_scale"]).log_prob(a.unsqueeze(-2)).sum(-1)
        manual = torch.logsumexp(comp + torch.log_softmax(td["idm_logits"], -1), -1)
        torch.testing.assert_close(dist.log_prob(a), manual)

    def test_deterministic_mode_gives_best_component_mean(self):
        idm = InverseDynamicsModel(6, 3, num_components=3)
        td = linear_system(5)
        with set_interaction_type(InteractionType.DETERMINISTIC):
            out = idm(td.clone())
        best = out["idm_logits"].argmax(-1)
        torch.testing.assert_close(out["idm_action"], out["idm_loc"][torch.arange(5), best])
        assert "action" in out.keys() and torch.equal(out["action"], td["action"])

    def test_std_modes(self):
        fixed = InverseDynamicsModel(6, 3, std_mode="fixed", init_std=0.01)
        assert not any("log_std" in n for n, _ in fixed.named_parameters())
        torch.testing.assert_close(fixed.get_dist(linear_system(4)).stddev, torch.full((4, 3), 0.01))
        free = InverseDynamicsModel(6, 3, init_std=0.5)
        assert any(n.endswith("log_std") for n, _ in free.named_parameters())
        std = free.get_dist(linear_system(4)).stddev
        torch.testing.assert_close(std, torch.full((4, 3), 0.5))
        dependent = InverseDynamicsModel(6, 3, std_mode="state_dependent")
        with torch.no_grad():
            dependent.network.log_std_head.weight.normal_()
        std = dependent.get_dist(linear_system(4)).stddev
        assert not torch.allclose(std[0], std[1])

    def test_normalizer_is_applied_and_clamped(self):
        norm = RunningObservationNorm(6, clip=5.0)
        norm.update(torch.randn(1000, 6) * 10 + 3)
        idm = InverseDynamicsModel(6, 3, normalizer=norm)
        td = linear_system(8)
        huge = td.clone()
        huge["observation"] = td["observation"] * 1e6
        clipped = td.clone()
        clipped["observation"] = norm.loc.float() + 5 * norm.scale.float() * torch.sign(huge["observation"] - norm.loc.float())
        torch.testing.assert_close(idm.get_dist(huge).mean, idm.get_dist(clipped).mean)
        assert idm.normalizer is norm

    def test_custom_keys(self):
        idm = InverseDynamicsModel(6, 3, in_keys=("s", "s_next"), out_key="a_hat")
        td = TensorDict({"s": torch.randn(4, 6), "s_next": torch.randn(4, 6)}, [4])
        assert idm(td)["a_hat"].shape == (4, 3)

    @pytest.mark.parametrize(
        "kwargs", [{"std_mode": "learned"}, {"num_components": 0}, {"init_std": 0.0}, {"in_keys": ("a",)}]
    )
    def test_bad_arguments(self, kwargs):
        with pytest.raises(ValueError):
            InverseDynamicsModel(6, 3, **kwargs)

    def test_wrong_state_size_is_a_clear_error(self):
        idm = InverseDynamicsModel(6, 3)
        td = TensorDict({"observation": torch.randn(4, 5), "next": {"observation": torch.randn(4, 5)}}, [4])
        with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
            idm.get_dist(td)


class TestLoss:
    def test_nll_matches_torch_distributions(self):
        idm = InverseDynamicsModel(6, 3, init_std=0.7)
        td = linear_system(32)
        out = InverseDynamicsLoss(idm)(td)
        params = idm.module[0](td.clone())
        ref = -D.Independent(D.Normal(params["idm_loc"], params["idm_scale"]), 1).log_prob(td["action"])
        torch.testing.assert_close(out["loss_inverse_dynamics"], ref.mean().detach())
        torch.testing.assert_close(out["idm_mse"], (params["idm_loc"] - td["action"]).pow(2).mean())

    def test_mse_loss_type(self):
        idm = InverseDynamicsModel(6, 3, std_mode="fixed", init_std=0.01)
        out = InverseDynamicsLoss(idm, loss_type="mse")(linear_system(16))
        torch.testing.assert_close(out["loss_inverse_dynamics"], out["idm_mse"])

    def test_action_key(self):
        idm = InverseDynamicsModel(6, 3)
        td = linear_system(16)
        td["expert_action"] = td.pop("action")
        loss = InverseDynamicsLoss(idm)
        loss.set_keys(action="expert_action")
        assert torch.isfinite(loss(td)["loss_inverse_dynamics"])
        with pytest.raises(ValueError):
            loss.set_keys(observation="x")


class TestLearning:
    def test_recovers_a_known_linear_inverse_map(self):
        data = linear_system(6000, noise=0.01)
        norm = RunningObservationNorm(6)
        norm.update(data["observation"])
        idm = InverseDynamicsModel(6, 3, normalizer=norm, num_cells=(64,))
        trainer = InverseDynamicsTrainer(
            InverseDynamicsLoss(idm), lr=3e-3, batch_size=128, patience=10**9, max_steps=1500,
            generator=torch.Generator().manual_seed(0),
        )
        trainer.extend(data[:5000])
        stats = trainer.train(heldout=data[5000:])
        assert stats.heldout_r2 > 0.97, stats
        # The learned state-independent std shrank from its initial 1.0 towards the residual.
        assert idm.get_dist(data[:4]).stddev.max() < 0.3

    def test_mixture_captures_a_two_valued_inverse(self):
        # s' = s + a^2: p(a | s, s') has two modes at ±sqrt(s' - s); one Gaussian cannot fit both.
        n = 4000
        s = torch.randn(n, 1)
        a = (torch.rand(n, 1) * 0.5 + 0.5) * torch.randint(0, 2, (n, 1)).mul(2).sub(1)
        data = batch(s, a, s + a**2)

        def fit(k):
            torch.manual_seed(0)
            idm = InverseDynamicsModel(1, 1, num_components=k, num_cells=(64, 64))
            trainer = InverseDynamicsTrainer(
                InverseDynamicsLoss(idm), lr=3e-3, batch_size=256, patience=10**9, max_steps=800,
                generator=torch.Generator().manual_seed(0),
            )
            trainer.extend(data[:3000])
            return trainer.train(heldout=data[3000:]).heldout_nll

        nll_one, nll_two = fit(1), fit(2)
        # One Gaussian over two modes at ±r is stuck near log(r * sqrt(2 pi e)) ~ 1.3; two components
        # concentrate on each mode.
        assert nll_one > 0.9 and nll_two < nll_one - 1.0, (nll_one, nll_two)

    def test_halfcheetah_random_policy_heldout_r2(self, random_transitions):
        data = random_transitions("HalfCheetah-v5", 12_000, seed=0)
        train, heldout = data[:10_000], data[10_000:]
        norm = RunningObservationNorm(17)
        norm.update(train["observation"])
        idm = InverseDynamicsModel(17, 6, normalizer=norm, num_cells=(256, 256))
        trainer = InverseDynamicsTrainer(
            InverseDynamicsLoss(idm), lr=1e-3, batch_size=256, patience=10**9, max_steps=2500,
            generator=torch.Generator().manual_seed(0),
        )
        trainer.extend(train)
        stats = trainer.train(heldout=heldout)
        print(f"HalfCheetah-v5 random-policy IDM held-out R2 = {stats.heldout_r2:.4f}")
        assert stats.heldout_r2 > 0.9, stats


def test_r2_score_matches_definition():
    target = torch.randn(100, 3)
    assert r2_score(target, target) == pytest.approx(1.0)
    assert r2_score(target.mean(0).expand(100, 3), target) == pytest.approx(0.0, abs=1e-12)
    pred = target + 0.5 * torch.randn(100, 3)
    manual = sum(
        1 - ((target[:, j] - pred[:, j]) ** 2).sum() / ((target[:, j] - target[:, j].mean()) ** 2).sum()
        for j in range(3)
    ) / 3
    assert r2_score(pred, target) == pytest.approx(float(manual), rel=1e-6)
    assert math.isfinite(r2_score(pred, target))
