"""A short built-in tour of the core components on a real MuJoCo env (``python -m torchrl_maad.demo``).

It trains nothing you would deploy: it checks, in about a minute on a laptop CPU, that the inverse
dynamics model learns from (s, a, s') triplets collected with a TorchRL collector, that
:class:`~torchrl_maad.objectives.KLToInverseModelLoss` pulls a fresh policy towards it, and that the
demo format round-trips. The training recipes (``recipes/``) are the project's main job.
"""
from __future__ import annotations

import argparse
import math
import os
import tempfile

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch  # noqa: E402
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.envs import DoubleToFloat, GymEnv, InitTracker, StepCounter, TransformedEnv  # noqa: E402
from torchrl.modules import IndependentNormal, ProbabilisticActor, RandomPolicy  # noqa: E402
from tqdm import tqdm  # noqa: E402

from torchrl_maad.data import ExpertDemos, load_demos  # noqa: E402
from torchrl_maad.modules import InverseDynamicsModel, RunningObservationNorm  # noqa: E402
from torchrl_maad.objectives import InverseDynamicsLoss, KLToInverseModelLoss  # noqa: E402
from torchrl_maad.trainers import InverseDynamicsTrainer, r2_score  # noqa: E402


def make_env(env_id: str) -> TransformedEnv:
    return TransformedEnv(GymEnv(env_id), InitTracker()).append_transform(StepCounter()).append_transform(DoubleToFloat())


def make_actor(obs_dim: int, act_dim: int, normalizer) -> ProbabilisticActor:
    net = torch.nn.Sequential(
        normalizer,
        torch.nn.Linear(obs_dim, 64),
        torch.nn.Tanh(),
        torch.nn.Linear(64, act_dim),
        AddStateIndependentNormalScale(act_dim, init_value=math.log(0.5)),
    )
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=IndependentNormal,
        return_log_prob=True,
    )


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--frames", type=int, default=12_000)
    parser.add_argument("--idm-steps", type=int, default=2_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.manual_seed(args.seed)

    env = make_env(args.env)
    env.set_seed(args.seed)
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_dim = env.action_spec.shape[-1]
    collector = Collector(env, RandomPolicy(env.action_spec), frames_per_batch=2_000, total_frames=args.frames)
    batches = []
    try:
        for batch in tqdm(collector, desc=f"collecting {args.env}", unit="batch"):
            batches.append(batch)
    finally:
        collector.shutdown()
        env.close()
    data = torch.cat(batches).reshape(-1)
    n_train = int(0.85 * data.batch_size.numel())
    train, heldout = data[:n_train], data[n_train:]

    norm = RunningObservationNorm(obs_dim)
    norm.update(train["observation"])
    idm = InverseDynamicsModel(obs_dim, act_dim, normalizer=norm, num_cells=(256, 256))
    trainer = InverseDynamicsTrainer(InverseDynamicsLoss(idm), lr=1e-3, batch_size=256, patience=10**9)
    trainer.extend(train)
    stats = trainer.train(max_steps=args.idm_steps, heldout=heldout)
    print(f"IDM: {stats.steps} steps, held-out NLL {stats.heldout_nll:.3f}, R2 {stats.heldout_r2:.4f}")

    actor = make_actor(obs_dim, act_dim, norm)
    kl_loss = KLToInverseModelLoss(actor, idm, coef=1.0)
    optim = torch.optim.Adam(actor.parameters(), lr=3e-3)
    first = kl_loss(heldout)["kl_idm"].item()
    for _ in tqdm(range(300), desc="policy <- IDM (KL only)"):
        loss = kl_loss(train[torch.randint(n_train, (256,))])["loss_kl_idm"]
        optim.zero_grad()
        loss.backward()
        optim.step()
    last = kl_loss(heldout)["kl_idm"].item()
    with torch.no_grad():
        policy_mean = actor.get_dist(heldout.select("observation")).mean
    r2_policy = r2_score(policy_mean, heldout["action"])
    print(f"KL(p_idm || pi) on held-out transitions: {first:.2f} -> {last:.2f}; "
          f"R2 of pi(a|s) vs the random actions: {r2_policy:.3f} (low: a random policy's a is not a function of s)")

    with tempfile.TemporaryDirectory() as tmp:
        ends = torch.nonzero(data["next", "done"].squeeze(-1)).squeeze(-1)
        start, episodes = 0, []
        for end in ends.tolist()[:3]:
            episodes.append(data[start : end + 1])
            start = end + 1
        demos = ExpertDemos.from_episodes(episodes, env_id=args.env, suite="gymnasium", seed=args.seed)
        loaded = load_demos(demos.save(os.path.join(tmp, "demo.npz")))
        print(f"demo format round trip: {loaded}")
    return {"idm_r2": stats.heldout_r2, "kl_before": first, "kl_after": last}


if __name__ == "__main__":
    main()
