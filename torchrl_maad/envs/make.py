"""Environment factory: gymnasium MuJoCo and dm_control envs with one flat float32 observation.

Every env built by :func:`make_env` exposes the same interface, whatever the suite:

* ``"observation"``: one flat ``float32`` vector. gymnasium observations are already flat (only
  cast from float64). dm_control observation dicts are flattened and concatenated **in the order
  of the task's ``observation_spec()``** (the dm_control ``OrderedDict`` order, which is also what
  ``dm_control.suite.wrappers`` and the usual dm_control-to-gym flatteners use), so vectors line up
  with demos recorded through such flatteners. :func:`dmc_observation_keys` lists that order.
* ``"is_init"`` (:class:`~torchrl.envs.InitTracker`), ``"step_count"``
  (:class:`~torchrl.envs.StepCounter`, no extra time limit) and ``"episode_reward"``
  (:class:`~torchrl.envs.RewardSum`).
* ``("next", "terminated")`` / ``("next", "truncated")``: true terminations (a Hopper falling) are
  ``terminated``; the suites' own 1000-step time limits (gymnasium ``TimeLimit``, dm_control's
  ``step_limit``) give ``truncated=True, terminated=False``.
* With ``clip_actions=True`` the action is clipped to the action-spec bounds on its way *into* the
  env only (an inverse transform): a Gaussian policy's unclipped sample is what the rollout stores,
  consistent with its ``action_log_prob``.

Vectorised envs (``num_envs > 1``) return batches of shape ``[num_envs, T]`` from a collector.
The default back-end per suite was chosen with ``benchmarks/env_throughput.py`` on the 2-core
development machine (see ``benchmarks/env_throughput.txt``): an in-process gymnasium
``SyncVectorEnv`` for gymnasium, a torchrl ``SerialEnv`` for dm_control. torchrl's own
``GymEnv(id, num_envs=N)`` is NOT used: in gymnasium's default NEXT_STEP auto-reset mode its
``("next", "observation")`` at done steps comes back as zeros.
"""
from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torchrl.envs import (
    CatTensors,
    ClipTransform,
    Compose,
    DoubleToFloat,
    EnvBase,
    InitTracker,
    ParallelEnv,
    RewardSum,
    SerialEnv,
    StepCounter,
    Transform,
    TransformedEnv,
)

__all__ = [
    "EnvInfo",
    "PAPER_ENVS",
    "VECTORIZATION_MODES",
    "ActionBoundsClip",
    "dmc_observation_keys",
    "make_env",
    "make_env_fn",
    "suite_of",
]

GYMNASIUM = "gymnasium"
DM_CONTROL = "dm_control"
VECTORIZATION_MODES = ("auto", "gym_sync", "gym_async", "serial", "parallel")


@dataclass(frozen=True)
class EnvInfo:
    """Dimensions of one of the paper's environments.

    Attributes:
        suite: ``"gymnasium"`` or ``"dm_control"``.
        observation_dim: size of the flat ``"observation"`` that :func:`make_env` gives.
        action_dim: size of the action.
        paper_observation_dim: the observation size reported in the paper (gym v3 for MuJoCo).
    """

    suite: str
    observation_dim: int
    action_dim: int
    paper_observation_dim: int


# Measured with these versions (gymnasium 1.4 MuJoCo v5, dm_control 1.0.52). The paper used the
# gym v3 MuJoCo envs: v5 Ant drops the world body's 6 contact forces (111 -> 105) and v5 Humanoid
# drops the world body's rows of cinert / cvel / qfrc_actuator / cfrc_ext (376 -> 348).
PAPER_ENVS: dict[str, EnvInfo] = {
    "Hopper-v5": EnvInfo(GYMNASIUM, 11, 3, 11),
    "HalfCheetah-v5": EnvInfo(GYMNASIUM, 17, 6, 17),
    "Walker2d-v5": EnvInfo(GYMNASIUM, 17, 6, 17),
    "Ant-v5": EnvInfo(GYMNASIUM, 105, 8, 111),
    "Humanoid-v5": EnvInfo(GYMNASIUM, 348, 17, 376),
    "cheetah-run": EnvInfo(DM_CONTROL, 17, 6, 17),
    "walker-walk": EnvInfo(DM_CONTROL, 24, 6, 24),
    "walker-run": EnvInfo(DM_CONTROL, 24, 6, 24),
    "quadruped-run": EnvInfo(DM_CONTROL, 78, 12, 78),
    "quadruped-walk": EnvInfo(DM_CONTROL, 78, 12, 78),
    "dog-run": EnvInfo(DM_CONTROL, 223, 38, 223),
}


def _dmc_split(env_id: str) -> tuple[str, str] | None:
    """``"walker-walk"`` -> ``("walker", "walk")`` if it is a dm_control suite task, else ``None``."""
    if "-" not in env_id:
        return None
    from dm_control import suite

    domain, task = env_id.split("-", 1)
    return (domain, task) if (domain, task) in suite.ALL_TASKS else None


def suite_of(env_id: str) -> str:
    """The suite an env id belongs to.

    gymnasium ids (``"Hopper-v5"``) are looked up in the gymnasium registry; dm_control tasks are
    written ``"domain-task"`` (``"walker-walk"``, ``"ball_in_cup-catch"``).

    Args:
        env_id: the environment id.

    Returns:
        ``"gymnasium"`` or ``"dm_control"``.

    Raises:
        ValueError: if the id is in neither suite.

    Examples:
        >>> suite_of("Hopper-v5"), suite_of("cheetah-run")
        ('gymnasium', 'dm_control')
    """
    if env_id in PAPER_ENVS:
        return PAPER_ENVS[env_id].suite
    import gymnasium

    if env_id in gymnasium.registry:
        return GYMNASIUM
    if _dmc_split(env_id) is not None:
        return DM_CONTROL
    raise ValueError(
        f"unknown env id {env_id!r}: expected a gymnasium id or a dm_control 'domain-task' id. "
        f"The paper's envs are {sorted(PAPER_ENVS)}."
    )


def dmc_observation_keys(env_id: str) -> list[str]:
    """The dm_control observation entries of ``env_id``, in the order they are concatenated.

    This is the order of the task's ``observation_spec()``. Each entry is flattened (scalars
    become one element) before concatenation.

    Examples:
        >>> dmc_observation_keys("walker-walk")
        ['orientations', 'height', 'velocity']
    """
    return list(_dmc_observation_keys(env_id))


@functools.lru_cache(maxsize=None)
def _dmc_observation_keys(env_id: str) -> tuple[str, ...]:
    split = _dmc_split(env_id)
    if split is None:
        raise ValueError(f"{env_id!r} is not a dm_control 'domain-task' id.")
    from dm_control import suite

    env = suite.load(*split)
    try:
        return tuple(env.observation_spec().keys())
    finally:
        env.close()


class ActionBoundsClip(Transform):
    """Clip the action to per-dimension bounds on its way into the env (inverse transform only).

    :class:`~torchrl.envs.ClipTransform` takes scalar bounds; this is its per-dimension twin for
    action spaces whose bounds differ across dimensions (e.g. dm_control's quadruped). The
    tensordict the policy wrote keeps the unclipped action.

    Args:
        low: lower bounds, broadcastable to the action.
        high: upper bounds, broadcastable to the action.

    Keyword Args:
        action_key: the action entry. Defaults to ``"action"``.

    Examples:
        >>> import torch
        >>> clip = ActionBoundsClip(torch.tensor([-1.0, -0.5]), torch.tensor([1.0, 0.5]))
        >>> clip._inv_apply_transform(torch.tensor([2.0, -2.0]))
        tensor([ 1.0000, -0.5000])
    """

    def __init__(self, low: torch.Tensor, high: torch.Tensor, *, action_key: str = "action") -> None:
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key])
        low, high = torch.as_tensor(low), torch.as_tensor(high)
        if not bool((low < high).all()):
            raise ValueError("every low bound must be strictly below its high bound.")
        self.register_buffer("low", low)
        self.register_buffer("high", high)

    def _inv_apply_transform(self, action: torch.Tensor) -> torch.Tensor:
        low = self.low.to(device=action.device, dtype=action.dtype)
        high = self.high.to(device=action.device, dtype=action.dtype)
        return torch.clamp(action, low, high)


def _action_clip(env: EnvBase) -> Transform:
    """A clip transform (inverse only) built from ``env``'s action bounds."""
    space = env.action_spec_unbatched.space
    low, high = space.low.float(), space.high.float()
    if bool((low == low.flatten()[0]).all()) and bool((high == high.flatten()[0]).all()):
        return ClipTransform(in_keys_inv=["action"], low=low.flatten()[0].item(), high=high.flatten()[0].item())
    return ActionBoundsClip(low, high)


def _make_gym_base(env_id: str, *, device: str | torch.device, from_pixels: bool, **kwargs) -> EnvBase:
    from torchrl.envs import GymEnv

    if from_pixels:
        kwargs.setdefault("pixels_only", False)
    return GymEnv(env_id, device=device, from_pixels=from_pixels, **kwargs)


def _make_gym_vector_base(
    env_id: str, *, num_envs: int, asynchronous: bool, device: str | torch.device, **kwargs
) -> EnvBase:
    """A gymnasium vector env with auto-reset DISABLED, so torchrl resets the done sub-envs itself.

    ``GymEnv(env_id, num_envs=N)`` builds an ``AsyncVectorEnv`` in gymnasium's default NEXT_STEP
    auto-reset mode, and with gymnasium 1.4 its ``("next", "observation")`` at done steps is all
    zeros (the terminal state is lost). With DISABLED auto-reset the terminal state is kept and the
    following row starts from the reset state, as with a single env.
    """
    import gymnasium
    from torchrl.envs import GymWrapper

    fns = [functools.partial(gymnasium.make, env_id, **kwargs)] * num_envs
    vector_cls = gymnasium.vector.AsyncVectorEnv if asynchronous else gymnasium.vector.SyncVectorEnv
    venv = vector_cls(fns, autoreset_mode=gymnasium.vector.AutoresetMode.DISABLED)
    return GymWrapper(venv, device=device)


def _make_dmc_base(env_id: str, *, device: str | torch.device, from_pixels: bool, **kwargs) -> EnvBase:
    from torchrl.envs import DMControlEnv

    domain, task = _dmc_split(env_id)  # type: ignore[misc]
    if from_pixels:
        kwargs.setdefault("pixels_only", False)
    return DMControlEnv(domain, task, device=device, from_pixels=from_pixels, **kwargs)


def _make_single_base(env_id: str, device: str | torch.device = "cpu", from_pixels: bool = False, **kwargs) -> EnvBase:
    if suite_of(env_id) == GYMNASIUM:
        return _make_gym_base(env_id, device=device, from_pixels=from_pixels, **kwargs)
    return _make_dmc_base(env_id, device=device, from_pixels=from_pixels, **kwargs)


def _resolve_vectorization(suite: str, num_envs: int, vectorization: str, from_pixels: bool) -> str:
    if vectorization not in VECTORIZATION_MODES:
        raise ValueError(f"vectorization must be one of {VECTORIZATION_MODES}, got {vectorization!r}.")
    if num_envs == 1:
        return "single"
    if vectorization == "auto":
        # benchmarks/env_throughput.txt: gymnasium's in-process SyncVectorEnv is by far the fastest
        # on 2 cores (one torchrl step per batch); dm_control has no vector env, and in-process
        # SerialEnv beats ParallelEnv's inter-process traffic there.
        return "gym_sync" if suite == GYMNASIUM and not from_pixels else "serial"
    if vectorization.startswith("gym_"):
        if suite != GYMNASIUM:
            raise ValueError(f"vectorization={vectorization!r} is only available for gymnasium envs.")
        if from_pixels:
            raise ValueError("from_pixels needs vectorization='serial' or 'parallel'.")
    return vectorization


def _make_base(
    env_id: str, *, num_envs: int, device: str | torch.device, from_pixels: bool, vectorization: str, **kwargs
) -> EnvBase:
    mode = _resolve_vectorization(suite_of(env_id), num_envs, vectorization, from_pixels)
    if mode == "single":
        return _make_single_base(env_id, device=device, from_pixels=from_pixels, **kwargs)
    if mode.startswith("gym_"):
        return _make_gym_vector_base(
            env_id, num_envs=num_envs, asynchronous=mode == "gym_async", device=device, **kwargs
        )
    factory = functools.partial(_make_single_base, env_id, device=device, from_pixels=from_pixels, **kwargs)
    batched_cls = SerialEnv if mode == "serial" else ParallelEnv
    return batched_cls(num_envs, factory, device=device)


def _observation_transforms(env_id: str, base: EnvBase) -> list[Transform]:
    if suite_of(env_id) == GYMNASIUM:
        return [DoubleToFloat()]
    keys = dmc_observation_keys(env_id)
    spec_keys = set(base.observation_spec.keys())
    missing = [key for key in keys if key not in spec_keys]
    if missing:
        raise RuntimeError(f"dm_control observation entries {missing} are missing from the torchrl env.")
    return [CatTensors(in_keys=keys, out_key="observation", sort=False, unsqueeze_if_oor=True), DoubleToFloat()]


def make_env(
    env_id: str,
    *,
    num_envs: int = 1,
    seed: int | None = None,
    device: str | torch.device = "cpu",
    clip_actions: bool = True,
    from_pixels: bool = False,
    vectorization: str = "auto",
    **kwargs,
) -> EnvBase:
    """Build a gymnasium or dm_control env with MAAD's common interface (see the module docstring).

    Args:
        env_id: a gymnasium id (``"Hopper-v5"``) or a dm_control ``"domain-task"`` id
            (``"cheetah-run"``).

    Keyword Args:
        num_envs: number of envs stepped together; above 1 the env has batch size ``[num_envs]``.
        seed: if given, seeds the env(s) so that two envs built with the same seed give the same
            observations (sub-envs of a vectorised env get ``seed, seed + 1, ...``).
        device: device of the env's tensors.
        clip_actions: clip actions to the action-spec bounds when they are sent to the env (the
            stored action stays unclipped). Defaults to ``True``.
        from_pixels: also render pixels (``"pixels"``), keeping the state ``"observation"``.
            Needs ``MUJOCO_GL=egl`` (or another working GL) set before mujoco is imported.
        vectorization: how ``num_envs > 1`` envs are batched: ``"gym_sync"`` (one gymnasium
            ``SyncVectorEnv`` in this process), ``"gym_async"`` (gymnasium ``AsyncVectorEnv``, one
            subprocess per env), both gymnasium only and with auto-reset disabled so terminal
            states are kept; ``"serial"`` (torchrl :class:`~torchrl.envs.SerialEnv`, in-process);
            ``"parallel"`` (torchrl :class:`~torchrl.envs.ParallelEnv`, one process per env).
            Defaults to ``"auto"``: ``"gym_sync"`` for gymnasium state envs, ``"serial"``
            otherwise (the fastest correct options measured in ``benchmarks/env_throughput.txt``).
            Close envs with subprocesses (``env.close()``), or the interpreter hangs at exit.
        **kwargs: passed to ``gymnasium.make`` (through ``GymEnv`` for a single env) or to
            ``DMControlEnv``.

    Returns:
        A :class:`~torchrl.envs.TransformedEnv`.

    Raises:
        ValueError: for an unknown env id, ``num_envs < 1`` or an unknown ``vectorization``.

    Examples:
        >>> env = make_env("Hopper-v5", seed=0)
        >>> td = env.rollout(5)
        >>> td["observation"].shape, td["observation"].dtype
        (torch.Size([5, 11]), torch.float32)
        >>> env.close()
    """
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}.")
    base = _make_base(
        env_id, num_envs=num_envs, device=device, from_pixels=from_pixels, vectorization=vectorization, **kwargs
    )
    transforms = _observation_transforms(env_id, base)
    if clip_actions:
        transforms.append(_action_clip(base))
    transforms += [InitTracker(), StepCounter(), RewardSum()]
    env = TransformedEnv(base, Compose(*transforms))
    if seed is not None:
        env.set_seed(seed)
    return env


def make_env_fn(env_id: str, **kwargs) -> Callable[[], EnvBase]:
    """A picklable zero-argument factory of :func:`make_env` (for collectors and ``ParallelEnv``).

    Examples:
        >>> fn = make_env_fn("cheetah-run", seed=1)
        >>> env = fn()
        >>> env.observation_spec["observation"].shape
        torch.Size([17])
        >>> env.close()
    """
    suite_of(env_id)  # fail early, in the parent, on unknown ids
    return functools.partial(make_env, env_id, **kwargs)
