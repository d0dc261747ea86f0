"""Classical baselines (SPEC 9): ORCA-F and APF-F, built from their conf/method/<name>.yaml."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from formation.methods import scenario_params
from formation.policies.base import Policy

BASELINES = ("orca_f", "apf_f")
__all__ = ["BASELINES", "make_baseline", "scenario_params"]


def make_baseline(name: str, cfg: Mapping[str, Any], env_cfg: Any) -> Policy:
    """The baseline policy `name` with the gains of `cfg` (a conf/method dict) for the world `env_cfg`."""
    cfg = scenario_params(cfg, getattr(env_cfg, "scenario", ""))
    if name == "orca_f":
        from formation.baselines.orca_f import OrcaFPolicy

        return OrcaFPolicy(cfg, env_cfg)
    if name == "apf_f":
        from formation.baselines.apf_f import ApfFPolicy

        return ApfFPolicy(cfg, env_cfg)
    raise ValueError(f"unknown baseline {name!r}; options: {', '.join(BASELINES)}")
