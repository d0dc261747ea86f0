"""One factory for every method, so evaluation, recording and the viewer never ask which one they run."""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Collection, Mapping
from typing import Any

from omegaconf import DictConfig, OmegaConf

from formation.env import ConfigError, EnvConfig
from formation.policies.base import Policy

_NOTED: set[tuple[str, Any, Any]] = set()  # the notes this run printed (a robustness grid asks once per cell)


def scenario_params(cfg: Mapping[str, Any], scenario: str, given: Collection[str] = ()) -> dict[str, Any]:
    """A method's parameters (a conf/method dict) with its `per_scenario[scenario]` entries applied: values
    tuned for one world do not carry over to another (APF-F's gains, a learned policy's checkpoint in the
    0.3-scale arena), so a method config may name some per scenario. Unknown keys fail. The keys in ``given``
    were set by the user for this very config (:func:`method_keys_given`): their values win over the tuned ones."""
    per = dict(cfg.get("per_scenario") or {})
    params = {k: v for k, v in cfg.items() if k != "per_scenario"}
    unknown = set(per.get(scenario) or {}) - set(params)
    if unknown:
        raise ValueError(f"per_scenario.{scenario}: unknown key(s) {sorted(unknown)}")
    for key, value in (per.get(scenario) or {}).items():
        if key in given:
            if value != params[key] and ("per_scenario", key, scenario) not in _NOTED:
                _NOTED.add(("per_scenario", key, scenario))
                print(f"note: method.{key}={params[key]} (command line) replaces per_scenario.{scenario}'s {value}",
                      file=sys.stderr)
            continue
        params[key] = value
    return params


def command_line_keys() -> set[str]:
    """The keys this run's command line set (``key=...``, ``+key=...``, ``++key=...``, ``~key``)."""
    return {o.split("=", 1)[0].lstrip("+~") for o in command_line_overrides()}


def method_keys_given() -> set[str]:
    """The ``method.<key>`` settings this run's command line gave: they belong to the run's own method config,
    not to another one composed for it (a distillation's teacher, a shield loss's masks)."""
    return {k.removeprefix("method.") for k in command_line_keys() if k.startswith("method.")}


def compose_with(cfg: DictConfig, group: str, name: str, key: str) -> DictConfig:
    """The config composed with ``<group>=<name>`` for cfg's scenario (a fresh composition: command-line
    overrides of that group stay with cfg), e.g. a distillation's teacher method; ``key`` names the setting in
    the error for an unknown option."""
    from hydra import compose
    from hydra.core.global_hydra import GlobalHydra

    from formation import group_file
    from formation.env.config import CONF_DIR

    try:
        group_file(group, name)
    except ConfigError as err:
        raise ConfigError(f"{key}={name!r}: {err}") from None
    overrides = [f"{group}={name}", f"scenario={cfg.scenario.name}"]
    if GlobalHydra.instance().is_initialized():  # under run.py
        return compose("config", overrides=overrides)
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides=overrides)


def env_for_method(policy: Policy, env_cfg: EnvConfig, keep_k: bool = False) -> EnvConfig:
    """The world a method is evaluated in: a learned policy sees as many entity slots as it was trained on
    (K is part of its observation); everything else, the episodes included, is unchanged. ``keep_k``: the K of
    ``env_cfg`` stays (the user asked for it: a sensing ablation)."""
    k = getattr(policy, "max_entities", None)
    if k is not None and k != env_cfg.max_entities and not keep_k:
        return dataclasses.replace(env_cfg, max_entities=int(k))
    return env_cfg


def _multirun() -> bool:
    """Whether this is a job of a Hydra sweep (``python run.py -m ...``)."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    try:
        return HydraConfig.get().mode == RunMode.MULTIRUN
    except ValueError:  # not under Hydra
        return False


def command_line_overrides() -> list[str]:
    """This run's command-line overrides (``key=value``, ``+key=...``, ...); none outside Hydra."""
    from hydra.core.hydra_config import HydraConfig

    try:
        return list(HydraConfig.get().overrides.task)
    except ValueError:  # not under Hydra (tests, notebooks)
        return []


def run_label(cfg: DictConfig) -> str:
    """The name results.json, robustness.csv and the report tables give this run: eval.label, or the method's."""
    label = cfg.eval.get("label")
    if label is None:
        return str(cfg.method.name)
    if not isinstance(label, str) or not label.strip() or "," in label or "/" in label:
        raise ConfigError(f"eval.label={label!r}: give a non-empty name without ',' or '/' "
                          "(report --paired takes two labels separated by a comma)")
    label = label.strip()
    from formation.env.config import CONF_DIR
    from formation.report import METHOD_LABELS

    if label != cfg.method.name and (CONF_DIR / "method" / f"{label}.yaml").is_file():
        raise ConfigError(f"eval.label={label!r} is another method's name: the tables (and --compare-to-paper) "
                          f"would take this {cfg.method.name} run for {label}; choose a new name")
    shown = [m for m, name in METHOD_LABELS.items() if name == label and m != cfg.method.name]
    if shown:
        raise ConfigError(f"eval.label={label!r} is how the tables name {shown[0]}: its rows and this run's would "
                          "read the same; choose a new name")
    return label


def command_line_sets(key: str) -> bool:
    """Whether this run's command line set ``key`` (:func:`command_line_keys`)."""
    return key in command_line_keys()


def new_run() -> None:
    """Forget the notes printed so far: a sweep's next job prints its own (run.py calls this for every job)."""
    _NOTED.clear()


def sensed_env(policy: Policy, env_cfg: EnvConfig) -> EnvConfig:
    """env_for_method, keeping a K the command line set (``env.max_entities=<k>``), with a note once per run."""
    keep = command_line_sets("env.max_entities")
    k = getattr(policy, "max_entities", None)
    if keep and k is not None and k != env_cfg.max_entities and (policy.name, k, env_cfg.max_entities) not in _NOTED:
        _NOTED.add((policy.name, k, env_cfg.max_entities))
        print(f"note: env.max_entities={env_cfg.max_entities}: {policy.name} was trained on the {k} nearest "
              f"entities and sees {env_cfg.max_entities} here", file=sys.stderr)
    return env_for_method(policy, env_cfg, keep_k=keep)


def make_method(cfg: DictConfig, env_cfg: EnvConfig) -> Policy:
    """The Policy named by cfg.method.name, built from its config (learned ones load a checkpoint)."""
    name = cfg.method.name
    params: dict[str, Any] = OmegaConf.to_container(cfg.method, resolve=True)  # type: ignore[assignment]
    if params.get("kind") != "learned" and OmegaConf.select(cfg, "eval.checkpoint"):
        # a baseline has no weights: a single run's numbers would pass for the checkpoint's; in a sweep the
        # setting is meant for its learned jobs (results.json records no checkpoint for this one)
        if not _multirun():
            raise ConfigError(f"eval.checkpoint={cfg.eval.checkpoint}: method={name} has no weights to load; "
                              "evaluate the checkpoint with the learned method it was trained as (e.g. method=ours)")
        print(f"note: method={name} has no weights: eval.checkpoint is for the sweep's learned jobs", file=sys.stderr)
    if name == "straight":
        from formation.baselines import check_baseline_settings
        from formation.baselines.straight import StraightPolicy

        check_baseline_settings(params)
        return StraightPolicy(env_cfg.max_speed, params["goal_gain"], params["formation_gain"])
    if params.get("kind") == "learned":  # ours, mappo, ours_edge, or any config of that kind
        from formation.policies.learned import load_learned_policy

        return load_learned_policy(cfg, env_cfg)
    if params.get("kind") == "baseline":
        from formation.baselines import make_baseline

        return make_baseline(name, params, env_cfg)
    raise ConfigError(f"unknown method {name!r}")
