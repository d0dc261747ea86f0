"""Classical baselines (SPEC 9): ORCA-F and APF-F, built from their conf/method/<name>.yaml."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from formation.env import config_number
from formation.methods import scenario_params
from formation.policies.base import Policy

BASELINES = ("orca_f", "apf_f")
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
        if key in cfg:
            config_number(f"method.{key}", cfg[key], kind, **bounds)


def make_baseline(name: str, cfg: Mapping[str, Any], env_cfg: Any) -> Policy:
    """The baseline policy `name` with the gains of `cfg` (a conf/method dict) for the world `env_cfg`."""
    cfg = scenario_params(cfg, getattr(env_cfg, "scenario", ""))
    check_baseline_settings(cfg)
    if name == "orca_f":
        from formation.baselines.orca_f import OrcaFPolicy

        return OrcaFPolicy(cfg, env_cfg)
    if name == "apf_f":
        from formation.baselines.apf_f import ApfFPolicy

        return ApfFPolicy(cfg, env_cfg)
    raise ValueError(f"unknown baseline {name!r}; options: {', '.join(BASELINES)}")
