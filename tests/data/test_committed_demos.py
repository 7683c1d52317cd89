"""Every demo file shipped in demos/ loads through the validating loader and matches its env."""
from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_maad.data import load_demos
from torchrl_maad.envs import make_env
from torchrl_maad.modules import RunningObservationNorm, make_gaussian_actor, make_tanh_gaussian_actor
from torchrl_maad.trainers import checkpoint as ckpt

DEMOS = sorted((Path(__file__).resolve().parents[2] / "demos").glob("*.npz"))


def test_there_are_committed_demos():
    assert DEMOS, "demos/ should ship at least the quickstart's demo file"


@pytest.mark.parametrize("path", DEMOS, ids=[p.stem for p in DEMOS])
def test_committed_demo_file(path):
    m = load_demos(path).metadata
    env = make_env(path.stem, **m.env_kwargs)
    try:
        demos = load_demos(path, env=env)  # validates every field and the env's shapes
    finally:
        env.close()
    assert m.env_id == path.stem and m.suite in ("gymnasium", "dm_control")
    assert m.num_episodes == 16 and max(m.episode_lengths) <= 1000
    assert m.random_episodes is not None and m.random_episodes >= 10
    assert m.expert_return_mean > m.random_return_mean
    assert m.library_version and m.created and "drop_rule" in m.extra
    torch.testing.assert_close(demos.episode_returns().mean(), torch.tensor(m.expert_return_mean), rtol=1e-4, atol=1e-2)


@pytest.mark.parametrize("path", DEMOS, ids=[p.stem for p in DEMOS])
def test_committed_expert_policy_loads(path):
    policy_file = path.with_name(f"{path.stem}.expert.pt")
    if not policy_file.exists():
        pytest.skip("no expert checkpoint shipped for this env")
    state = ckpt.load(policy_file)
    demos = load_demos(path)
    obs_dim, act_dim = demos.metadata.observation_shape[0], demos.metadata.action_shape[0]
    p = state["policy"]
    if state.get("method") == "sac":
        env = make_env(demos.metadata.env_id, **demos.metadata.env_kwargs)
        spec = env.action_spec_unbatched
        env.close()
        actor = make_tanh_gaussian_actor(obs_dim, act_dim, action_spec=spec, num_cells=p["num_cells"],
                                         scale_lb=p["scale_lb"])
    else:
        norm = RunningObservationNorm(obs_dim)
        norm.load_state_dict(state["normalizer"])
        actor = make_gaussian_actor(obs_dim, act_dim, num_cells=p["num_cells"], layer_norm=p["layer_norm"],
                                    init_std=p["init_std"], normalizer=norm)
    actor.load_state_dict(state["actor"])
    assert state.get("env_kwargs", {}) == demos.metadata.env_kwargs
    # The shipped policy is the one that made the demos: its deterministic action on the demo
    # states, clipped like the env clipped it, is the stored action.
    data = demos.with_actions()[:64]
    env = make_env(demos.metadata.env_id, **demos.metadata.env_kwargs)
    low, high = env.action_spec_unbatched.space.low, env.action_spec_unbatched.space.high
    env.close()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        action = actor(data.select("observation").clone())["action"]
    torch.testing.assert_close(action.clamp(low, high), data["action"], rtol=1e-4, atol=1e-4)
