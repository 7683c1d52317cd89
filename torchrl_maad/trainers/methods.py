"""The methods of the paper and its baselines, as data: which reward, which regulariser."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Reward = Literal["env", "adversarial", "trajectory_matching", "optimal_transport", "none"]
Regularizer = Literal["none", "kl_idm", "bc"]


@dataclass(frozen=True)
class Method:
    """One row of the methods table.

    Attributes:
        name (str): recipe name, e.g. ``"maad-ail"``.
        reward (str): where PPO's reward comes from; ``"none"`` for offline methods.
        regularizer (str): ``"kl_idm"`` (MAAD), ``"bc"`` (GAIL-BC, on true expert actions) or ``"none"``.
        discriminator_inputs (str): ``"ss"`` for D(s, s'), ``"sa"`` for D(s, a).
        uses_expert_actions (bool): whether the method may read the demos' actions.
        online (bool): whether it interacts with the env (PPO-based) or trains offline.
        learner (str): the RL algorithm that updates the policy: ``"ppo"`` (every method of the
            paper) or ``"sac"`` (the off-policy expert trainer, env reward only).
    """

    name: str
    reward: Reward
    regularizer: Regularizer = "none"
    discriminator_inputs: Literal["ss", "sa"] = "ss"
    uses_expert_actions: bool = False
    online: bool = True
    learner: Literal["ppo", "sac"] = "ppo"

    @property
    def needs_idm(self) -> bool:
        return self.regularizer == "kl_idm" or self.name == "bco"

    @property
    def needs_demos(self) -> bool:
        return self.reward != "env"


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("ppo", "env"),
        Method("sac", "env", learner="sac"),
        Method("maad-ail", "adversarial", "kl_idm"),
        Method("gaifo", "adversarial"),
        Method("maad-tm", "trajectory_matching", "kl_idm"),
        Method("tmo", "trajectory_matching"),
        Method("maad-ot", "optimal_transport", "kl_idm"),
        Method("oto", "optimal_transport"),
        Method("gail-bc", "adversarial", "bc", discriminator_inputs="sa", uses_expert_actions=True),
        Method("bc", "none", uses_expert_actions=True, online=False),
        Method("bco", "none", online=False),
    )
}


def get_method(name: str) -> Method:
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r}; known methods: {sorted(METHODS)}.") from None
