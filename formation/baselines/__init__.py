"""Classical baselines (SPEC 9): ORCA-F and APF-F, built from their conf/method/<name>.yaml."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from formation.policies.base import Policy

BASELINES = ("orca_f", "apf_f")


def scenario_params(cfg: Mapping[str, Any], scenario: str) -> dict[str, Any]:
    """cfg with its `per_scenario[scenario]` entries applied: gains tuned for one world (a length scale) do not
    carry over to another, e.g. the 0.3-scale arena, so a method config may name its values per scenario."""
    per = dict(cfg.get("per_scenario") or {})
    params = {k: v for k, v in cfg.items() if k != "per_scenario"}
    unknown = set(per.get(scenario) or {}) - set(params)
    if unknown:
        raise ValueError(f"per_scenario.{scenario}: unknown key(s) {sorted(unknown)}")
    params.update(per.get(scenario) or {})
    return params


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
