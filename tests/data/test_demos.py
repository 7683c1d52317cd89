import json
import zipfile

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_maad.data import DemoFormatError, ExpertDemos, load_demos


def toy_episode(T, obs_dim=3, act_dim=2, terminated=False):
    s = torch.randn(T + 1, obs_dim)
    done = torch.arange(T).eq(T - 1).unsqueeze(-1)
    return TensorDict(
        {
            "observation": s[:-1].clone(),
            "action": torch.randn(T, act_dim),
            "next": {
                "observation": s[1:],
                "reward": torch.rand(T, 1),
                "terminated": done & terminated,
                "truncated": done & (not terminated),
            },
        },
        [T],
    )


@pytest.fixture
def demos():
    episodes = [toy_episode(30), toy_episode(12, terminated=True), toy_episode(25)]
    return ExpertDemos.from_episodes(
        episodes, env_id="toy-v0", suite="gymnasium", random_returns=[1.0, 2.0, 3.0], seed=7,
        extra={"dropped_episodes": 0},
    ), episodes


def test_roundtrip_preserves_every_field(tmp_path, demos):
    demos, episodes = demos
    path = demos.save(tmp_path / "toy")
    assert path.suffix == ".npz" and path.exists()
    loaded = load_demos(path)
    full = loaded.with_actions()
    expected = torch.cat(episodes)
    for key in ["observation", "action", ("next", "observation"), ("next", "reward")]:
        torch.testing.assert_close(full[key], expected[key])
    torch.testing.assert_close(full["next", "done"], expected["next", "terminated"] | expected["next", "truncated"])
    torch.testing.assert_close(full["episode"], torch.tensor([0] * 30 + [1] * 12 + [2] * 25))
    torch.testing.assert_close(full["step"], torch.cat([torch.arange(30), torch.arange(12), torch.arange(25)]))
    m = loaded.metadata
    assert (m.env_id, m.suite, m.seed, m.episode_lengths) == ("toy-v0", "gymnasium", 7, [30, 12, 25])
    assert m.observation_shape == [3] and m.action_shape == [2]
    returns = [float(e["next", "reward"].sum()) for e in episodes]
    assert m.expert_return_mean == pytest.approx(np.mean(returns), rel=1e-5)
    assert m.expert_return_std == pytest.approx(np.std(returns), rel=1e-5)
    assert (m.random_return_mean, m.random_episodes) == (pytest.approx(2.0), 3)
    assert m.library_version and m.created and m.extra == {"dropped_episodes": 0}
    torch.testing.assert_close(loaded.episode_returns(), torch.tensor(returns))


def test_observation_only_views_hide_actions_and_rewards(demos):
    demos, _ = demos
    for view in [demos.observations(), *demos.episodes(), demos.subsample(every=5)]:
        keys = set(view.keys(include_nested=True, leaves_only=True))
        assert "action" not in keys and ("next", "reward") not in keys
        assert ("next", "observation") in keys
    assert "action" in demos.with_actions().keys()
    assert "action" in demos.episodes(with_actions=True)[0].keys()


def test_per_episode_access(demos):
    demos, episodes = demos
    split = demos.episodes()
    assert [e.numel() for e in split] == [30, 12, 25]
    torch.testing.assert_close(split[1]["observation"], episodes[1]["observation"])
    assert split[1]["step"][0] == 0 and bool(split[1]["next", "terminated"][-1])


def test_subsampling_every_20_with_a_random_offset_per_episode():
    episodes = [toy_episode(1000) for _ in range(16)]
    demos = ExpertDemos.from_episodes(episodes, env_id="toy-v0", suite="gymnasium")
    sub = demos.subsample(every=20, generator=torch.Generator().manual_seed(0))
    assert sub.numel() == 800  # 50 per 1000-step episode, as in the paper
    offsets = []
    for e in range(16):
        steps = sub["step"][sub["episode"] == e]
        assert len(steps) == 50 and torch.all(steps.diff() == 20)
        offsets.append(int(steps[0]))
    assert len(set(offsets)) > 1 and all(0 <= o < 20 for o in offsets)
    # The subsampled next states are the true successors.
    full = demos.observations()
    index = sub["episode"] * 1000 + sub["step"]
    torch.testing.assert_close(sub["next", "observation"], full["next", "observation"][index])


def test_short_episode_subsampling_keeps_at_least_one_transition():
    demos = ExpertDemos.from_episodes([toy_episode(5), toy_episode(40)], env_id="t", suite="gymnasium")
    sub = demos.subsample(every=20)
    assert (sub["episode"] == 0).sum() == 1


def test_real_env_rollout_roundtrip_and_env_check(tmp_path):
    from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv

    env = TransformedEnv(GymEnv("Hopper-v5"), DoubleToFloat())
    other = GymEnv("HalfCheetah-v5")
    try:
        env.set_seed(0)
        episodes = []
        for _ in range(2):
            rollout = env.rollout(60, break_when_any_done=True)
            episodes.append(rollout)
        demos = ExpertDemos.from_episodes(episodes, env_id="Hopper-v5", suite="gymnasium")
        loaded = load_demos(demos.save(tmp_path / "hopper.npz"), env=env)
        torch.testing.assert_close(loaded.observations()["next", "observation"], torch.cat(episodes)["next", "observation"])
        with pytest.raises(DemoFormatError, match=r"hopper\.npz.*'observation'.*HalfCheetah|hopper\.npz.*'observation'"):
            load_demos(tmp_path / "hopper.npz", env=other)
    finally:
        env.close()
        other.close()


def test_from_episodes_rejects_non_contiguous_episodes():
    ep = toy_episode(10)
    ep["next", "observation"][3] += 1.0
    with pytest.raises(DemoFormatError, match="observation"):
        ExpertDemos.from_episodes([ep], env_id="t", suite="gymnasium")
    with pytest.raises(DemoFormatError, match="no episodes"):
        ExpertDemos.from_episodes([], env_id="t", suite="gymnasium")


# ----------------------------------------------------------------------------- bad files
def rewrite(path, mutate):
    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    mutate(arrays)
    np.savez_compressed(path, **arrays)


def meta(arrays, **changes):
    record = json.loads(str(arrays["__metadata__"]))
    record.update(changes)
    arrays["__metadata__"] = np.array(json.dumps(record))


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda a: a.pop("action"), "action"),
        (lambda a: a.pop("next.terminated"), "next.terminated"),
        (lambda a: a.pop("__metadata__"), "__metadata__"),
        (lambda a: a.__setitem__("action", a["action"][:, :1]), "action"),
        (lambda a: a.__setitem__("observation", a["observation"][:-1]), "rows"),
        (lambda a: a["observation"].__setitem__((4, 0), np.nan), "observation"),
        (lambda a: a["action"].__setitem__((2, 1), np.inf), "action"),
        (lambda a: a["next.reward"].__setitem__((0, 0), np.nan), "next.reward"),
        (lambda a: a["final_observation"].__setitem__((0, 0), np.nan), "next.observation"),
        (lambda a: a.__setitem__("final_observation", a["final_observation"][:1]), "final_observation"),
        (lambda a: a["step"].__setitem__(3, 99), "step"),
        (lambda a: a["episode"].__setitem__(0, 2), "episode"),
        (lambda a: meta(a, episode_lengths=[30, 12, 20]), "episode_lengths"),
        (lambda a: meta(a, version=99), "version"),
        (lambda a: meta(a, format="other"), "__metadata__"),
        (lambda a: meta(a, surprise=1), "__metadata__"),
        (lambda a: meta(a, observation_shape=[4]), "observation"),
    ],
)
def test_bad_files_get_clear_errors(tmp_path, demos, mutate, field):
    demos, _ = demos
    path = demos.save(tmp_path / "bad.npz")
    rewrite(path, mutate)
    with pytest.raises(DemoFormatError) as info:
        load_demos(path)
    message = str(info.value)
    assert str(path) in message and field in message, message


def test_empty_file(tmp_path, demos):
    demos, _ = demos
    path = demos.save(tmp_path / "empty.npz")

    def empty(a):
        for k in list(a):
            if k != "__metadata__":
                a[k] = a[k][:0]
        meta(a, episode_lengths=[])

    rewrite(path, empty)
    with pytest.raises(DemoFormatError, match=r"empty\.npz.*empty"):
        load_demos(path)


def test_missing_and_corrupt_files(tmp_path):
    with pytest.raises(DemoFormatError, match="no such demo file"):
        load_demos(tmp_path / "nope.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(DemoFormatError, match=r"junk\.npz: not a demo archive"):
        load_demos(junk)


def test_files_are_float32_and_compressed(tmp_path):
    demos = ExpertDemos.from_episodes([toy_episode(1000, obs_dim=11, act_dim=3)], env_id="t", suite="gymnasium")
    path = demos.save(tmp_path / "c.npz")
    with zipfile.ZipFile(path) as z:
        assert all(i.compress_type == zipfile.ZIP_DEFLATED for i in z.infolist())
    with np.load(path) as f:
        assert f["observation"].dtype == np.float32 and f["action"].dtype == np.float32
        assert "next.observation" not in f.files
    # 1000 x 11 float32 states (+ actions) stored once: well under the 2 x 44 kB of a naive layout.
    assert path.stat().st_size < 70_000



def test_env_kwargs_roundtrip_and_older_files_read_as_empty(tmp_path, demos):
    demos, episodes = demos
    kw = {"include_cfrc_ext_in_observation": False}
    with_kwargs = ExpertDemos.from_episodes(episodes, env_id="toy-v0", suite="gymnasium", env_kwargs=kw)
    assert load_demos(with_kwargs.save(tmp_path / "kw.npz")).metadata.env_kwargs == kw
    assert demos.metadata.env_kwargs == {}

    def drop_env_kwargs(arrays):  # a file written before the entry existed
        record = json.loads(str(arrays["__metadata__"]))
        del record["env_kwargs"]
        arrays["__metadata__"] = np.array(json.dumps(record))

    path = demos.save(tmp_path / "old.npz")
    rewrite(path, drop_env_kwargs)
    assert load_demos(path).metadata.env_kwargs == {}
