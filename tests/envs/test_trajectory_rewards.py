"""Whole-episode rewards: the shared episode mechanism, trajectory matching and optimal transport."""
from __future__ import annotations

import io
import warnings

import numpy as np
import ot
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import Compose, DoubleToFloat, GymEnv, InitTracker, StepCounter, TransformedEnv
from torchrl.modules import RandomPolicy
from torchrl.objectives.value import GAE

from torchrl_maad.data.demos import ExpertDemos
from torchrl_maad.envs.transforms._episodes import EpisodeRewardTransform
from torchrl_maad.envs.transforms._optimal_transport import OptimalTransportRewardTransform
from torchrl_maad.envs.transforms._trajectory_matching import TrajectoryMatchingRewardTransform
from torchrl_maad.modules.normalizer import RunningObservationNorm

REWARD = ("next", "imitation_reward")


# ---------------------------------------------------------------------- synthetic data
def stream(lengths, *, obs_dim=3, first_traj=0, seed=0):
    """Consecutive episodes of one env, as a collector would record them ([sum(lengths)])."""
    g = torch.Generator().manual_seed(seed)
    parts = []
    for k, length in enumerate(lengths):
        s = torch.randn(length + 1, obs_dim, generator=g)
        done = torch.zeros(length, 1, dtype=torch.bool)
        done[-1] = True
        steps = torch.arange(length).unsqueeze(-1)
        parts.append(
            TensorDict(
                {
                    "observation": s[:-1],
                    "step_count": steps,
                    "collector": {"traj_ids": torch.full((length,), first_traj + k)},
                    "next": {
                        "observation": s[1:],
                        "done": done,
                        "terminated": done.clone() if k % 2 == 0 else torch.zeros_like(done),
                        "truncated": torch.zeros_like(done) if k % 2 == 0 else done.clone(),
                        "reward": torch.randn(length, 1, generator=g),
                        "step_count": steps + 1,
                    },
                },
                [length],
            )
        )
    return torch.cat(parts)


def random_demos(lengths, obs_dim=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(length, obs_dim, generator=g) for length in lengths]


def traj_ids(td):
    return td["collector", "traj_ids"]


def episodes_of(td):
    """Split a flat output into its episodes (at the done flags)."""
    ends = (td["next", "done"].squeeze(-1).nonzero().squeeze(-1) + 1).tolist()
    return [td[a:b] for a, b in zip([0, *ends[:-1]], ends)]


def alone(make, episode):
    """Rewards of one complete episode computed by a fresh transform, in one piece."""
    return make().inv(episode)[REWARD]


# ---------------------------------------------------------------------- trajectory matching
def test_tm_alignment_after_early_termination():
    demo = torch.arange(10.0).unsqueeze(-1).expand(10, 2).contiguous()  # expert state t = (t, t)
    batch = stream([4, 6], obs_dim=2)
    # the second episode reproduces the demo from its first step: rewards 0 only if it is
    # compared with expert step 0 (its step count), not with step 4 (its row in the batch)
    batch["next", "observation"][4:] = demo[:6]
    t = TrajectoryMatchingRewardTransform([demo], scale=1.0)
    out = t.inv(batch)
    assert out.batch_size == (10,) and t.num_pending_frames == 0
    assert torch.equal(out[REWARD][4:], torch.zeros(6, 1))
    expected = -(batch["next", "observation"][:4] - demo[:4]).norm(dim=-1, keepdim=True)
    torch.testing.assert_close(out[REWARD][:4], expected)


def test_tm_episode_split_across_batches():
    norm = RunningObservationNorm(3)
    norm.update(torch.randn(500, 3) * 2 + 1)
    data = stream([5, 12, 7])
    make = lambda: TrajectoryMatchingRewardTransform(random_demos([9, 20]), normalizer=norm)  # noqa: E731
    t = make()
    first = t.inv(data[:10])
    assert first.batch_size == (5,) and (traj_ids(first) == 0).all()  # only the complete one
    assert t.num_pending_frames == 5
    second = t.inv(data[10:20])
    assert second.batch_size == (12,) and (traj_ids(second) == 1).all()
    assert torch.equal(second["observation"], data[5:17]["observation"])
    torch.testing.assert_close(second[REWARD], alone(make, data[5:17]), rtol=0, atol=0)
    assert t.num_pending_frames == 3


@pytest.mark.parametrize("kind", ["tm", "ot"])
def test_vectorised_rows_with_different_boundaries(kind):
    rows = [[7, 9, 14], [3, 3, 3, 3, 3, 3, 12], [25, 5]]
    streams = [stream(lengths, first_traj=100 * i, seed=i) for i, lengths in enumerate(rows)]
    data = torch.stack([s[:30] for s in streams])  # [3, 30]
    data.names = [None, "time"]
    demos = random_demos([15, 30])
    cls = TrajectoryMatchingRewardTransform if kind == "tm" else OptimalTransportRewardTransform
    make = lambda: cls(demos)  # noqa: E731
    t = make()
    emitted = [t.inv(data[:, :12]), t.inv(data[:, 12:])]
    # first batch: row 0 ends 7, row 1 ends 3, 6, 9, 12; second: row 0 ends 16 and 30,
    # row 1 ends 15, 18 and 30, row 2 ends 25 and 30
    ids = [sorted(set(traj_ids(out).tolist())) for out in emitted]
    assert ids == [[0, 100, 101, 102, 103], [1, 2, 104, 105, 106, 200, 201]]
    assert t.num_pending_frames == 0
    for out in emitted:
        for episode in episodes_of(out):
            row, k = divmod(int(traj_ids(episode)[0]), 100)
            start = sum(rows[row][:k])
            original = streams[row][start : start + rows[row][k]]
            assert torch.equal(episode["observation"], original["observation"])
            torch.testing.assert_close(episode[REWARD], alone(make, episode), rtol=0, atol=1e-6)


def brute_force_tm(episode_states, steps, demos, scale):
    best_total, best = -float("inf"), None
    for index, demo in enumerate(demos):
        reward = torch.stack(
            [-scale * (x - demo[min(int(s), len(demo) - 1)]).norm() for x, s in zip(episode_states, steps)]
        )
        if reward.sum() > best_total:
            best_total, best = reward.sum(), (index, reward)
    return best


def test_tm_best_demo_matches_brute_force():
    lengths = [6, 25, 13, 40]
    data = stream(lengths, seed=3)
    demos = random_demos([8, 30, 17, 3, 22], seed=4)
    feature = nn.Sequential(nn.Linear(3, 5), nn.Tanh())
    t = TrajectoryMatchingRewardTransform(demos, feature_module=feature, scale=7.0)
    out = t.inv(data)
    matched = t.last_info["matched_demo"].tolist()
    with torch.no_grad():
        for k, episode in enumerate(episodes_of(out)):
            states, steps = feature(episode["next", "observation"]), episode["step_count"].squeeze(-1)
            index, reward = brute_force_tm(states, steps, [feature(d) for d in demos], 7.0)
            assert matched[k] == index
            torch.testing.assert_close(episode[REWARD].squeeze(-1), reward)
    assert len(set(matched)) > 1  # the selection is exercised, not constant
    totals = t.last_info["demo_returns"]
    returns = t.last_info["episode_returns"].double()
    torch.testing.assert_close(totals.max(-1).values, returns, rtol=1e-5, atol=1e-4)


def test_tm_beyond_expert_length_uses_last_state():
    demo = torch.tensor([[0.0], [1.0], [2.0]])
    data = stream([6], obs_dim=1)
    data["next", "observation"][:] = 2.0  # equal to the demo's last state from step 2 on
    out = TrajectoryMatchingRewardTransform([demo], scale=1.0).inv(data)
    assert out[REWARD].squeeze(-1).tolist() == [-2.0, -1.0, 0.0, 0.0, 0.0, 0.0]


def test_tm_reads_the_chosen_state_key_from_expert_demos():
    def episode(length, seed):
        td = stream([length], seed=seed).select("observation", ("next", "observation"), ("next", "reward"))
        td["action"] = torch.zeros(length, 2)
        td["next", "terminated"] = torch.zeros(length, 1, dtype=torch.bool)
        td["next", "truncated"] = torch.arange(length).eq(length - 1).unsqueeze(-1)
        return td

    expert = [episode(10, 5), episode(4, 6)]
    demos = ExpertDemos.from_episodes(expert, env_id="toy", suite="gymnasium")
    data = stream([8], seed=7)
    for key in [("next", "observation"), "observation"]:
        out = TrajectoryMatchingRewardTransform(demos, observation_key=key, scale=1.0).inv(data)
        tensors = [e[key] for e in expert]
        ref = TrajectoryMatchingRewardTransform(tensors, observation_key=key, scale=1.0).inv(data)
        assert torch.equal(out[REWARD], ref[REWARD])
    default = TrajectoryMatchingRewardTransform(demos, scale=1.0).inv(data)
    next_states = [e["next", "observation"] for e in expert]
    expected = brute_force_tm(data["next", "observation"], range(8), next_states, 1.0)
    torch.testing.assert_close(default[REWARD].squeeze(-1), expected[1])


# ---------------------------------------------------------------------- real MuJoCo data
def hopper(seed):
    env = TransformedEnv(GymEnv("Hopper-v5"), Compose(DoubleToFloat(), StepCounter(), InitTracker()))
    env.set_seed(seed)
    return env


@pytest.fixture(scope="module")
def hopper_demos():
    torch.manual_seed(1)
    env = hopper(seed=1)
    try:
        policy = RandomPolicy(env.action_spec)
        episodes = [env.rollout(1000, policy, break_when_any_done=True) for _ in range(3)]
    finally:
        env.close()
    return ExpertDemos.from_episodes(episodes, env_id="Hopper-v5", suite="gymnasium")


@pytest.fixture(scope="module")
def hopper_batch():
    env = hopper(seed=0)
    collector = Collector(env, RandomPolicy(env.action_spec), frames_per_batch=300, total_frames=300)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    return batch


def pot_rewards(agent, demos, scale):
    """Reference: POT's sinkhorn (float64, eps 0.01, 100 iterations) and the best demo."""
    best = None
    x = agent.double().numpy()
    for demo in demos:
        y = demo.double().numpy()
        cost = ot.dist(x, y, metric="cosine")
        a, b = np.full(len(x), 1 / len(x)), np.full(len(y), 1 / len(y))
        plan = ot.sinkhorn(a, b, cost, 0.01, numItermax=100, stopThr=0, warn=False)
        reward = -scale * (plan * cost).sum(-1)
        if best is None or reward.sum() > best.sum():
            best = reward
    return torch.from_numpy(best)


def test_ot_matches_pot_on_hopper(hopper_batch, hopper_demos):
    norm = RunningObservationNorm(11)
    norm.update(torch.cat([ep["observation"] for ep in hopper_demos.episodes()]))
    t = OptimalTransportRewardTransform(hopper_demos, normalizer=norm)
    out = t.inv(hopper_batch)
    episodes = episodes_of(out)
    assert len(episodes) >= 3 and len(set(len(e) for e in episodes)) > 1
    assert len(set(hopper_demos.metadata.episode_lengths)) > 1
    demo_feats = [norm(ep["next", "observation"]) for ep in hopper_demos.episodes()]
    for episode in episodes:
        expected = pot_rewards(norm(episode["next", "observation"]), demo_feats, scale=20.0)
        torch.testing.assert_close(episode[REWARD].squeeze(-1).double(), expected, rtol=0, atol=1e-6)
    via_pot = OptimalTransportRewardTransform(hopper_demos, normalizer=norm, backend="pot").inv(hopper_batch)
    torch.testing.assert_close(via_pot[REWARD], out[REWARD], rtol=0, atol=1e-6)


def test_ot_groups_episodes_by_length_within_the_memory_bound():
    t = OptimalTransportRewardTransform(random_demos([10]), max_batch_bytes=3 * 8 * 10 * 30 * 2)
    groups = t._groups([30, 7, 30, 7, 30, 12, 7], num_demos=1, demo_length=10)
    assert groups == [[0, 2], [4], [5], [1, 3, 6]]  # at most two 30-step problems per call


# ---------------------------------------------------------------------- scale and checkpoints
def test_auto_scale_freezes_after_first_batch():
    data = stream([5, 12, 7, 9, 4], seed=2)
    t = OptimalTransportRewardTransform(random_demos([10, 20]), auto_scale=50.0)
    first = t.inv(data[:20])
    scale = float(t.scale)
    assert bool(t.scale_frozen) and scale != 20.0
    assert t.last_info["episode_returns"].abs().mean().item() == pytest.approx(50.0, rel=1e-5)
    t.inv(data[20:])
    assert float(t.scale) == scale
    assert first.batch_size == (17,)


def test_auto_scale_waits_for_a_batch_with_episodes():
    t = TrajectoryMatchingRewardTransform(random_demos([10]), auto_scale=5.0)
    data = stream([30])
    assert t.inv(data[:10]).batch_size == (0,)
    assert not bool(t.scale_frozen)
    t.inv(data[10:])
    assert bool(t.scale_frozen)


@pytest.mark.parametrize("kind", ["tm", "ot"])
def test_state_dict_round_trip_keeps_tails_and_scale(kind):
    rows = torch.stack([stream([13, 8], seed=0)[:20], stream([4, 19], first_traj=10, seed=1)[:20]])
    cls = TrajectoryMatchingRewardTransform if kind == "tm" else OptimalTransportRewardTransform
    make = lambda: cls(random_demos([10, 6]), auto_scale=3.0)  # noqa: E731
    t = make()
    t.inv(rows[:, :10])
    assert t.num_pending_frames > 0 and bool(t.scale_frozen)
    buffer = io.BytesIO()
    torch.save(t.state_dict(), buffer)
    buffer.seek(0)
    restored = make()
    restored.load_state_dict(torch.load(buffer, weights_only=True))
    assert restored.num_pending_frames == t.num_pending_frames
    assert float(restored.scale) == float(t.scale) and bool(restored.scale_frozen)
    a, b = t.inv(rows[:, 10:]), restored.inv(rows[:, 10:])
    assert a.batch_size == b.batch_size and a.batch_size[0] > 0
    assert torch.equal(a[REWARD], b[REWARD]) and torch.equal(a["observation"], b["observation"])


def test_stale_tail_is_dropped_with_a_warning():
    t = TrajectoryMatchingRewardTransform(random_demos([10]))
    t.inv(stream([15])[:10])
    assert t.num_pending_frames == 10
    with pytest.warns(UserWarning, match="not continued"):
        out = t.inv(stream([6], first_traj=7, seed=9))  # a reset collector: new trajectory
    assert out.batch_size == (6,) and t.num_pending_frames == 0


def test_max_episode_steps_raises():
    t = TrajectoryMatchingRewardTransform(random_demos([10]), max_episode_steps=15)
    data = stream([40])
    t.inv(data[:10])
    with pytest.raises(ValueError, match="max_episode_steps"):
        t.inv(data[10:20])


# ---------------------------------------------------------------------- GAE, env guard, chunk mode
def test_gae_on_flat_episodes_equals_gae_per_episode():
    t = TrajectoryMatchingRewardTransform(random_demos([10, 30]))
    out = t.inv(stream([5, 12, 7, 20, 1, 9], seed=5))
    value = TensorDictModule(nn.Linear(3, 1), in_keys=["observation"], out_keys=["state_value"])
    gae = GAE(gamma=0.9, lmbda=0.8, value_network=value)
    gae.set_keys(reward="imitation_reward")
    with torch.no_grad():
        flat = gae(out.clone())["advantage"]
        per_episode = torch.cat([gae(ep.clone())["advantage"] for ep in episodes_of(out)])
    assert out["next", "truncated"].any() and out["next", "terminated"].any()
    torch.testing.assert_close(flat, per_episode)


def test_putting_the_transform_on_an_env_raises():
    t = TrajectoryMatchingRewardTransform(random_demos([10]))
    base = GymEnv("Hopper-v5")
    try:
        with pytest.raises(ValueError, match="postproc=transform.inv"):
            TransformedEnv(base, t)
        with pytest.raises(ValueError, match="cannot be put in an env"):
            TransformedEnv(base, Compose(DoubleToFloat(), t.clone()))
    finally:
        base.close()
    with pytest.raises(ValueError, match="cannot be put in an env"):
        t._call(TensorDict({}, []))
    data = stream([4])
    assert t(data) is data  # forward is the identity: postproc must be t.inv


def test_chunk_mode_reproduces_per_row_computation():
    data = torch.stack([stream([4, 9, 20], seed=0)[:15], stream([15], seed=1)])  # [2, 15]
    demos = random_demos([15, 20], seed=2)
    tm = TrajectoryMatchingRewardTransform(demos, mode="chunk", scale=2.0)
    out = tm.inv(data)
    assert out.batch_size == (2, 15) and tm.num_pending_frames == 0
    for row in range(2):
        _, expected = brute_force_tm(data[row]["next", "observation"], range(15), demos, 2.0)
        torch.testing.assert_close(out[REWARD][row].squeeze(-1), expected)
    ot_t = OptimalTransportRewardTransform(demos, mode="chunk", backend="pot")
    out = ot_t.inv(data)
    for row in range(2):
        expected = pot_rewards(data[row]["next", "observation"], demos, scale=20.0)
        torch.testing.assert_close(out[REWARD][row].squeeze(-1).double(), expected, rtol=0, atol=1e-6)


# ---------------------------------------------------------------------- end to end
def test_collector_yields_complete_episodes_only(hopper_demos):
    env = hopper(seed=3)
    t = OptimalTransportRewardTransform(hopper_demos)
    collector = Collector(
        env, RandomPolicy(env.action_spec), frames_per_batch=200, total_frames=800, postproc=t.inv
    )
    emitted, seen = 0, set()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            batches = list(collector)
        assert not [w for w in caught if "not continued" in str(w.message)]
        for batch in batches:
            emitted += len(batch)
            if len(batch) == 0:
                continue
            assert batch["next", "done"][-1].all() and torch.isfinite(batch[REWARD]).all()
            for episode in episodes_of(batch):
                ids = traj_ids(episode)
                assert (ids == ids[0]).all() and int(ids[0]) not in seen
                seen.add(int(ids[0]))
                assert episode["step_count"].squeeze(-1).tolist() == list(range(len(episode)))
            assert sum(len(e) for e in episodes_of(batch)) == len(batch)
    finally:
        collector.shutdown()
    assert emitted > 0 and emitted + t.num_pending_frames == 800
    # frames were delayed across batches, and every episode still starts at step 0
    assert len(seen) > 4 and any(len(batch) not in (0, 200) for batch in batches)


def test_base_class_validation():
    with pytest.raises(ValueError, match="mode"):
        EpisodeRewardTransform(mode="rows")
    with pytest.raises(ValueError, match="scale"):
        EpisodeRewardTransform(scale=0.0)
    with pytest.raises(ValueError, match="metric"):
        OptimalTransportRewardTransform(random_demos([3]), metric="l1")
    with pytest.raises(ValueError, match="demo 1"):
        TrajectoryMatchingRewardTransform([torch.randn(3, 2), torch.randn(3, 4)])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(KeyError, match="done"):
            no_done = TensorDict({"observation": torch.zeros(4, 3)}, [4])
            TrajectoryMatchingRewardTransform(random_demos([3])).inv(no_done)


def test_tm_episode_seen_from_its_middle_uses_the_step_counter():
    demo = torch.arange(20.0).unsqueeze(-1)
    data = stream([12], obs_dim=1)[5:]  # the transform starts while the episode is at step 5
    data["next", "observation"][:] = demo[5:12]
    out = TrajectoryMatchingRewardTransform([demo], scale=1.0).inv(data)
    assert out.batch_size == (7,) and torch.equal(out[REWARD], torch.zeros(7, 1))
