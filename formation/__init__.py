"""Formation: multi-robot formation control with dynamic obstacle avoidance.

`make_env` is the entry point for users who bring their own learner; `run.py` is the Hydra app.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf

from formation.env import CAUSES, ConfigError, EnvConfig, FormationEnv, build_env_config
from formation.env.config import CONF_DIR

__all__ = ["CAUSES", "ConfigError", "EnvConfig", "FormationEnv", "load_env_config", "make_env"]


def group_options(group: str) -> list[str]:
    """The options of a config group: conf/<group>/'s files and, under run.py, those of every folder on Hydra's
    search path (a ``--config-dir`` of the user's own methods)."""
    from hydra.core.global_hydra import GlobalHydra

    options = {p.stem for p in (CONF_DIR / group).glob("*.yaml")}
    if GlobalHydra.instance().is_initialized():
        options |= set(GlobalHydra.instance().config_loader().get_group_options(group))
    return sorted(options)


def group_file(group: str, name: str) -> Path:
    """conf/<group>/<name>.yaml, or a one-line ConfigError naming the options."""
    path = CONF_DIR / group / f"{name}.yaml"
    if not path.is_file():
        options = sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))
        raise ConfigError(f"unknown {group} {name!r}; options: {', '.join(options)}")
    return path


def load_env_config(scenario: str = "dense", reward: str = "paper", env: str = "default", robot: str = "mecanum",
                    **overrides: Any) -> EnvConfig:
    """EnvConfig from conf/ by group option names, with keyword overrides of env/scenario/reward keys."""
    return build_env_config(OmegaConf.load(group_file("env", env)), OmegaConf.load(group_file("scenario", scenario)),
                            OmegaConf.load(group_file("reward", reward)), OmegaConf.load(group_file("robot", robot)),
                            given=(), **overrides)  # the files' values: a command line's env.* is not theirs


def make_env(scenario: str = "dense", num_envs: int = 300, seed: int = 0, device: str | torch.device = "cpu",
             **overrides: Any) -> FormationEnv:
    """Batched environment of `num_envs` worlds of `scenario` (empty, sparse, medium, dense, extreme, arena).

    `seed` is a whole number in [0, 2**32) (ValueError otherwise). Overrides name keys of conf/env,
    conf/scenario or conf/reward, e.g. `make_env("sparse", num_dynamic=3, max_dynamic=15,
    terminate_on_collision=False)`. Call `reset()` before stepping.
    """
    return FormationEnv(load_env_config(scenario, **overrides), num_envs=num_envs, seed=seed, device=device)
