"""What several test modules share: composing the project's Hydra config (conf/)."""

from __future__ import annotations

from hydra import compose, initialize_config_module


def compose_config(*overrides: str, hydra: bool = False):
    """The composed ``config`` with ``overrides``; ``hydra`` also returns the hydra node."""
    with initialize_config_module(config_module="pireps_torch.conf", version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides), return_hydra_config=hydra)
