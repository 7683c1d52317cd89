"""Expert demonstrations: one documented, validated on-disk format built on TensorDict.

A demo file is a compressed NumPy archive (``.npz``) of a TensorDict in TorchRL's TED layout,
flattened with ``"."`` separators, plus a JSON metadata record:

===========================  =================  ==========================================
entry                        shape / dtype      meaning
===========================  =================  ==========================================
``observation``              [N, *obs] float32  state s_t
``action``                   [N, *act] float32  expert action a_t (hidden from ILO views)
``next.reward``              [N, 1] float32     env reward r_t (hidden from ILO views)
``next.terminated``          [N, 1] bool        episode ended by the MDP
``next.truncated``           [N, 1] bool        episode cut by a time limit
``episode``                  [N] int64          episode index, 0..E-1, contiguous
``step``                     [N] int64          step within the episode, 0..T_e-1
``final_observation``        [E, *obs] float32  s_{T_e} of each episode
``__metadata__``             0-d str            JSON, see :class:`DemoMetadata`
===========================  =================  ==========================================

``("next", "observation")`` is not stored: inside an episode it is the next row's observation,
and at an episode's last step it is that episode's ``final_observation``; :func:`load_demos`
rebuilds it (this halves the file size). ``("next", "done")`` is ``terminated | truncated``.
N transitions, E episodes.
"""
from __future__ import annotations

import datetime
import json
import math
import zipfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

FORMAT_NAME = "torchrl_maad.demos"
FORMAT_VERSION = 1
_METADATA = "__metadata__"
_FLOAT_FIELDS = ("observation", "action", "next.reward", "final_observation")
_FIELDS = (*_FLOAT_FIELDS, "next.terminated", "next.truncated", "episode", "step")
_ILO_KEYS = (
    "observation",
    ("next", "observation"),
    ("next", "done"),
    ("next", "terminated"),
    ("next", "truncated"),
    "episode",
    "step",
)


class DemoFormatError(ValueError):
    """A demo file or demo data that does not follow the format; the message names file and field."""


@dataclass
class DemoMetadata:
    """What a demo file says about itself.

    Attributes:
        env_id (str): e.g. ``"Hopper-v5"`` or ``"cheetah-run"``.
        suite (str): ``"gymnasium"`` or ``"dm_control"``.
        observation_shape (list of int): shape of one flat observation.
        action_shape (list of int): shape of one action.
        episode_lengths (list of int): length of each episode, in file order.
        expert_return_mean (float): mean env return over the stored episodes.
        expert_return_std (float): their standard deviation.
        random_return_mean (float, optional): mean return of a uniform random policy.
        random_return_std (float, optional): its standard deviation.
        random_episodes (int, optional): how many random episodes were measured.
        seed (int, optional): seed of the demo rollouts.
        library_version (str): the ``torchrl_maad`` version that wrote the file.
        created (str): ISO date-time of writing.
        extra (dict): free-form provenance, e.g. the rule used to drop failed episodes.
        env_kwargs (dict): the constructor arguments the env was made with besides its id
            (``make_env(env_id, **env_kwargs)``), e.g. gymnasium observation options. Files
            written before this entry existed read as ``{}``.
    """

    env_id: str
    suite: str
    observation_shape: list[int]
    action_shape: list[int]
    episode_lengths: list[int]
    expert_return_mean: float
    expert_return_std: float
    random_return_mean: float | None = None
    random_return_std: float | None = None
    random_episodes: int | None = None
    seed: int | None = None
    library_version: str = ""
    created: str = ""
    extra: dict = field(default_factory=dict)
    env_kwargs: dict = field(default_factory=dict)

    @property
    def num_episodes(self) -> int:
        return len(self.episode_lengths)

    @property
    def num_transitions(self) -> int:
        return int(sum(self.episode_lengths))


def _error(source, message: str) -> DemoFormatError:
    return DemoFormatError(f"{source}: {message}")


class ExpertDemos:
    """Expert demonstrations held in memory, with views that keep ILO methods away from actions.

    Build one with :meth:`from_episodes` (from rollouts) or :func:`load_demos` (from a file); write
    it with :meth:`save`. The transitions are reachable only through views:

    - :meth:`observations` (and :meth:`episodes`, :meth:`subsample`): states, next states, done
      flags, episode index and step, **no actions and no rewards**: what ILO methods get;
    - :meth:`with_actions`: everything, for BC, GAIL-BC and the R² analysis, which need
      the expert's actions and say so by calling it.

    Examples:
        >>> import torch, tempfile, os
        >>> from tensordict import TensorDict
        >>> def episode(T):
        ...     s = torch.randn(T + 1, 3)
        ...     return TensorDict({"observation": s[:-1], "action": torch.randn(T, 2),
        ...         "next": {"observation": s[1:], "reward": torch.ones(T, 1),
        ...                  "terminated": torch.zeros(T, 1, dtype=torch.bool),
        ...                  "truncated": torch.arange(T).eq(T - 1).unsqueeze(-1)}}, [T])
        >>> demos = ExpertDemos.from_episodes([episode(5), episode(7)], env_id="toy", suite="gymnasium")
        >>> path = os.path.join(tempfile.mkdtemp(), "toy.npz")
        >>> _ = demos.save(path)
        >>> loaded = load_demos(path)
        >>> loaded.num_episodes, len(loaded), loaded.metadata.expert_return_mean
        (2, 12, 6.0)
        >>> "action" in loaded.observations().keys()
        False
        >>> loaded.subsample(every=4, generator=torch.Generator().manual_seed(0)).batch_size
        torch.Size([3])
    """

    def __init__(self, data: TensorDictBase, metadata: DemoMetadata, *, source: str = "<memory>") -> None:
        self._data = data
        self.metadata = metadata
        self.source = source
        _validate(data, metadata, source)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_episodes(
        cls,
        episodes: Sequence[TensorDictBase],
        *,
        env_id: str,
        suite: str,
        random_returns: Sequence[float] | None = None,
        seed: int | None = None,
        extra: dict | None = None,
        env_kwargs: dict | None = None,
    ) -> ExpertDemos:
        """Stack whole episodes (TED layout, each ``[T_e]``) into demos, computing the metadata.

        Each episode needs ``observation``, ``action`` and ``("next", ...)`` entries
        ``observation``, ``reward``, ``terminated``, ``truncated``; inside an episode
        ``("next", "observation")[t]`` must equal ``observation[t + 1]``.
        """
        from torchrl_maad import __version__

        if not episodes:
            raise DemoFormatError("<memory>: no episodes given.")
        parts, returns = [], []
        for index, ep in enumerate(episodes):
            ep = ep.reshape(-1)
            if ep.batch_size.numel() == 0:
                raise DemoFormatError(f"<memory>: episode {index} is empty.")
            next_obs = ep.get(("next", "observation"))
            if not torch.allclose(next_obs[:-1].float(), ep.get("observation")[1:].float()):
                raise DemoFormatError(
                    f"<memory>: episode {index}: ('next', 'observation')[t] != observation[t+1]; "
                    "pass whole episodes, one per entry."
                )
            T = ep.batch_size.numel()
            parts.append(
                TensorDict(
                    {
                        "observation": ep.get("observation").float(),
                        "action": ep.get("action").float(),
                        "next": {
                            "observation": next_obs.float(),
                            "reward": ep.get(("next", "reward")).float().reshape(T, 1),
                            "terminated": ep.get(("next", "terminated")).bool().reshape(T, 1),
                            "truncated": ep.get(("next", "truncated")).bool().reshape(T, 1),
                        },
                        "episode": torch.full((T,), index, dtype=torch.int64),
                        "step": torch.arange(T),
                    },
                    [T],
                )
            )
            returns.append(float(ep.get(("next", "reward")).sum()))
        data = torch.cat(parts)
        data.set(("next", "done"), data.get(("next", "terminated")) | data.get(("next", "truncated")))
        rand = np.asarray(random_returns, dtype=np.float64) if random_returns is not None else None
        metadata = DemoMetadata(
            env_id=env_id,
            suite=suite,
            observation_shape=list(data.get("observation").shape[1:]),
            action_shape=list(data.get("action").shape[1:]),
            episode_lengths=[p.batch_size.numel() for p in parts],
            expert_return_mean=float(np.mean(returns)),
            expert_return_std=float(np.std(returns)),
            random_return_mean=None if rand is None else float(rand.mean()),
            random_return_std=None if rand is None else float(rand.std()),
            random_episodes=None if rand is None else int(rand.size),
            seed=seed,
            library_version=__version__,
            created=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            extra=dict(extra or {}),
            env_kwargs=dict(env_kwargs or {}),
        )
        return cls(data, metadata)

    def save(self, path: str | Path) -> Path:
        """Write the demos to ``path`` (``.npz`` is appended if missing), atomically."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(path.suffix + ".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        data = self._data
        ends = self._episode_ends()
        arrays = {
            key: data.get(tuple(key.split("."))).numpy()
            for key in _FIELDS
            if key != "final_observation"
        }
        arrays["final_observation"] = data.get(("next", "observation"))[ends].numpy()
        record = {"format": FORMAT_NAME, "version": FORMAT_VERSION, **asdict(self.metadata)}
        arrays[_METADATA] = np.array(json.dumps(record))
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as handle:
            np.savez_compressed(handle, **arrays)
        tmp.replace(path)
        return path

    # ------------------------------------------------------------------ views
    def __len__(self) -> int:
        return self._data.batch_size.numel()

    @property
    def num_episodes(self) -> int:
        return self.metadata.num_episodes

    def observations(self) -> TensorDictBase:
        """All transitions without actions or rewards: the view for ILO methods."""
        return self._data.select(*_ILO_KEYS)

    def with_actions(self) -> TensorDictBase:
        """All transitions including the expert's actions and rewards (BC, GAIL-BC, R² analysis)."""
        return self._data.clone(recurse=False)

    def episodes(self, *, with_actions: bool = False) -> list[TensorDictBase]:
        """One ``[T_e]`` TensorDict per episode (observation-only unless ``with_actions``)."""
        view = self.with_actions() if with_actions else self.observations()
        return list(view.split(self.metadata.episode_lengths))

    def episode_returns(self) -> torch.Tensor:
        """Env return of every stored episode (metadata-level information, not per-step rewards)."""
        rewards = self._data.get(("next", "reward")).squeeze(-1)
        return torch.stack([r.sum() for r in rewards.split(self.metadata.episode_lengths)])

    def subsample(
        self, every: int = 20, *, generator: torch.Generator | None = None, with_actions: bool = False
    ) -> TensorDictBase:
        """Every ``every``-th transition of each episode, from a random offset per episode.

        GAIL's subsampling (rate 20: 50 of 1000 transitions per episode, 800 of 16,000 in total).
        """
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}.")
        view = self.with_actions() if with_actions else self.observations()
        starts = np.cumsum([0, *self.metadata.episode_lengths[:-1]])
        index = []
        for start, length in zip(starts, self.metadata.episode_lengths):
            offset = int(torch.randint(min(every, length), (), generator=generator))
            index.append(torch.arange(start + offset, start + length, every))
        return view[torch.cat(index)]

    def _episode_ends(self) -> torch.Tensor:
        return torch.as_tensor(np.cumsum(self.metadata.episode_lengths) - 1)

    def check_env(self, env) -> None:
        """Raise :class:`DemoFormatError` if ``env``'s observation or action shape differs."""
        obs_shape = list(env.observation_spec["observation"].shape[len(env.batch_size) :])
        act_shape = list(env.action_spec.shape[len(env.batch_size) :])
        for name, expected, stored in (
            ("observation", obs_shape, self.metadata.observation_shape),
            ("action", act_shape, self.metadata.action_shape),
        ):
            if expected != stored:
                raise _error(
                    self.source,
                    f"field '{name}' has shape {stored} but the env ({self.metadata.env_id}) gives {expected}.",
                )

    def __repr__(self) -> str:
        m = self.metadata
        return (
            f"ExpertDemos(env_id={m.env_id!r}, episodes={m.num_episodes}, transitions={len(self)}, "
            f"expert_return={m.expert_return_mean:.1f}±{m.expert_return_std:.1f})"
        )


# ---------------------------------------------------------------------- loading and checks
def load_demos(path: str | Path, *, env=None) -> ExpertDemos:
    """Read and validate a demo file; with ``env``, also check its shapes against the env's specs.

    Raises:
        DemoFormatError: naming the file and the field, for a missing file or field, an empty file,
            inconsistent lengths or shapes, NaN or inf, or a shape mismatch with ``env``.
    """
    path = Path(path)
    if not path.is_file():
        raise DemoFormatError(f"{path}: no such demo file.")
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {key: archive[key] for key in archive.files}
    except (zipfile.BadZipFile, ValueError, OSError) as err:
        raise DemoFormatError(f"{path}: not a demo archive ({err}).") from err
    metadata = _read_metadata(arrays, path)
    missing = [key for key in _FIELDS if key not in arrays]
    if missing:
        raise _error(path, f"missing field(s) {missing}; the format needs {list(_FIELDS)}.")
    demos = ExpertDemos(_assemble(arrays, metadata, path), metadata, source=str(path))
    if env is not None:
        demos.check_env(env)
    return demos


def _read_metadata(arrays: dict, path) -> DemoMetadata:
    if _METADATA not in arrays:
        raise _error(path, f"missing field '{_METADATA}' (not a {FORMAT_NAME} file).")
    try:
        record = json.loads(str(arrays.pop(_METADATA)))
    except json.JSONDecodeError as err:
        raise _error(path, f"field '{_METADATA}' is not valid JSON ({err}).") from err
    if record.pop("format", None) != FORMAT_NAME:
        raise _error(path, f"field '{_METADATA}' does not declare format {FORMAT_NAME!r}.")
    version = record.pop("version", None)
    if version != FORMAT_VERSION:
        raise _error(path, f"format version {version} is not supported (expected {FORMAT_VERSION}).")
    try:
        return DemoMetadata(**record)
    except TypeError as err:
        raise _error(path, f"field '{_METADATA}' is incomplete or has unknown entries ({err}).") from err


def _assemble(arrays: dict, metadata: DemoMetadata, path) -> TensorDict:
    n = len(arrays["observation"])
    if n == 0:
        raise _error(path, "field 'observation' is empty: the file holds no transitions.")
    for key in _FIELDS:
        if key != "final_observation" and len(arrays[key]) != n:
            raise _error(path, f"field '{key}' has {len(arrays[key])} rows, 'observation' has {n}.")
    if len(arrays["final_observation"]) != metadata.num_episodes:
        raise _error(
            path,
            f"field 'final_observation' has {len(arrays['final_observation'])} rows for "
            f"{metadata.num_episodes} episodes.",
        )
    tensors = {key: torch.from_numpy(np.ascontiguousarray(arrays[key])) for key in _FIELDS}
    for key in _FLOAT_FIELDS:
        tensors[key] = tensors[key].float()
    obs, final = tensors.pop("observation"), tensors.pop("final_observation")
    next_obs = torch.roll(obs, -1, 0)
    ends = torch.as_tensor(np.cumsum(metadata.episode_lengths) - 1).clamp(0, n - 1)
    next_obs[ends] = final
    data = TensorDict({"observation": obs, ("next", "observation"): next_obs}, [n])
    for key, value in tensors.items():
        data.set(tuple(key.split(".")), value)
    data.set(("next", "done"), data.get(("next", "terminated")) | data.get(("next", "truncated")))
    return data


def _validate(data: TensorDictBase, metadata: DemoMetadata, source) -> None:
    n = data.batch_size.numel()
    if n == 0:
        raise _error(source, "the demos hold no transitions.")
    if metadata.num_transitions != n:
        raise _error(
            source,
            f"field 'episode_lengths' sums to {metadata.num_transitions} but there are {n} transitions.",
        )
    for key, shape in (("observation", metadata.observation_shape), ("action", metadata.action_shape)):
        stored = list(data.get(key).shape[1:])
        if stored != list(shape):
            raise _error(source, f"field '{key}' has shape {stored}, the metadata says {list(shape)}.")
    for key in data.keys(include_nested=True, leaves_only=True):
        value = data.get(key)
        if value.is_floating_point() and not torch.isfinite(value).all():
            bad = int((~torch.isfinite(value)).any(-1).nonzero()[0]) if value.ndim > 1 else int(
                (~torch.isfinite(value)).nonzero()[0]
            )
            raise _error(source, f"field {_name(key)!r} holds NaN or inf (first at transition {bad}).")
    lengths = torch.as_tensor(metadata.episode_lengths)
    expected_episode = torch.repeat_interleave(torch.arange(len(lengths)), lengths)
    if not torch.equal(data.get("episode"), expected_episode):
        raise _error(source, "field 'episode' is not contiguous 0..E-1 matching 'episode_lengths'.")
    expected_step = torch.cat([torch.arange(int(t)) for t in lengths])
    if not torch.equal(data.get("step"), expected_step):
        raise _error(source, "field 'step' does not count 0..T-1 within each episode.")
    for name in ("expert_return_mean", "expert_return_std"):
        if not math.isfinite(getattr(metadata, name)):
            raise _error(source, f"metadata field '{name}' is not finite.")


def _name(key) -> str:
    return ".".join(key) if isinstance(key, tuple) else key
