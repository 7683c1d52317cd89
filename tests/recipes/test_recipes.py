"""Every method end to end on a real MuJoCo env for a tiny budget, through the recipe wiring."""
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[2]
RECIPES = ROOT / "recipes"
sys.path.insert(0, str(RECIPES))

TINY = [
    "collector.total_frames=256",
    "collector.frames_per_batch=128",
    "collector.num_envs=2",
    "ppo.epochs=1",
    "eval.every_frames=128",
    "eval.episodes=1",
    "eval.final_episodes=2",
    "eval.num_envs=2",
    "eval.max_steps=40",
    "checkpoint.every_frames=128",
    "idm.max_steps=20",
    "bc.epochs=2",
    "bco.frames=256",
    "bco.iterations=1",
    "logger.backend=csv",
    "progress=false",
    "compile=false",  # compilation takes ~10 s: tested on its own below
]


@pytest.fixture(scope="module")
def hopper_demos(tmp_path_factory):
    """Short random-policy Hopper-v5 episodes in the demo format (stand-ins for an expert)."""
    from torchrl.envs import DoubleToFloat, GymEnv, StepCounter, TransformedEnv

    from torchrl_maad.data import ExpertDemos

    env = TransformedEnv(GymEnv("Hopper-v5"), DoubleToFloat())
    env.append_transform(StepCounter())
    env.set_seed(0)
    try:
        with torch.no_grad():
            episodes = [env.rollout(60, break_when_any_done=True) for _ in range(4)]
    finally:
        env.close()
    demos = ExpertDemos.from_episodes(episodes, env_id="Hopper-v5", suite="gymnasium", random_returns=[1.0, 3.0])
    return demos.save(tmp_path_factory.mktemp("demos") / "hopper.npz")


def compose_cfg(overrides):
    with initialize_config_dir(config_dir=str(RECIPES / "configs"), version_base="1.3"):
        return compose(config_name="config", overrides=overrides)


def run_recipe(method, tmp_path, demos, extra=()):
    import train

    cfg = compose_cfg([f"method={method}", "env=hopper", f"demos={demos}", f"output_dir={tmp_path}", *TINY, *extra])
    return train.run(cfg)


@pytest.mark.parametrize("method", ["ppo", "maad-ail", "gaifo", "maad-tm", "tmo", "maad-ot", "oto", "gail-bc"])
def test_online_method_runs_end_to_end(method, tmp_path, hopper_demos):
    final = run_recipe(method, tmp_path, hopper_demos)
    assert final["frames"] >= 256
    assert torch.isfinite(torch.tensor(final["final/return_mean_action"]))
    assert (tmp_path / "checkpoint.pt").exists() and (tmp_path / "config.yaml").exists()
    assert (tmp_path / "best.pt").exists()
    assert (tmp_path / "eval.csv").read_text().count("\n") >= 2
    assert (tmp_path / "learning_curve.png").stat().st_size > 1000
    if method != "ppo":
        assert "final/normalized_return" in final


@pytest.mark.parametrize("method", ["bc", "bco"])
def test_offline_method_runs_end_to_end(method, tmp_path, hopper_demos):
    final = run_recipe(method, tmp_path, hopper_demos)
    assert "final/normalized_return" in final
    assert json.loads((tmp_path / "final.json").read_text())["final/return_mean_action"] == final["final/return_mean_action"]


def test_resume_continues_counters_and_state(tmp_path, hopper_demos):
    import train

    from torchrl_maad.trainers import checkpoint as ckpt

    first = tmp_path / "run"
    run_recipe("maad-ail", first, hopper_demos)
    state = ckpt.load(first / "checkpoint.pt")
    assert state["frames"] == 256 and state["iteration"] == 2
    assert len(state["idm"]["buffer"]["_storage"]["_storage"]["observation"]) > 0 or state["idm"]["buffer"]
    cfg = compose_cfg([
        "method=maad-ail", "env=hopper", f"demos={hopper_demos}", f"resume={first}", *TINY,
        "collector.total_frames=512",
    ])
    final = train.run(cfg)
    resumed = ckpt.load(first / "checkpoint.pt")
    assert final["frames"] == 512 and resumed["iteration"] == 4
    assert resumed["idm"]["total_steps"] > state["idm"]["total_steps"]
    # The normaliser kept its statistics across the restart (count grows, never resets).
    assert resumed["normalizer"]["count"] == 512


def test_unknown_key_is_a_clear_error():
    out = subprocess.run(
        [sys.executable, str(RECIPES / "train.py"), "ppo.clip_epsilom=0.1"],
        capture_output=True, text=True, timeout=120,
    )
    assert out.returncode == 2
    assert "unknown config key 'ppo.clip_epsilom'" in out.stderr and "clip_epsilon" in out.stderr


def test_unknown_method_is_a_clear_error():
    out = subprocess.run(
        [sys.executable, str(RECIPES / "train.py"), "method=maad-xyz"],
        capture_output=True, text=True, timeout=120,
    )
    assert out.returncode != 0 and "maad-xyz" in out.stderr and "maad-ail" in out.stderr


def test_missing_demos_name_the_fix(tmp_path):
    with pytest.raises(FileNotFoundError, match="make_demos.py"):
        run_recipe("maad-ail", tmp_path, tmp_path / "nope.npz")


@pytest.mark.parametrize("backend", ["wandb", "tensorboard"])
def test_loggers_work_offline(backend, tmp_path, hopper_demos, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    run_recipe("ppo", tmp_path, hopper_demos, extra=[f"logger.backend={backend}", "collector.total_frames=128"])
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    if backend == "wandb":
        assert any(p.suffix == ".wandb" for p in files), files  # an offline run `wandb sync` can upload
    else:
        assert any("tfevents" in p.name for p in files), files


def test_multirun_sweep(tmp_path, hopper_demos):
    out = subprocess.run(
        [sys.executable, str(RECIPES / "train.py"), "-m", "method=ppo", "seed=0,1", f"demos={hopper_demos}",
         *[o for o in TINY if not o.startswith("collector.total_frames")], "collector.total_frames=128",
         f"hydra.sweep.dir={tmp_path}"],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    runs = sorted(p.parent for p in tmp_path.rglob("final.json"))
    assert len(runs) == 2, runs


def test_surrogate_returns_carry_across_batches():
    from tensordict import TensorDict

    from torchrl_maad.trainers import ImitationTrainer, TrainerConfig, get_method

    trainer = ImitationTrainer.__new__(ImitationTrainer)
    trainer.reward_key, trainer._surrogate_carry = "r", None

    def batch(rewards, dones):
        r = torch.tensor(rewards, dtype=torch.float32)
        return TensorDict({"next": {"r": r.unsqueeze(-1), "done": torch.tensor(dones).unsqueeze(-1)}}, list(r.shape))

    # Two envs; env 0 ends an episode at t=1 of the first batch and another at t=0 of the second.
    first = trainer._surrogate_returns(batch([[1.0, 2.0, 3.0], [1.0, 1.0, 1.0]], [[False, True, False], [False, False, False]]))
    assert first == [3.0]
    second = trainer._surrogate_returns(batch([[4.0, 0.0, 0.0], [1.0, 1.0, 1.0]], [[True, False, False], [False, False, True]]))
    assert second == [7.0, 6.0]
    # A flat batch of whole episodes needs no carry.
    assert trainer._surrogate_returns(batch([1.0, 1.0, 2.0], [False, True, True])) == [2.0, 2.0]
    assert TrainerConfig(total_frames=1).ppo_epochs > 0 and get_method("ppo").reward == "env"


def test_killed_run_resumes_from_its_last_checkpoint(tmp_path, hopper_demos):
    import signal
    import time

    from torchrl_maad.trainers import checkpoint as ckpt

    run_dir = tmp_path / "run"
    args = [sys.executable, str(RECIPES / "train.py"), "method=maad-ail", "env=hopper", f"demos={hopper_demos}",
            f"output_dir={run_dir}", *[o for o in TINY if not o.startswith("collector.total_frames")],
            "collector.total_frames=1_000_000"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            path = run_dir / "checkpoint.pt"
            if path.exists() and ckpt.load(path)["frames"] >= 256:
                break
            time.sleep(0.5)
        else:
            pytest.fail("no checkpoint appeared")
    finally:
        proc.send_signal(signal.SIGKILL)  # no chance to save anything: only periodic checkpoints survive
        proc.wait(timeout=30)
    saved = ckpt.load(run_dir / "checkpoint.pt")
    resumed = subprocess.run(
        [*args[:2], "method=maad-ail", "env=hopper", f"demos={hopper_demos}", f"resume={run_dir}",
         *[o for o in TINY if not o.startswith("collector.total_frames")],
         f"collector.total_frames={saved['frames'] + 256}"],
        capture_output=True, text=True, timeout=180,
    )
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert f"resumed maad-ail at {saved['frames']} frames" in resumed.stdout
    final = ckpt.load(run_dir / "checkpoint.pt")
    assert final["frames"] == saved["frames"] + 256
    assert final["iteration"] == saved["iteration"] + 2
    assert final["normalizer"]["count"] == saved["normalizer"]["count"] + 256


def test_make_demos_from_a_ppo_run(tmp_path, hopper_demos):
    import make_demos

    from torchrl_maad.data import load_demos
    from torchrl_maad.envs import make_env

    run_recipe("ppo", tmp_path / "run", hopper_demos)
    out = make_demos.main([str(tmp_path / "run"), "--out", str(tmp_path / "d.npz"), "--episodes", "3",
                           "--max-steps", "30", "--random-episodes", "10"])
    env = make_env("Hopper-v5")
    try:
        demos = load_demos(out, env=env)
    finally:
        env.close()
    m = demos.metadata
    assert m.num_episodes == 3 and max(m.episode_lengths) <= 30 and m.random_episodes == 10
    assert m.extra["checkpoint"] == "best.pt" and m.random_return_mean is not None
    assert (tmp_path / "Hopper-v5.expert.pt").exists()


def test_gail_bc_discriminator_sees_executed_actions(tmp_path, hopper_demos):
    import builders
    from tensordict import TensorDict

    from torchrl_maad.envs import make_env

    env = make_env("Hopper-v5")
    spec = env.action_spec
    env.close()
    seen = {}
    wrapped = builders.ExecutedAction(spec.space.low, spec.space.high, lambda b: seen.setdefault("b", b))
    batch = TensorDict({"action": torch.tensor([[3.0, -2.0, 0.5]])}, [1])
    wrapped(batch)
    torch.testing.assert_close(seen["b"]["executed_action"], torch.tensor([[1.0, -1.0, 0.5]]))
    torch.testing.assert_close(batch["action"], torch.tensor([[3.0, -2.0, 0.5]]))  # PPO's sample untouched


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message shown when CUDA is missing")
def test_cuda_without_a_gpu_is_a_clear_error(tmp_path, hopper_demos):
    with pytest.raises(ValueError, match="device=cuda"):
        run_recipe("ppo", tmp_path, hopper_demos, extra=["device=cuda"])


def test_experts_table_lists_every_shipped_demo_file():
    import experts_table

    text = experts_table.table()
    for path in (ROOT / "demos").glob("*.npz"):
        assert f"| {path.stem} |" in text
    assert "<!-- experts-table:start -->" in (ROOT / "demos" / "README.md").read_text()


def test_method_and_env_files_override_the_shared_defaults():
    dmc = compose_cfg(["env=walker-walk", "method=maad-ot"])
    assert dmc.regularizer.coef == 1.0 and list(dmc.policy.num_cells) == [256, 256]
    assert dmc.trajectory.auto_scale == 100.0
    gym = compose_cfg(["env=hopper", "method=gail-bc"])
    assert gym.regularizer.coef == 10.0 and gym.bc.loss == "l2"
    assert compose_cfg(["env=hopper", "method=ppo", "ppo.epochs=3"]).ppo.epochs == 3  # command line wins
    quick = compose_cfg(["method=maad-ail"])
    assert quick.env.id == "Hopper-v5"


def test_non_functional_clip_ppo_loss_matches_the_functional_one():
    from tensordict import TensorDict
    from torchrl.objectives import ClipPPOLoss

    from torchrl_maad.modules import make_gaussian_actor, make_value_network

    actor, critic = make_gaussian_actor(5, 2), make_value_network(5)
    with torch.no_grad():
        td = actor(TensorDict({"observation": torch.randn(64, 5)}, [64]))
        td["action_log_prob"] += 0.1 * torch.randn(64)  # ratios away from 1, so clipping matters
    td["advantage"], td["value_target"] = torch.randn(64, 1), torch.randn(64, 1)
    results = []
    for functional in (True, False):
        loss = ClipPPOLoss(actor, critic, entropy_bonus=False, critic_coeff=0.5, loss_critic_type="l2",
                           functional=functional)
        actor.zero_grad(), critic.zero_grad()
        out = loss(td.clone())
        (out["loss_objective"] + out["loss_critic"]).backward()
        results.append([out["loss_objective"].detach(), out["loss_critic"].detach()]
                       + [p.grad.clone() for p in [*actor.parameters(), *critic.parameters()]])
    for a, b in zip(*results):
        torch.testing.assert_close(a, b)


def _trainer_before_ppo(cfg, tmp_path):
    """A trainer after one iteration's IDM and reward phases (if any), and the batch PPO will see."""
    import train

    from torchrl_maad.trainers.imitation import _tensor_inputs

    trainer, closers = train.build_trainer(cfg, tmp_path, evaluate=False)
    batch = next(iter(trainer.collector))
    trainer.normalizer.update(batch.get("observation"))
    reg = trainer.regularizer
    if reg is not None:
        reg.idm_trainer.extend(batch)
        reg.idm_trainer.train()
        trainer._regularizer_data = reg.prepare(reg.expert_data)
        trainer._regularizer_columns = _tensor_inputs(reg.loss, trainer._regularizer_data)
    if trainer.reward is not None:
        with torch.no_grad():
            batch = trainer.reward(batch)
    return trainer, batch, closers


def _ppo_update_from(trainer, batch, start, seed=3):
    """``trainer._ppo_update`` from the saved network and optimiser ``start``; its logs and parameters."""
    import copy

    ppo = trainer.ppo
    for part, state in zip((ppo.actor, ppo.critic, ppo.actor_optimizer, ppo.critic_optimizer), copy.deepcopy(start)):
        part.load_state_dict(state)
    torch.manual_seed(seed)
    logs = trainer._ppo_update(batch.clone())
    return logs, [p.detach().clone() for p in [*ppo.actor.parameters(), *ppo.critic.parameters()]]


def _assert_same_update(a, b, atol=1e-5):
    (logs_a, params_a), (logs_b, params_b) = a, b
    assert set(logs_a) == set(logs_b)
    for key in logs_b:
        assert logs_a[key] == pytest.approx(logs_b[key], rel=1e-4, abs=atol), key
    for x, y in zip(params_a, params_b):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=atol)


def test_tensor_paths_give_the_same_ppo_update_as_the_tensordict_paths(tmp_path, hopper_demos, monkeypatch):
    """The trainer's tensor-level minibatches (LeanClipPPOLoss + KL tensor path, one joint actor
    pass) change nothing."""
    import copy

    from torchrl_maad.trainers.imitation import _tensor_inputs

    cfg = compose_cfg(["method=maad-ail", "env=hopper", f"demos={hopper_demos}", f"output_dir={tmp_path}", *TINY])
    trainer, batch, closers = _trainer_before_ppo(cfg, tmp_path)
    try:
        ppo, reg = trainer.ppo, trainer.regularizer
        start = copy.deepcopy([p.state_dict() for p in (ppo.actor, ppo.critic, ppo.actor_optimizer, ppo.critic_optimizer)])
        results = []
        for tensor_path in (True, False):
            ppo.loss.lean_unsupported = None if tensor_path else "forced off"
            trainer._regularizer_columns = _tensor_inputs(reg.loss, trainer._regularizer_data) if tensor_path else None
            assert (trainer._regularizer_columns is not None) == tensor_path
            rows = []
            with monkeypatch.context() as m:
                policy_params = ppo.loss.policy_params
                m.setattr(ppo.loss, "policy_params", lambda obs: rows.append(len(obs)) or policy_params(obs))
                results.append(_ppo_update_from(trainer, batch, start))
            # The tensor path runs agent and expert states through the actor in one pass.
            assert (min(rows, default=0) > cfg.ppo.minibatch_size) == tensor_path
        _assert_same_update(*results, atol=1e-6)
    finally:
        for close in closers:
            close()


@pytest.mark.parametrize("method", ["maad-ail", "ppo"])
def test_compiled_objective_gives_the_eager_update(method, tmp_path, hopper_demos, recwarn):
    """``compile=true`` (the recipes' default) runs PPO (+ KL) through torch.compile: same update."""
    import copy

    cfg = compose_cfg([f"method={method}", "env=hopper", f"demos={hopper_demos}", f"output_dir={tmp_path}", *TINY,
                       "ppo.epochs=2", "compile=true"])
    trainer, batch, closers = _trainer_before_ppo(cfg, tmp_path)
    try:
        ppo = trainer.ppo
        start = copy.deepcopy([p.state_dict() for p in (ppo.actor, ppo.critic, ppo.actor_optimizer, ppo.critic_optimizer)])
        compiled = _ppo_update_from(trainer, batch, start)
        assert trainer._compiled_objective not in (None, False)  # compiled, no fallback
        assert not [w for w in recwarn if "torch.compile failed" in str(w.message)]
        trainer.config.compile = False
        _assert_same_update(compiled, _ppo_update_from(trainer, batch, start))
    finally:
        for close in closers:
            close()


def test_maad_ail_runs_end_to_end_compiled(tmp_path, hopper_demos, recwarn):
    """The recipes' default ``compile=true`` through ``train.run`` (the rest of the suite runs eagerly)."""
    final = run_recipe("maad-ail", tmp_path, hopper_demos, extra=["compile=true"])
    assert final["frames"] >= 256 and torch.isfinite(torch.tensor(final["final/return_mean_action"]))
    assert not [w for w in recwarn if "torch.compile failed" in str(w.message)]


def test_a_failed_compilation_falls_back_to_eager_with_a_warning(tmp_path, hopper_demos, monkeypatch):
    import copy

    def broken_compile(fn, **kwargs):
        def call(*args):
            raise RuntimeError("no C++ compiler found")
        return call

    cfg = compose_cfg(["method=maad-ail", "env=hopper", f"demos={hopper_demos}", f"output_dir={tmp_path}", *TINY,
                       "compile=true"])
    trainer, batch, closers = _trainer_before_ppo(cfg, tmp_path)
    try:
        ppo = trainer.ppo
        start = copy.deepcopy([p.state_dict() for p in (ppo.actor, ppo.critic, ppo.actor_optimizer, ppo.critic_optimizer)])
        monkeypatch.setattr(torch, "compile", broken_compile)
        with pytest.warns(UserWarning, match="no C\\+\\+ compiler found"):
            fallback = _ppo_update_from(trainer, batch, start)
        assert trainer._compiled_objective is False
        trainer.config.compile = False
        _assert_same_update(fallback, _ppo_update_from(trainer, batch, start))
    finally:
        for close in closers:
            close()


@pytest.mark.parametrize("recompute, calls", [(True, 3), (False, 1)])
def test_advantage_is_recomputed_per_epoch_or_once(recompute, calls, tmp_path, hopper_demos):
    import train

    cfg = compose_cfg(["method=ppo", "env=hopper", f"demos={hopper_demos}", f"output_dir={tmp_path}", *TINY,
                       "ppo.epochs=3", f"ppo.recompute_advantage={recompute}"])
    trainer, closers = train.build_trainer(cfg, tmp_path, evaluate=False)
    try:
        batch = next(iter(trainer.collector))
        gae, seen = trainer.ppo.advantage, []
        trainer.ppo.advantage = lambda td: (seen.append(1), gae(td))[1]
        logs = trainer._ppo_update(batch)
        assert len(seen) == calls and all(math.isfinite(v) for v in logs.values())
    finally:
        for close in closers:
            close()


@pytest.mark.parametrize("signum", ["SIGTERM", "SIGINT"])
def test_a_signal_leaves_a_checkpoint(signum, tmp_path, hopper_demos):
    """``kill`` or SIGINT (ignored by default in background jobs) writes the checkpoint on the way out."""
    import signal
    import time

    from torchrl_maad.trainers import checkpoint as ckpt

    run_dir = tmp_path / "run"
    args = [sys.executable, str(RECIPES / "train.py"), "method=ppo", "env=hopper", f"output_dir={run_dir}",
            *[o for o in TINY if not o.startswith(("collector.total_frames", "checkpoint.every_frames"))],
            "collector.total_frames=1_000_000", "checkpoint.every_frames=100_000_000"]
    # Started as a shell starts a background job: SIGINT ignored.
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        deadline, evals = time.time() + 120, run_dir / "eval.csv"
        while time.time() < deadline and not (evals.exists() and len(evals.read_text().splitlines()) >= 3):
            time.sleep(0.2)  # the header, the evaluation at 0 frames and the one at 128
        assert not (run_dir / "checkpoint.pt").exists()  # no periodic checkpoint in this budget
        proc.send_signal(getattr(signal, signum))
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130
    assert f"stopped by signal {signum}; continue with resume={run_dir}" in err.decode()
    assert ckpt.load(run_dir / "checkpoint.pt")["frames"] >= 128


def test_request_stop_stops_after_the_iteration_with_a_checkpoint(tmp_path, hopper_demos, monkeypatch):
    """What the recipes' signal handler calls: the run ends between iterations, its state saved."""
    import train

    from torchrl_maad.trainers import checkpoint as ckpt

    cfg = compose_cfg(["method=maad-ail", "env=hopper", f"demos={hopper_demos}", f"output_dir={tmp_path}", *TINY,
                       "collector.total_frames=100_000", "checkpoint.every_frames=100_000_000"])
    trainer, closers = train.build_trainer(cfg, tmp_path, evaluate=False)
    iteration = trainer._iteration

    def iterate_then_ask_to_stop(batch):
        logs = iteration(batch)
        trainer.request_stop("stopped by test")  # as a signal landing mid-iteration would
        return logs

    monkeypatch.setattr(trainer, "_iteration", iterate_then_ask_to_stop)
    try:
        with pytest.raises(KeyboardInterrupt, match="stopped by test"):
            trainer.train()
    finally:
        for close in closers:
            close()
    assert trainer.iteration == 1 and trainer.stop_requested
    assert ckpt.load(tmp_path / "checkpoint.pt")["frames"] == cfg.collector.frames_per_batch


def test_a_run_puts_the_signal_handlers_back(tmp_path, hopper_demos):
    import signal

    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    run_recipe("ppo", tmp_path, hopper_demos)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


def test_env_kwargs_reach_every_env_and_must_match_the_demos(tmp_path, hopper_demos):
    import builders

    humanoid = compose_cfg(["env=humanoid", "method=ppo"])
    env = builders.make_recipe_env(humanoid)
    try:
        assert env.observation_spec["observation"].shape[-1] == 45  # qpos (22) + qvel (23): the state
    finally:
        env.close()
    assert compose_cfg(["env=hopper"]).env.kwargs == {}
    # Demos recorded without kwargs do not fit a run whose env was made with some, and the error says so.
    cfg = compose_cfg(["env=hopper", f"demos={hopper_demos}", "+env.kwargs.terminate_when_unhealthy=false"])
    probe = builders.make_recipe_env(cfg)
    try:
        with pytest.raises(ValueError, match="env kwargs .*terminate_when_unhealthy"):
            builders.load_expert_demos(cfg, probe)
    finally:
        probe.close()
    cfg_plain = compose_cfg(["env=hopper", f"demos={hopper_demos}"])
    assert builders.load_expert_demos(cfg_plain, probe).metadata.env_kwargs == {}


def test_init_policy_starts_from_an_exported_expert(tmp_path, hopper_demos):
    import builders
    import train

    from torchrl_maad.trainers import checkpoint as ckpt

    cfg = compose_cfg(["method=ppo", "env=hopper", f"output_dir={tmp_path}", *TINY])
    probe = builders.make_recipe_env(cfg)
    obs_dim, act_dim = builders.env_dims(probe)
    probe.close()
    torch.manual_seed(123)
    normalizer, actor, _ = builders.build_networks(cfg, obs_dim, act_dim, "cpu")
    normalizer.update(torch.randn(50, obs_dim) * 4 + 2)
    exported = ckpt.save_atomic({"env_id": "Hopper-v5", "policy": OmegaConf.to_container(cfg.policy),
                                 "actor": actor.state_dict(), "normalizer": normalizer.state_dict()},
                                tmp_path / "expert.pt")
    cfg = compose_cfg(["method=ppo", "env=hopper", f"output_dir={tmp_path}", f"init_policy={exported}", *TINY])
    trainer, closers = train.build_trainer(cfg, tmp_path, evaluate=False)
    try:
        for ours, theirs in zip(trainer.ppo.actor.state_dict().values(), actor.state_dict().values()):
            torch.testing.assert_close(ours, theirs)
        torch.testing.assert_close(trainer.normalizer.state_dict()["mean"], normalizer.state_dict()["mean"])
    finally:
        for close in closers:
            close()
    wider = compose_cfg(["method=ppo", "env=hopper", f"init_policy={exported}", "policy.num_cells=[32,32]"])
    with pytest.raises(ValueError, match="set policy"):
        builders.init_policy(wider, actor, normalizer)
    other_env = compose_cfg(["method=ppo", "env=halfcheetah", f"init_policy={exported}", "policy.num_cells=[128,128]"])
    probe = builders.make_recipe_env(other_env)
    cheetah_norm, cheetah_actor, _ = builders.build_networks(other_env, *builders.env_dims(probe), "cpu")
    probe.close()
    with pytest.raises(ValueError, match="does not fit HalfCheetah-v5"):
        builders.init_policy(other_env, cheetah_actor, cheetah_norm)
    with pytest.raises(ValueError, match="method=sac"):
        train.build_trainer(compose_cfg(["method=sac", "env=hopper", f"init_policy={exported}"]), tmp_path)


@pytest.mark.parametrize(
    "method, num_envs",
    [("maad-ail", 32), ("gaifo", 32), ("gail-bc", 32), ("maad-tm", 16), ("tmo", 16), ("maad-ot", 16), ("oto", 16),
     ("ppo", 8)],
)
@pytest.mark.parametrize("env", ["hopper", "walker-walk"])
def test_default_env_counts(method, num_envs, env):
    """32 envs (benchmarks/learning_check_5seeds.md), 16 for whole-episode rewards, 8 for the experts."""
    assert compose_cfg([f"method={method}", f"env={env}"]).collector.num_envs == num_envs
