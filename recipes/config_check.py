"""Reject misspelled or unknown config keys before Hydra runs, naming the valid ones."""
from __future__ import annotations

import sys
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
GROUPS = ("method", "env")


class ConfigKeyError(KeyError):
    pass


def _overrides(argv: list[str]) -> list[str]:
    return [a for a in argv if "=" in a and not a.startswith("-")]


def _compose(group_choices: list[str], config_name: str) -> DictConfig:
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name=config_name, overrides=group_choices)


def check_overrides(argv: list[str], config_name: str = "config") -> None:
    """Raise :class:`ConfigKeyError` for an override whose key the composed config lacks."""
    overrides = _overrides(argv)
    plain = [o for o in overrides if not o.startswith(("+", "~", "hydra.", "++"))]
    choices = []
    for o in plain:
        key, value = o.split("=", 1)
        if key in GROUPS:
            choices.append(f"{key}={value.split(',')[0]}")
    cfg = _compose(choices, config_name)
    for o in plain:
        key = o.split("=", 1)[0]
        if key in GROUPS:
            continue
        parent, _, leaf = key.rpartition(".")
        node = OmegaConf.select(cfg, parent) if parent else cfg
        if not isinstance(node, DictConfig) or leaf not in node:
            valid = sorted(node.keys()) if isinstance(node, DictConfig) else sorted(cfg.keys())
            where = f"'{parent}'" if parent else "the top level"
            raise ConfigKeyError(
                f"unknown config key '{key}'. Valid keys at {where}: {', '.join(map(str, valid))}."
            )


def check_argv_or_exit(config_name: str = "config") -> None:
    try:
        check_overrides(sys.argv[1:], config_name)
    except ConfigKeyError as err:
        print(f"error: {err.args[0]}", file=sys.stderr)
        raise SystemExit(2) from None
