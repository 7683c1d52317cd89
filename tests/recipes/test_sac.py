"""The SAC expert trainer (method=sac): end to end, resume, demos from its runs, and the loss wiring."""
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict

ROOT = Path(__file__).resolve().parents[2]
RECIPES = ROOT / "recipes"
sys.path.insert(0, str(RECIPES))

TINY = [
    "collector.total_frames=400",
    "sac.frames_per_batch=200",
    "sac.num_envs=2",
    "sac.init_random_frames=200",
    "sac.updates_per_batch=8",
    "sac.batch_size=64",
    "sac.num_cells=[32,32]",
    "eval.every_frames=200",
    "eval.episodes=1",
    "eval.final_episodes=2",
    "eval.num_envs=2",
    "eval.max_steps=30",
    "checkpoint.every_frames=200",
    "logger.backend=csv",
    "progress=false",
]


def compose_cfg(overrides):
    with initialize_config_dir(config_dir=str(RECIPES / "configs"), version_base="1.3"):
        return compose(config_name="config", overrides=overrides)


def run_sac(out, *extra, env="walker-walk"):
    import train

    return train.run(compose_cfg(["method=sac", f"env={env}", f"output_dir={out}", *TINY, *extra]))


@pytest.fixture(scope="module")
def sac_run(tmp_path_factory):
    """One tiny SAC run on dm_control walker-walk (no demos exist for it: SAC needs none)."""
    out = tmp_path_factory.mktemp("sac") / "run"
    return out, run_sac(out)


def test_sac_runs_end_to_end(sac_run):
    from torchrl_maad.trainers import checkpoint as ckpt

    out, final = sac_run
    assert final["frames"] == 400 and final["updates"] == 2 * 8
    assert torch.isfinite(torch.tensor(final["final/return_mean_action"]))
    for name in ("checkpoint.pt", "best.pt", "config.yaml", "final.json"):
        assert (out / name).exists(), name
    lines = (out / "eval.csv").read_text().splitlines()
    assert lines[0] == "frames,return_mean_action,return_sampled,normalized_return"  # the PPO trainer's columns
    assert [int(row.split(",")[0]) for row in lines[1:]] == [0, 200, 400]
    assert (out / "learning_curve.png").stat().st_size > 1000
    state = ckpt.load(out / "checkpoint.pt")
    assert state["method"] == "sac" and state["normalizer"] is None
    assert state["frames"] == 400 and state["iteration"] == 2 and state["updates"] == 16
    assert state["alpha"] < 1.0  # auto-tuned alpha moved (alpha_init 1.0, target entropy -|A|)
    assert any("target_qvalue_network_params" in k for k in state["loss"])
    logged = {p.relative_to(out).as_posix() for p in out.rglob("*.csv")}
    for key in ("sac/loss_actor", "sac/loss_qvalue", "sac/alpha", "time/fps", "time/update", "time/collect"):
        assert any(f"/{key}.csv" in p for p in logged), key


def test_sac_resume_continues_counters(tmp_path):
    import train

    from torchrl_maad.trainers import checkpoint as ckpt

    first = tmp_path / "run"
    run_sac(first)
    saved = ckpt.load(first / "checkpoint.pt")
    cfg = compose_cfg(["method=sac", "env=walker-walk", f"resume={first}", *TINY, "collector.total_frames=800"])
    trainer, closers = train.build_trainer(cfg, first, evaluate=False)
    try:
        assert trainer.collector.init_random_frames == 0  # the buffer is refilled by the policy, not at random
        trainer.load_state_dict(ckpt.load(first / "checkpoint.pt"))
        for key, value in saved["loss"].items():
            torch.testing.assert_close(trainer.parts.loss.state_dict()[key], value, msg=key)
        assert trainer.parts.qvalue_optimizer.state_dict()["state"][0]["step"] == 16
    finally:
        for close in closers:
            close()
    final = train.run(cfg)
    resumed = ckpt.load(first / "checkpoint.pt")
    assert final["frames"] == 800 and final["updates"] == 32
    assert resumed["iteration"] == 4 and resumed["updates"] == 32
    assert resumed["elapsed"] > saved["elapsed"]
    assert resumed["qvalue_optimizer"]["state"][0]["step"] == 32
    assert resumed["history"]["frames"] == [0, 200, 400, 600, 800]


def test_sac_interrupt_leaves_a_resumable_checkpoint(tmp_path, monkeypatch):
    from torchrl_maad.trainers import checkpoint as ckpt
    from torchrl_maad.trainers.sac import SACTrainer

    update = SACTrainer._update

    def interrupted(self, num_updates):
        if self.iteration == 2:
            raise KeyboardInterrupt  # Ctrl-C in the middle of the second batch's updates
        return update(self, num_updates)

    monkeypatch.setattr(SACTrainer, "_update", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_sac(tmp_path, "collector.total_frames=1000", "checkpoint.every_frames=100000")
    state = ckpt.load(tmp_path / "checkpoint.pt")
    assert state["frames"] == 400 and state["updates"] == 8 and state["method"] == "sac"


def test_make_demos_from_a_sac_run(sac_run, tmp_path):
    import make_demos
    from torchrl.envs import ExplorationType, set_exploration_type

    from torchrl_maad.data import load_demos
    from torchrl_maad.envs import make_env
    from torchrl_maad.modules import make_tanh_gaussian_actor
    from torchrl_maad.trainers import checkpoint as ckpt

    run_dir, _ = sac_run
    out = make_demos.main([str(run_dir), "--out", str(tmp_path / "walker-walk.npz"), "--episodes", "2",
                           "--max-steps", "25", "--random-episodes", "10"])
    env = make_env("walker-walk")
    try:
        demos = load_demos(out, env=env)
        spec = env.action_spec_unbatched
    finally:
        env.close()
    m = demos.metadata
    assert m.num_episodes == 2 and max(m.episode_lengths) <= 25 and m.random_episodes == 10
    assert m.extra["checkpoint"] == "best.pt" and m.extra["expert_method"] == "sac"
    exported = ckpt.load(tmp_path / "walker-walk.expert.pt")
    assert exported["method"] == "sac" and exported["normalizer"] is None
    # The exported file alone rebuilds the expert, and the demos hold its deterministic action tanh(loc).
    p = exported["policy"]
    actor = make_tanh_gaussian_actor(m.observation_shape[0], m.action_shape[0], action_spec=spec,
                                     num_cells=p["num_cells"], scale_lb=p["scale_lb"])
    actor.load_state_dict(exported["actor"])
    data = demos.with_actions()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        actions = actor(data.select("observation").clone())["action"]
    torch.testing.assert_close(actions, data["action"], rtol=1e-4, atol=1e-4)


def _sac_parts(obs_dim=5, act_dim=2, tau=0.1):
    import builders
    from torchrl.data import Bounded

    cfg = compose_cfg(["method=sac", "sac.num_cells=[16,16]", f"sac.tau={tau}", "sac.buffer_size=100"])
    spec = Bounded(-torch.ones(act_dim), torch.ones(act_dim), shape=(act_dim,))
    actor = builders.build_sac_actor(cfg, obs_dim, act_dim, spec, "cpu")
    return builders.build_sac(cfg, actor, obs_dim, act_dim, "cpu")


def _transitions(n, obs_dim=5, act_dim=2, *, terminated=False, truncated=False):
    def flag(value):
        return torch.full((n, 1), value, dtype=torch.bool)

    return TensorDict({
        "observation": torch.randn(n, obs_dim),
        "action": torch.rand(n, act_dim) * 2 - 1,
        "next": {"observation": torch.randn(n, obs_dim), "reward": torch.randn(n, 1),
                 "terminated": flag(terminated), "truncated": flag(truncated), "done": flag(terminated or truncated)},
    }, [n])


def test_sac_loss_trains_actor_both_q_nets_and_alpha_and_soft_updates_separate_targets():
    parts = _sac_parts(tau=0.1)
    loss = parts.loss
    online = loss.qvalue_network_params
    target = loss.target_qvalue_network_params
    # Two independently initialised Q nets, targets a separate copy (not views of the online ones).
    w = online["module", "mlp", "0", "weight"]
    assert w.shape[0] == 2 and not torch.equal(w[0], w[1])
    assert all(not t.requires_grad for t in target.values(True, True))
    assert all(t.data_ptr() != o.data_ptr() for t, o in zip(target.values(True, True), online.values(True, True)))

    out = loss(_transitions(32))
    assert set(loss.out_keys) <= set(out.keys())
    (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
    for name, param in parts.actor.named_parameters():
        assert param.grad is not None and param.grad.abs().sum() > 0, name
    for name, param in online.items(True, True):
        assert param.grad is not None and all(param.grad[i].abs().sum() > 0 for i in range(2)), name
    assert loss.log_alpha.grad is not None and loss.log_alpha.grad != 0
    assert all(t.grad is None for t in target.values(True, True))

    before = {k: v.detach().clone() for k, v in target.items(True, True)}
    for opt in (parts.actor_optimizer, parts.qvalue_optimizer, parts.alpha_optimizer):
        opt.step()
    parts.target_updater.step()
    for key, new_target in target.items(True, True):
        expected = 0.9 * before[key] + 0.1 * online.get(key).detach()  # tau = 0.1
        torch.testing.assert_close(new_target, expected)
        assert not torch.equal(new_target, online.get(key))


def test_sac_target_bootstraps_through_truncation_but_not_termination():
    parts = _sac_parts()
    loss = parts.loss
    base = _transitions(16)

    def target(truncated, terminated):
        td = base.clone()
        td["next", "truncated"].fill_(truncated)
        td["next", "terminated"].fill_(terminated)
        td["next", "done"].fill_(truncated or terminated)
        torch.manual_seed(0)  # the same next-action samples each time
        return loss._compute_target_v2(td)

    running = target(False, False)
    torch.testing.assert_close(target(True, False), running)  # a time limit (dm_control's 1000 steps)
    torch.testing.assert_close(target(False, True), base["next", "reward"].squeeze(-1))
    assert not torch.allclose(running, base["next", "reward"].squeeze(-1))


def test_sac_config_keys_are_checked_and_shared_keys_kept():
    from config_check import ConfigKeyError, check_overrides

    check_overrides(["method=sac", "env=walker-walk", "sac.updates_per_batch=500", "sac.num_cells=[64,64]"])
    with pytest.raises(ConfigKeyError, match="sac.update_per_batch"):
        check_overrides(["method=sac", "sac.update_per_batch=5"])
    cfg = compose_cfg(["method=sac", "env=walker-walk"])
    assert cfg.method.name == "sac" and cfg.sac.batch_size == 256 and cfg.sac.gamma == 0.99
    assert cfg.ppo.epochs == 9 and list(cfg.policy.num_cells) == [256, 256]  # PPO settings untouched


@pytest.mark.slow
def test_sac_learns_inverted_pendulum(tmp_path):
    """Learning sanity (~30 s): from ~5 (random) to a clearly better policy in 2,500 gradient steps.

    Seeds 0-2 gave final returns of 157, 77 and 82 (mean action, 5 episodes) with these settings.
    """
    final = run_sac(
        tmp_path, "collector.total_frames=3000", "sac.frames_per_batch=500", "sac.num_envs=1",
        "sac.init_random_frames=500", "sac.updates_per_batch=500", "sac.batch_size=128", "sac.num_cells=[64,64]",
        "sac.lr=1e-3", "eval.every_frames=3000", "eval.episodes=3", "eval.final_episodes=5", "eval.num_envs=1",
        "eval.max_steps=1000", env="inverted-pendulum",
    )
    start = float((tmp_path / "eval.csv").read_text().splitlines()[1].split(",")[1])
    assert final["final/return_mean_action"] > max(40.0, 3 * start), (start, final)
