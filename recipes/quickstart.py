"""The quickstart: ``python recipes/quickstart.py`` (any override of recipes/train.py works here too)."""
from __future__ import annotations

import hydra
from omegaconf import DictConfig

from config_check import check_argv_or_exit
from train import run


@hydra.main(config_path="configs", config_name="quickstart", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run(cfg)


if __name__ == "__main__":
    check_argv_or_exit("quickstart")
    main()
