"""The adversarial-imitation reward r = -log(1 - D(s, s')), as a TorchRL transform."""
from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data.tensor_specs import Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_maad.envs.transforms._utils import eval_mode

__all__ = ["AdversarialRewardTransform"]


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


class AdversarialRewardTransform(Transform):
    r"""Writes the GAIfO / MAAD-AIL / GAIL-BC reward ``r = -log(1 - D(x))`` from a discriminator.

    With ``D = sigmoid(z)`` and ``z`` the discriminator's logit, the reward is computed as
    ``scale * softplus(z)``, which equals ``-log(1 - sigmoid(z))`` exactly and stays finite for any
    logit (about ``z`` for large positive ``z``, ``exp(z)`` for large negative ``z``). The released
    MAAD code used ``-log(1 - D + 1e-8)``, which caps the reward near 18.4; this one is not capped.

    **Two ways to use it** (the same object works for both):

    - inside an env (``TransformedEnv(env, Compose(..., AdversarialRewardTransform(disc)))``):
      :meth:`_step` reads the in_keys at time ``t`` (``"observation"``, ``"action"``) from the root
      tensordict and those starting with ``"next"`` from the step's output, and writes
      ``out_keys[0]`` (relative to ``"next"``) into it. The key is registered in the reward spec;
      with ``out_keys=["reward"]`` the env reward is replaced. Inside an env the action is the one
      sent to the base env, i.e. after the inverse transforms.
    - offline, on a collected or sampled batch: ``forward(td)`` computes the reward for the whole
      batch and writes ``td["next", out_key]`` (shape ``[..., 1]``, like ``td["next", "reward"]``).
      Use it as ``Collector(postproc=t)``, ``ReplayBuffer(transform=t)`` or ``data = t(data)``.

    **No side effects on the discriminator.** The reward is computed under ``torch.no_grad()``
    with the discriminator temporarily in eval mode (each submodule's flag is restored
    afterwards). In training mode, spectral normalisation runs a power iteration at every call and
    updates its ``u``/``v`` vectors in place, so computing rewards would change the discriminator
    being trained and make the reward depend on how often it was called. In eval mode the stored
    vectors are used as they are: the reward is a pure function of the discriminator's state, and
    the env-side and offline rewards of the same batch agree (up to float rounding of batched
    versus per-step matrix products).

    Args:
        discriminator (TensorDictModuleBase): writes the logit at its first out_key, e.g. a
            :class:`~torchrl_maad.modules.discriminator.Discriminator`. It is registered as a
            submodule (it moves with the env), and must be the object the discriminator loss trains.

    Keyword Args:
        in_keys (sequence of NestedKey, optional): where to read each of the discriminator's
            in_keys (matched by position), as keys of a collected batch. Defaults to the
            discriminator's in_keys.
        out_keys (sequence of NestedKey, optional): the reward key, relative to ``"next"``.
            Defaults to ``["imitation_reward"]``.
        scale (float): multiplies the reward. Defaults to ``1.0``.

    Examples:
        >>> import torch
        >>> from torchrl.envs import Compose, DoubleToFloat, GymEnv, TransformedEnv
        >>> from torchrl_maad.modules.discriminator import Discriminator
        >>> base = GymEnv("Hopper-v5")
        >>> disc = Discriminator(base.observation_spec["observation"].shape[-1], num_cells=(32, 32))
        >>> env = TransformedEnv(base, Compose(DoubleToFloat(), AdversarialRewardTransform(disc)))
        >>> rollout = env.rollout(5)
        >>> rollout["next", "imitation_reward"].shape
        torch.Size([5, 1])
        >>> offline = AdversarialRewardTransform(disc)(rollout.exclude(("next", "imitation_reward")))
        >>> torch.allclose(offline["next", "imitation_reward"], rollout["next", "imitation_reward"])
        True
        >>> env.close()
    """

    def __init__(
        self,
        discriminator: TensorDictModuleBase,
        *,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        scale: float = 1.0,
    ) -> None:
        if in_keys is None:
            in_keys = list(discriminator.in_keys)
        if len(in_keys) != len(discriminator.in_keys):
            raise ValueError(
                f"got {len(in_keys)} in_keys for a discriminator reading {len(discriminator.in_keys)} entries."
            )
        if out_keys is None:
            out_keys = ["imitation_reward"]
        if len(out_keys) != 1:
            raise ValueError(f"AdversarialRewardTransform writes one reward, got out_keys={out_keys}.")
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.discriminator = discriminator
        self.register_buffer("scale", torch.tensor(float(scale)))

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        inputs = {}
        for key, disc_key in zip(self.in_keys, self.discriminator.in_keys):
            key = _as_tuple(key)
            if key[0] == "next":
                inputs[disc_key] = next_tensordict.get(key[1:])
            else:
                inputs[disc_key] = tensordict.get(key)
        reward = self._reward(TensorDict(inputs, batch_size=next_tensordict.batch_size))
        next_tensordict.set(self.out_keys[0], reward)
        return next_tensordict

    def _reward(self, inputs: TensorDictBase) -> torch.Tensor:
        with torch.no_grad(), eval_mode(self.discriminator):
            logits = self.discriminator(inputs).get(self.discriminator.out_keys[0])
        return (self.scale * F.softplus(logits)).to(torch.float32)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes the reward of a whole batch (``td["next", out_key]``) under ``no_grad``."""
        return tensordict.set("next", self._step(tensordict, tensordict.get("next")))

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        # The reward needs data at t and t+1, so it is written in _step only (not at reset).
        return next_tensordict

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        out_key = self.out_keys[0]
        leaves = list(reward_spec.keys(True, True))
        reference = out_key if out_key in leaves else (leaves[0] if leaves else None)
        if reference is not None:
            shape, device = reward_spec[reference].shape, reward_spec[reference].device
        else:
            shape, device = (*reward_spec.shape, 1), reward_spec.device
        reward_spec[out_key] = Unbounded(shape=shape, device=device, dtype=torch.float32)
        return reward_spec

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(in_keys={self.in_keys}, out_keys={self.out_keys}, "
            f"scale={float(self.scale)})"
        )
