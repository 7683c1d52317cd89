import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, DoubleToFloat, GymEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_maad.envs.transforms._adversarial import AdversarialRewardTransform
from torchrl_maad.modules.discriminator import Discriminator
from torchrl_maad.modules.normalizer import RunningObservationNorm
from torchrl_maad.objectives.adversarial import AdversarialDiscriminatorLoss

OBS, ACT = 11, 3  # Hopper-v5


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def logit_passthrough():
    """A 'discriminator' whose logit is the input: isolates the reward formula."""
    return TensorDictModule(nn.Identity(), in_keys=["z"], out_keys=["d_logits"])


def reward_of(z):
    td = TensorDict({"z": z, "next": TensorDict({}, z.shape[:-1])}, z.shape[:-1])
    return AdversarialRewardTransform(logit_passthrough())(td)["next", "imitation_reward"]


def hopper_disc(**kwargs):
    norm = RunningObservationNorm(OBS)
    norm.update(torch.randn(1000, OBS) * 0.5 + 0.2)
    return Discriminator(kwargs.pop("in_features", OBS), num_cells=(32, 32), normalizer=norm, **kwargs)


def hopper(transform):
    return TransformedEnv(GymEnv("Hopper-v5"), Compose(DoubleToFloat(), StepCounter(), transform))


def sn_state(disc):
    return [b.clone() for name, b in disc.named_buffers() if name.endswith(("_u", "_v"))]


def test_reward_matches_float64_formula():
    z = torch.linspace(-15, 15, 301).unsqueeze(-1)
    expected = -torch.log1p(-torch.sigmoid(z.double()))
    torch.testing.assert_close(reward_of(z).double(), expected, rtol=1e-5, atol=1e-7)


def test_reward_is_finite_for_extreme_logits():
    z = torch.tensor([[100.0], [60.0], [-50.0], [-80.0], [-100.0]])
    r = reward_of(z)
    assert torch.isfinite(r).all() and (r >= 0).all()
    torch.testing.assert_close(r[:2], z[:2])  # ~ logit for large positive logits
    torch.testing.assert_close(r[2:4].double(), torch.exp(z[2:4].double()), rtol=1e-4, atol=0)  # ~ exp(logit)
    assert r[4] < 1e-40


def test_scale_and_custom_out_key():
    td = TensorDict({"z": torch.zeros(4, 1), "next": TensorDict({}, [4])}, [4])
    t = AdversarialRewardTransform(logit_passthrough(), out_keys=[("rewards", "ail")], scale=2.0)
    torch.testing.assert_close(t(td)["next", "rewards", "ail"], torch.full((4, 1), 2 * 0.6931471805599453))


def test_reward_does_not_touch_spectral_norm_state():
    disc = hopper_disc()
    assert disc.training
    td = TensorDict({"observation": torch.randn(16, OBS), "next": {"observation": torch.randn(16, OBS)}}, [16])
    before = sn_state(disc)
    first = AdversarialRewardTransform(disc)(td.clone())["next", "imitation_reward"]
    second = AdversarialRewardTransform(disc)(td.clone())["next", "imitation_reward"]
    assert all(torch.equal(a, b) for a, b in zip(before, sn_state(disc)))
    assert disc.training and all(m.training for m in disc.modules())
    torch.testing.assert_close(first, second, rtol=0, atol=0)
    # ...whereas a training-mode forward (as in the loss) does run the power iteration.
    AdversarialDiscriminatorLoss(disc)(TensorDict(expert=td, agent=td))
    assert not all(torch.equal(a, b) for a, b in zip(before, sn_state(disc)))


def test_reward_has_no_grad():
    disc = hopper_disc()
    td = TensorDict({"observation": torch.randn(4, OBS), "next": {"observation": torch.randn(4, OBS)}}, [4])
    assert not AdversarialRewardTransform(disc)(td)["next", "imitation_reward"].requires_grad


def test_in_env_new_reward_key_and_offline_recomputation():
    disc = hopper_disc()
    env = hopper(AdversarialRewardTransform(disc))
    try:
        check_env_specs(env, seed=0)
        assert set(env.reward_keys) == {"reward", "imitation_reward"}
        rollout = env.rollout(60, break_when_any_done=False)  # random actions: crosses resets
        assert rollout["next", "done"].any()
    finally:
        env.close()
    online = rollout["next", "imitation_reward"]
    assert online.shape == rollout["next", "reward"].shape
    offline = AdversarialRewardTransform(disc)(rollout.exclude(("next", "imitation_reward")))
    torch.testing.assert_close(offline["next", "imitation_reward"], online)
    with torch.no_grad():
        logits = disc(rollout.select("observation", ("next", "observation")))["d_logits"]
    torch.testing.assert_close(online, torch.nn.functional.softplus(logits))


def test_in_env_replacing_the_env_reward():
    disc = hopper_disc()
    env = hopper(AdversarialRewardTransform(disc, out_keys=["reward"]))
    try:
        check_env_specs(env, seed=0)
        assert env.reward_keys == ["reward"]
        rollout = env.rollout(20)
    finally:
        env.close()
    recomputed = AdversarialRewardTransform(disc, out_keys=["reward"])(rollout.clone())
    torch.testing.assert_close(recomputed["next", "reward"], rollout["next", "reward"])


def test_in_env_state_action_discriminator_for_gail_bc():
    disc = hopper_disc(in_features=[OBS, ACT], in_keys=["observation", "action"])
    assert disc.module.normalize == [True, False]
    env = hopper(AdversarialRewardTransform(disc))
    try:
        check_env_specs(env, seed=0)
        rollout = env.rollout(20)
    finally:
        env.close()
    with torch.no_grad():
        logits = disc(rollout.select("observation", "action"))["d_logits"]
    torch.testing.assert_close(rollout["next", "imitation_reward"], torch.nn.functional.softplus(logits))


def test_custom_in_keys_map_to_the_discriminator_positionally():
    disc = hopper_disc()
    t = AdversarialRewardTransform(disc, in_keys=[("expert", "obs"), ("expert", "next_obs")])
    s, s_next = torch.randn(5, OBS), torch.randn(5, OBS)
    td = TensorDict({("expert", "obs"): s, ("expert", "next_obs"): s_next, "next": TensorDict({}, [5])}, [5])
    ref = TensorDict({"observation": s, "next": {"observation": s_next}}, [5])
    expected = AdversarialRewardTransform(disc)(ref)["next", "imitation_reward"]
    torch.testing.assert_close(t(td)["next", "imitation_reward"], expected)
    with pytest.raises(ValueError, match="in_keys"):
        AdversarialRewardTransform(disc, in_keys=["observation"])


def test_as_replay_buffer_transform():
    disc = hopper_disc()
    env = TransformedEnv(GymEnv("Hopper-v5"), DoubleToFloat())
    try:
        rollout = env.rollout(10)
    finally:
        env.close()
    rb = ReplayBuffer(storage=LazyTensorStorage(100), transform=AdversarialRewardTransform(disc), batch_size=4)
    rb.extend(rollout)
    sample = rb.sample()
    with torch.no_grad():
        logits = disc(sample.select("observation", ("next", "observation")))["d_logits"]
    torch.testing.assert_close(sample["next", "imitation_reward"], torch.nn.functional.softplus(logits))
