"""Tests of the env factory: dims, specs, done semantics, action clipping, vectorisation, seeding."""
from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs.utils import check_env_specs

from torchrl_maad.envs.make import (
    PAPER_ENVS,
    ActionBoundsClip,
    dmc_observation_keys,
    make_env,
    make_env_fn,
    suite_of,
)
from torchrl_maad.modules.policies import make_gaussian_actor


@pytest.fixture
def env_factory():
    """Build envs through make_env and close all of them at teardown."""
    envs = []

    def factory(*args, **kwargs):
        env = make_env(*args, **kwargs)
        envs.append(env)
        return env

    yield factory
    for env in envs:
        if not env.is_closed:
            env.close()


def _hopper_unhealthy(obs: torch.Tensor) -> torch.Tensor:
    """Hopper-v5's termination rule on observations: z < 0.7, |angle| >= 0.2 or |state| > 100."""
    return (obs[..., 0] < 0.7) | (obs[..., 1].abs() >= 0.2) | (obs[..., 1:].abs() > 100).any(-1)


# --------------------------------------------------------------------------- ids and dims


def test_suite_of():
    assert suite_of("Hopper-v5") == "gymnasium"
    assert suite_of("Pendulum-v1") == "gymnasium"
    assert suite_of("dog-run") == "dm_control"
    assert suite_of("ball_in_cup-catch") == "dm_control"
    with pytest.raises(ValueError, match="Hopper-v5"):
        suite_of("hopper-jump")


def test_paper_envs_table():
    assert len(PAPER_ENVS) == 11
    assert {info.suite for info in PAPER_ENVS.values()} == {"gymnasium", "dm_control"}
    assert PAPER_ENVS["Ant-v5"].paper_observation_dim == 111
    assert PAPER_ENVS["Humanoid-v5"].observation_dim == 348


@pytest.mark.parametrize("env_id", sorted(PAPER_ENVS))
def test_paper_env_builds_with_recorded_dims(env_factory, env_id):
    info = PAPER_ENVS[env_id]
    env = env_factory(env_id, seed=0)
    obs_spec = env.observation_spec["observation"]
    assert obs_spec.shape == (info.observation_dim,)
    assert obs_spec.dtype == torch.float32
    assert env.action_spec.shape == (info.action_dim,)
    td = env.rand_step(env.reset())
    assert td["next", "observation"].shape == (info.observation_dim,)
    assert td["next", "observation"].dtype == torch.float32
    for key in ("is_init", "step_count", "episode_reward"):
        assert key in td["next"].keys()


@pytest.mark.parametrize("env_id", ["Hopper-v5", "HalfCheetah-v5", "cheetah-run", "walker-walk"])
def test_check_env_specs(env_factory, env_id):
    check_env_specs(env_factory(env_id, seed=0))


def test_dmc_observation_is_spec_order_concatenation(env_factory):
    env = env_factory("walker-walk", seed=0)
    obs = env.reset()["observation"]
    dm_env = env.base_env._env
    raw = dm_env.task.get_observation(dm_env.physics)
    assert list(raw.keys()) == dmc_observation_keys("walker-walk") == ["orientations", "height", "velocity"]
    expected = np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in raw.values()])
    torch.testing.assert_close(obs, torch.as_tensor(expected, dtype=torch.float32))


def test_bad_arguments():
    with pytest.raises(ValueError, match="num_envs"):
        make_env("Hopper-v5", num_envs=0)
    with pytest.raises(ValueError, match="vectorization"):
        make_env("Hopper-v5", num_envs=2, vectorization="threads")
    with pytest.raises(ValueError, match="gymnasium"):
        make_env("cheetah-run", num_envs=2, vectorization="gym_sync")
    with pytest.raises(ValueError, match="known|paper"):
        make_env_fn("NotAnEnv-v0")


# --------------------------------------------------------------------------- done semantics


def test_hopper_fall_is_terminated(env_factory):
    env = env_factory("Hopper-v5", seed=0)
    with torch.no_grad():
        td = env.rollout(1000, policy=lambda td: td.set("action", torch.ones(3)))
    last = td[-1]["next"]
    assert last["done"].item() and last["terminated"].item() and not last["truncated"].item()
    assert last["step_count"].item() < 1000
    assert _hopper_unhealthy(last["observation"]).item()
    assert not td["next", "done"][:-1].any()


def test_dmc_time_limit_is_truncated(env_factory):
    env = env_factory("cheetah-run", seed=0)
    td = env.rollout(1005)  # stops at the first done
    assert td.shape == (1000,)
    last = td[-1]["next"]
    assert last["done"].item() and last["truncated"].item() and not last["terminated"].item()
    assert last["step_count"].item() == 1000
    assert not td["next", "done"][:-1].any()


def test_gym_time_limit_is_truncated_in_vector_env(env_factory):
    env = env_factory("HalfCheetah-v5", num_envs=2, seed=0)
    td = env.rollout(1005)
    assert td.shape == (2, 1000)
    last = td[:, -1]["next"]
    assert last["truncated"].all() and not last["terminated"].any()
    assert (last["observation"].abs().sum(-1) > 0).all()  # the terminal state is kept


@pytest.mark.parametrize("vectorization", ["gym_sync", "gym_async", "serial", "parallel"])
def test_vector_env_keeps_terminal_observation(env_factory, vectorization):
    env = env_factory("Hopper-v5", num_envs=2, seed=0, vectorization=vectorization)
    with torch.no_grad():
        td = env.rollout(80, policy=lambda td: td.set("action", torch.ones(2, 3)), break_when_any_done=False)
    terminated = td["next", "terminated"].squeeze(-1)
    assert terminated.any(-1).all()
    assert _hopper_unhealthy(td["next", "observation"][terminated]).all()
    # the row after a done starts a new episode from a healthy reset state
    after = torch.zeros_like(terminated)
    after[:, 1:] = td["next", "done"].squeeze(-1)[:, :-1]
    assert td["is_init"].squeeze(-1)[after].all()
    assert (td["step_count"].squeeze(-1)[after] == 0).all()
    assert not _hopper_unhealthy(td["observation"][after]).any()


# --------------------------------------------------------------------------- action clipping


@pytest.mark.parametrize("env_id", ["Hopper-v5", "quadruped-run"])
def test_action_clipped_on_env_side_only(env_factory, env_id):
    env = env_factory(env_id, seed=0)
    space = env.action_spec.space
    td = env.reset()
    td["action"] = torch.full(env.action_spec.shape, 5.0)
    sent = env.transform.inv(td.clone())["action"]
    torch.testing.assert_close(sent, space.high.to(sent.dtype))
    td["action"] = -td["action"]
    torch.testing.assert_close(env.transform.inv(td.clone())["action"], space.low.to(sent.dtype))
    out = env.step(td)
    assert (out["action"] == -5.0).all()  # the stored action is the unclipped one


def test_no_clip_transform_when_disabled(env_factory):
    env = env_factory("Hopper-v5", clip_actions=False)
    td = env.reset().set("action", torch.full((3,), 5.0))
    assert (env.transform.inv(td.clone())["action"] == 5.0).all()


def test_collector_stores_unclipped_gaussian_sample(env_factory):
    env = env_factory("Hopper-v5", seed=0)
    actor = make_gaussian_actor(11, 3, init_std=2.0)
    collector = Collector(env, actor, frames_per_batch=64, total_frames=64)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    assert batch["action"].abs().max() > 1.0
    dist = actor.get_dist(batch)
    torch.testing.assert_close(dist.log_prob(batch["action"]), batch["action_log_prob"])


def test_action_bounds_clip_rejects_bad_bounds():
    with pytest.raises(ValueError, match="below"):
        ActionBoundsClip(torch.tensor([1.0]), torch.tensor([0.0]))


# --------------------------------------------------------------------------- vectorisation, seeding


@pytest.mark.parametrize(("env_id", "num_envs"), [("Hopper-v5", 4), ("cheetah-run", 2)])
def test_vectorised_collector_batch_shape(env_factory, env_id, num_envs):
    env = env_factory(env_id, num_envs=num_envs, seed=0)
    obs_dim = PAPER_ENVS[env_id].observation_dim
    actor = make_gaussian_actor(obs_dim, PAPER_ENVS[env_id].action_dim)
    collector = Collector(env, actor, frames_per_batch=64, total_frames=64)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    assert batch.shape == (num_envs, 64 // num_envs)
    assert batch.names[-1] == "time"
    assert batch["next", "observation"].shape == (num_envs, 64 // num_envs, obs_dim)


def _first_observations(env, steps: int = 5) -> torch.Tensor:
    td = env.reset()
    obs = [td["observation"]]
    for i in range(steps):
        td["action"] = torch.full(env.action_spec.shape, 0.3 * (-1) ** i)
        td = env.step_and_maybe_reset(td)[1]
        obs.append(td["observation"])
    return torch.stack(obs)


@pytest.mark.parametrize(("env_id", "num_envs"), [("Hopper-v5", 1), ("Hopper-v5", 3), ("walker-walk", 1)])
def test_seeding_is_reproducible(env_factory, env_id, num_envs):
    first = _first_observations(env_factory(env_id, num_envs=num_envs, seed=7))
    again = _first_observations(env_factory(env_id, num_envs=num_envs, seed=7))
    other = _first_observations(env_factory(env_id, num_envs=num_envs, seed=8))
    torch.testing.assert_close(first, again, rtol=0, atol=0)
    assert not torch.equal(first[0], other[0])
    if num_envs > 1:  # sub-envs get different seeds
        assert not torch.equal(first[0, 0], first[0, 1])


def test_make_env_fn_is_picklable(env_factory):
    fn = pickle.loads(pickle.dumps(make_env_fn("Hopper-v5", seed=3)))
    env = fn()
    try:
        reference = env_factory("Hopper-v5", seed=3)
        torch.testing.assert_close(env.reset()["observation"], reference.reset()["observation"])
    finally:
        env.close()


def test_from_pixels_keeps_state_observation(env_factory):
    env = env_factory("cheetah-run", from_pixels=True, seed=0)
    td = env.rollout(2)
    assert td["pixels"].dtype == torch.uint8 and td["pixels"].shape[-1] == 3
    assert td["observation"].shape == (2, 17)
    assert isinstance(td, TensorDict)
