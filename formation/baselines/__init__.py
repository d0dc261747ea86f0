"""Classical baselines (SPEC 9): ORCA-F and APF-F, and the no-avoidance reference `straight`, built from their
conf/method/<name>.yaml."""

from __future__ import annotations

from collections.abc import Collection, Mapping
from typing import Any

from formation.env import config_number
from formation.methods import scenario_params
from formation.policies.base import Policy

BASELINES = ("orca_f", "apf_f", "straight")  # built-in controllers (method.controller)
__all__ = ["BASELINES", "make_baseline", "scenario_params"]


# What each baseline setting may be (a bad one failed deep inside, e.g. time_horizon=0 as a division by zero, or
# ran on with nonsense, e.g. a negative horizon): its kind and bounds, for config_number.
_POSITIVE = (float, {"above": 0})
_NON_NEGATIVE = (float, {"at_least": 0})
_BOUNDS = {
    **dict.fromkeys(("time_horizon", "time_horizon_obst", "time_horizon_wall", "neighbor_dist", "min_gap",
                     "agent_influence", "dynamic_influence", "static_influence", "wall_influence"), _POSITIVE),
    **dict.fromkeys(("goal_gain", "formation_gain", "agent_margin", "obstacle_margin", "wall_margin",
                     "agent_gain", "dynamic_gain", "static_gain", "wall_gain"), _NON_NEGATIVE),
    "max_neighbors": (int, {"at_least": 1}),
}


def check_baseline_settings(cfg: Mapping[str, Any]) -> None:
    """One-line ConfigError for the first baseline setting of ``cfg`` out of its range (see _BOUNDS)."""
    for key, (kind, bounds) in _BOUNDS.items():
        if cfg.get(key) is not None:  # None: the default (neighbor_dist: the sensing radius)
            config_number(f"method.{key}", cfg[key], kind, **bounds)


def make_baseline(name: str, cfg: Mapping[str, Any], env_cfg: Any, given: Collection[str] | None = None) -> Policy:
    """The baseline policy `name` with the gains of `cfg` (a conf/method dict) for the world `env_cfg`; a setting
    `cfg` leaves out is conf/method/<name>.yaml's (the tuned one, as run.py has it), not the classes' RVO2-like
    starting values, which scored 27 % dense where the tuned ORCA-F scores 73 % (docs/baselines.md)."""
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; options: {', '.join(BASELINES)}")
    from omegaconf import OmegaConf

    from formation.env import ConfigError
    from formation.env.config import CONF_DIR

    tuned = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "method" / f"{name}.yaml"), resolve=True)
    from formation.methods import METHOD_FILE_KEYS, method_keys_given

    unknown = sorted(set(cfg) - set(tuned) - set(METHOD_FILE_KEYS))
    if unknown:  # a misspelt gain (+method.goal_gian=3) ran the tuned value under the method's name
        raise ConfigError(f"method.{unknown[0]}: not a setting of the {name} controller; its settings: "
                          + ", ".join(k for k in tuned if k not in METHOD_FILE_KEYS))

    # what the user set (None: the run's command line) wins over the tuned per-scenario values
    cfg = scenario_params({**tuned, **cfg}, getattr(env_cfg, "scenario", ""),  # type: ignore[dict-item]
                          method_keys_given() if given is None else given)
    check_baseline_settings(cfg)
    if name == "orca_f":
        from formation.baselines.orca_f import OrcaFPolicy

        return OrcaFPolicy(cfg, env_cfg)
    if name == "apf_f":
        from formation.baselines.apf_f import ApfFPolicy

        return ApfFPolicy(cfg, env_cfg)
    from formation.baselines.straight import StraightPolicy  # the last of BASELINES

    return StraightPolicy(env_cfg.max_speed, cfg["goal_gain"], cfg["formation_gain"])
