"""One factory for every method, so evaluation, recording and the viewer never ask which one they run."""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from formation.env import ConfigError, EnvConfig
from formation.env.config import command_line_keys, run_choice
from formation.policies.base import Policy

# the keys of a conf/method file that say what the method is, not settings passed to its controller
METHOD_FILE_KEYS = ("name", "kind", "controller", "_target_", "per_scenario")
_NOTED: set[tuple[Any, ...]] = set()  # the notes this run printed (a robustness grid asks once per cell)


def scenario_params(cfg: Mapping[str, Any], scenario: str, given: Collection[str] = ()) -> dict[str, Any]:
    """A method's parameters (a conf/method dict) with its `per_scenario[scenario]` entries applied: values
    tuned for one world do not carry over to another (APF-F's gains, a learned policy's checkpoint in the
    0.3-scale arena), so a method config may name some per scenario. Unknown keys fail. The keys in ``given``
    were set by the user for this very config (:func:`method_keys_given`): their values win over the tuned ones."""
    per = dict(cfg.get("per_scenario") or {})
    params = {k: v for k, v in cfg.items() if k != "per_scenario"}
    unknown = set(per.get(scenario) or {}) - set(params)
    if unknown:
        raise ConfigError(f"per_scenario.{scenario}: unknown key(s) {sorted(unknown)}")
    for key, value in (per.get(scenario) or {}).items():
        if key in given:
            if value != params[key] and ("per_scenario", key, scenario) not in _NOTED:
                _NOTED.add(("per_scenario", key, scenario))
                print(f"note: method.{key}={params[key]} (command line) replaces per_scenario.{scenario}'s {value}",
                      file=sys.stderr)
            continue
        params[key] = value
    return params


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

    from formation import group_options
    from formation.env.config import CONF_DIR

    if name not in (options := group_options(group)):
        raise ConfigError(f"{key}={name!r}: unknown {group} {name!r}; options: {', '.join(options)}")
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


def run_label(cfg: DictConfig) -> str:
    """The name results.json, robustness.csv and the report tables give this run: eval.label, or the method's."""
    label = cfg.eval.get("label")
    if label is None:
        return str(cfg.method.name)
    if not isinstance(label, str) or not label.strip() or "," in label or "/" in label:
        raise ConfigError(f"eval.label={label!r}: give a non-empty name without ',' or '/' "
                          "(report --paired takes two labels separated by a comma)")
    label = label.strip()
    from formation import group_options
    from formation.report import METHOD_LABELS

    if label not in (cfg.method.name, run_choice("method")) and label in group_options("method"):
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


def move_hydra_folder_into(run_dir: Path) -> None:
    """A resume trains on in the run it resumes, so Hydra's fresh folder for it (under outputs/, holding only the
    resume's .hydra/ and run.log) goes into that run, as ``<run>/resumes/<its time>``: no second folder to tell
    apart from the run, and the run's own .hydra/ keeps the command that started it. A rename, so the open run.log
    follows; a -m job, a hydra.run.dir the user gave (a folder of theirs) and a run outside Hydra stay as they are."""
    from hydra.core.hydra_config import HydraConfig

    try:
        hydra = HydraConfig.get()
    except ValueError:  # not under Hydra
        return
    if _multirun() or any(o.split("=", 1)[0].lstrip("+") == "hydra.run.dir" for o in hydra.overrides.hydra):
        return
    hydra_dir = Path(hydra.runtime.output_dir).resolve()
    run_dir = run_dir.resolve()
    if hydra_dir == run_dir or run_dir in hydra_dir.parents:
        return
    target = run_dir / "resumes" / hydra_dir.name
    try:
        target.parent.mkdir(exist_ok=True)
        hydra_dir.rename(target)
    except OSError as err:  # another file system, a name taken: the folder stays, and the run says where
        print(f"note: the resume's Hydra folder stays in {hydra_dir} ({err.strerror})", file=sys.stderr)
        return
    cwd = Path(hydra.runtime.cwd).resolve()
    for folder in hydra_dir.parents:  # outputs/<mode>/<method>_<scenario>/ and up, where this run made them
        if folder == cwd or cwd not in folder.parents:
            break
        try:
            folder.rmdir()  # only if empty
        except OSError:
            break


def new_run() -> None:
    """Forget the notes printed so far: a sweep's next job prints its own (run.py calls this for every job)."""
    _NOTED.clear()


def check_team_size(policy: Policy, env_cfg: EnvConfig) -> None:
    """A note, once per run, when a learned policy plays another team size than it was trained with: its actor
    is per agent, so it runs, but the result is a generalisation test, not the trained setting. Separate actors
    (one per agent index) play their trained team size only: another is a ConfigError."""
    n = getattr(policy, "trained_agents", None)
    actor = getattr(policy, "actor", None)
    if n is not None and n != env_cfg.num_agents and actor is not None and not getattr(actor, "shared", True):
        raise ConfigError(f"env.num_agents={env_cfg.num_agents}: {policy.name}'s checkpoint has separate actors for "
                          f"{n} agents (network.shared_actor=false), one per agent index, so it plays {n} agents only")
    if n is not None and n != env_cfg.num_agents and ("agents", policy.name, n, env_cfg.num_agents) not in _NOTED:
        _NOTED.add(("agents", policy.name, n, env_cfg.num_agents))
        print(f"note: env.num_agents={env_cfg.num_agents}: {policy.name} was trained with {n} agents (its actor acts "
              "per agent, so it runs; this measures how it generalises to another team size)", file=sys.stderr)


def sensed_env(policy: Policy, env_cfg: EnvConfig) -> EnvConfig:
    """env_for_method, keeping a K the command line set (``env.max_entities=<k>``), with a note once per run
    (and :func:`check_team_size`'s)."""
    check_team_size(policy, env_cfg)
    keep = command_line_sets("env.max_entities")
    k = getattr(policy, "max_entities", None)
    key = ("slots", policy.name, k, env_cfg.max_entities)
    if keep and k is not None and k != env_cfg.max_entities and key not in _NOTED:
        _NOTED.add(key)
        print(f"note: env.max_entities={env_cfg.max_entities}: {policy.name} was trained on the {k} nearest "
              f"entities and sees {env_cfg.max_entities} here", file=sys.stderr)
    return env_for_method(policy, env_cfg, keep_k=keep)


def make_method(cfg: DictConfig, env_cfg: EnvConfig, given: Collection[str] | None = None) -> Policy:
    """The Policy of cfg.method, by its ``kind``: ``learned`` loads a checkpoint, ``baseline`` builds the
    built-in ``controller`` (orca_f, apf_f, straight; default: the config's name), ``python`` instantiates the
    user's ``_target_`` class. The policy carries the config's ``name``, so a variant (a new conf/method file
    with its own name) is told apart in results, recordings and tables. ``given``: the method keys the user set
    for this config (None: the run's command line, for the run's own method; () for one composed beside it)."""
    name = cfg.method.name
    params: dict[str, Any] = OmegaConf.to_container(cfg.method, resolve=True)  # type: ignore[assignment]
    kind = params.get("kind")
    if kind != "learned" and OmegaConf.select(cfg, "eval.checkpoint"):
        # a baseline has no weights: a single run's numbers would pass for the checkpoint's; in a sweep the
        # setting is meant for its learned jobs (results.json records no checkpoint for this one)
        if not _multirun():
            raise ConfigError(f"eval.checkpoint={cfg.eval.checkpoint}: method={name} has no weights to load; "
                              "evaluate the checkpoint with the learned method it was trained as (e.g. method=ours)")
        print(f"note: method={name} has no weights: eval.checkpoint is for the sweep's learned jobs", file=sys.stderr)
    if kind == "learned":  # ours, mappo, ours_edge, or any config of that kind
        from formation.policies.learned import load_learned_policy

        return load_learned_policy(cfg, env_cfg, given=given)
    if kind == "baseline":
        from formation.baselines import BASELINES, make_baseline

        controller = params.get("controller", name)
        if controller not in BASELINES:
            why = "method.controller" if "controller" in params else "method.name (no method.controller given)"
            raise ConfigError(f"{why}={controller!r}: not a built-in baseline; options: {', '.join(BASELINES)} "
                              "(a controller of your own: kind: python with _target_, docs/CONTRACTS.md)")
        policy = make_baseline(controller, params, env_cfg, given=given)
    elif kind == "python":
        policy = _python_method(params, env_cfg, method_keys_given() if given is None else given)
    else:
        raise ConfigError(f"method={name}: method.kind={kind!r}; options: learned, baseline, python")
    policy.name = str(name)
    return policy


def _python_method(params: dict[str, Any], env_cfg: EnvConfig, given: Collection[str]) -> Policy:
    """``_target_(env_cfg=env_cfg, **settings)``: the user's Policy class with the config's other keys (after
    its ``per_scenario`` entries for this scenario) as keyword arguments."""
    import importlib
    import inspect

    target = params.get("_target_")
    module_name, _, class_name = target.rpartition(".") if isinstance(target, str) else ("", "", "")
    if not module_name or not class_name:
        raise ConfigError(f"method={params.get('name')}: kind: python needs _target_: <module>.<Class> (a "
                          f"formation.policies.Policy subclass), not {target!r}")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:  # the user's module, or one it imports, is not found
        raise ConfigError(f"method._target_={target!r}: cannot import {module_name} ({type(err).__name__}: {err}); "
                          "is its folder on PYTHONPATH?") from None
    cls = getattr(module, class_name, None)
    if cls is None:
        raise ConfigError(f"method._target_={target!r}: {module_name} has no {class_name}")
    if not (isinstance(cls, type) and issubclass(cls, Policy)):
        raise ConfigError(f"method._target_={target!r}: not a subclass of formation.policies.Policy")
    settings = {k: v for k, v in scenario_params(params, str(env_cfg.scenario), given).items()
                if k not in METHOD_FILE_KEYS}
    try:  # the settings are checked against the signature, so that an error inside the class keeps its traceback
        inspect.signature(cls).bind(env_cfg=env_cfg, **settings)
    except TypeError as err:  # a setting the class does not take, or one it needs and the config lacks
        raise ConfigError(f"method._target_={target}: {err} (its settings are the method file's other keys)") from None
    return cls(env_cfg=env_cfg, **settings)
