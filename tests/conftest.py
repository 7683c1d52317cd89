import os

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("WANDB_MODE", "offline")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

# The suite runs on 2 shared cores: one intra-op thread avoids oversubscription.
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    np.random.seed(0)
    yield


@pytest.fixture
def random_transitions():
    """Factory: (s, a, s') triplets of a uniform random policy on a gymnasium env, as a TensorDict."""
    return _random_transitions


def _random_transitions(env_id: str, steps: int, seed: int = 0):
    import gymnasium as gym
    from tensordict import TensorDict

    env = gym.make(env_id)
    try:
        env.action_space.seed(seed)
        obs, _ = env.reset(seed=seed)
        rows = {"observation": [], "action": [], "next_observation": []}
        for _ in range(steps):
            action = env.action_space.sample()
            nxt, _, terminated, truncated, _ = env.step(action)
            rows["observation"].append(obs)
            rows["action"].append(action)
            rows["next_observation"].append(nxt)
            obs = env.reset()[0] if terminated or truncated else nxt
    finally:
        env.close()
    t = {k: torch.as_tensor(np.asarray(v), dtype=torch.float32) for k, v in rows.items()}
    return TensorDict(
        {"observation": t["observation"], "action": t["action"], "next": {"observation": t["next_observation"]}},
        [steps],
    )
