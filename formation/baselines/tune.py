"""Tuning runs for the baselines (docs/baselines.md): score one gain setting on training seeds.

    python -m formation.baselines.tune orca_f --seeds 1000,1001,1002 --cfg '{"formation_gain": 0.5}'

Composes method=<name> as run.py does (a variant file, ``defaults: [apf_f, _self_]`` with its own name and
gains, tunes its built-in controller from the variant's values; ``--config-dir`` adds a folder of your own
method files), applies the JSON overrides, runs `make_env(scenario, num_envs=episodes,
seed=seed)` until every world has finished one episode and counts only each world's first episode (so the
episodes are 0..episodes-1 of the seed, as in the evaluation). Seeds >= 1000 are training seeds; the
evaluation seed 0 is refused unless --allow-eval-seed is given. One JSON line per (seed, scenario).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf

from formation import group_options, make_env
from formation.baselines import BASELINES, make_baseline
from formation.env import CAUSES, ConfigError
from formation.env.config import CONF_DIR
from formation.methods import METHOD_FILE_KEYS


def method_config(name: str, overrides: dict[str, Any] | None = None,
                  config_dir: str | Path | None = None) -> dict[str, Any]:
    """The composed config of method=<name> (its defaults list resolved, as run.py composes it) as a dict, with
    overrides applied; ``config_dir``: a folder of one's own ``method/<name>.yaml`` files, as run.py's
    --config-dir. A method that is not a built-in baseline controller is refused in one line."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    search = [f"hydra.searchpath=[file://{Path(config_dir).resolve()}]"] if config_dir else []
    GlobalHydra.instance().clear()
    options = set(group_options("method"))
    if config_dir:
        options |= {p.stem for p in (Path(config_dir) / "method").glob("*.yaml")}
    if name not in options:
        raise ValueError(f"unknown method {name!r}; options: {', '.join(sorted(options))}")
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        composed = compose("config", overrides=[f"method={name}", *search]).method
    cfg: dict[str, Any] = OmegaConf.to_container(composed, resolve=True)  # type: ignore[assignment]
    controller = cfg.get("controller", name)
    if cfg.get("kind") != "baseline" or controller not in set(BASELINES) - {"straight"}:  # straight has no gains
        raise ValueError(f"method {name!r} is not a tunable baseline (kind: baseline with controller orca_f or "
                         f"apf_f); it is kind {cfg.get('kind')!r}, controller {controller!r}")
    overrides = dict(overrides or {})
    unknown = sorted(set(overrides) - set(cfg))
    if unknown:  # a misspelt key would run the yaml's value under the row's label
        raise ValueError(f"--cfg: {name} has no setting {', '.join(unknown)}; options: "
                         f"{', '.join(k for k in cfg if k not in METHOD_FILE_KEYS)}")
    cfg.update(overrides)
    for per in (cfg.get("per_scenario") or {}).values():  # an override wins over a scenario's tuned value too
        for key in overrides:
            (per or {}).pop(key, None)
    return cfg


@torch.no_grad()
def score(name: str, cfg: dict[str, Any], scenario: str, seed: int, episodes: int = 100) -> dict[str, Any]:
    """Outcome counts, mean time to goal of the successes, mean formation error, and timings."""
    env = make_env(scenario, num_envs=episodes, seed=seed)
    obs, _ = env.reset(seed=seed)
    policy = make_baseline(cfg.get("controller", name), cfg, env.cfg, given=())
    policy.reset(None)
    finished = torch.zeros(episodes, dtype=torch.bool)
    cause = torch.full((episodes,), -1, dtype=torch.long)
    time_s, f_err = torch.zeros(episodes), torch.zeros(episodes)
    t_policy = t_env = 0.0
    steps = 0
    while not bool(finished.all()):
        t0 = time.perf_counter()
        action = policy.act(obs)
        t1 = time.perf_counter()
        obs, _, _, _, info = env.step(action)
        t_policy, t_env, steps = t_policy + t1 - t0, t_env + time.perf_counter() - t1, steps + 1
        new = info["done"] & ~finished
        if bool(new.any()):
            ep = info["episode"]
            cause[new], time_s[new], f_err[new] = ep["cause"][new], ep["time_s"][new], ep["formation_error"][new]
            finished |= new
        policy.reset(info["done"])
    success = cause == CAUSES.index("success")
    out: dict[str, Any] = {c: int((cause == i).sum()) for i, c in enumerate(CAUSES)}
    out["time_s"] = float(time_s[success].mean()) if bool(success.any()) else math.nan
    out["formation_error"] = round(float(f_err.mean()), 4)
    out.update(steps=steps, policy_s=round(t_policy, 2), env_s=round(t_env, 2))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("name", help="orca_f, apf_f or a variant of one (a conf/method file with controller: ...)")
    ap.add_argument("--config-dir", help="a folder with method/<name>.yaml files of your own (as run.py's)")
    ap.add_argument("--seeds", default="1000", help="comma-separated training seeds (>= 1000)")
    ap.add_argument("--scenarios", default="sparse,medium,dense")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--cfg", default="{}", help="JSON overrides of conf/method/<name>.yaml")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--allow-eval-seed", action="store_true", help="permit seeds < 1000 (evaluation seeds)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    seeds = [int(s) for s in args.seeds.split(",")]
    if any(s < 1000 for s in seeds) and not args.allow_eval_seed:
        ap.error("seeds below 1000 are evaluation seeds; tune on training seeds (>= 1000)")
    try:
        try:
            overrides = json.loads(args.cfg)
        except json.JSONDecodeError as err:
            raise ValueError(f"--cfg {args.cfg!r}: not JSON ({err})") from None
        if not isinstance(overrides, dict):
            raise ValueError(f"--cfg {args.cfg}: a JSON object of settings, e.g. '{{\"formation_gain\": 1.0}}'")
        cfg = method_config(args.name, overrides, args.config_dir)
    except (ValueError, ConfigError) as err:  # one line
        ap.error(str(err))
    for seed in seeds:
        for scenario in args.scenarios.split(","):
            row = {"method": args.name, "overrides": overrides, "seed": seed, "scenario": scenario}
            row.update(score(args.name, cfg, scenario, seed, args.episodes))
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
