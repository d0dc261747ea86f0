"""Formation's command line: `python run.py method=ours scenario=dense [mode=eval|train|distill|export|robustness]`.

Hydra composes conf/ (see conf/config.yaml); outputs go to the Hydra run folder under outputs/.
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.errors import CompactHydraException
from omegaconf import DictConfig

from formation.env import ConfigError, build_env_config, config_number

# what run.py checks against the config files itself (env, reward and the methods check their own)
CHECKED_HERE = ("mode", "seed", "device", "threads", "viewer", "export", "eval", "train", "distill", "robustness")


# the config groups a mode never reads: set on its command line, they would change nothing
UNREAD_GROUPS = {"eval": ("reward", "train", "network", "distill", "robustness", "export"),
                 "robustness": ("reward", "train", "network", "distill", "export"),
                 "export": ("reward", "train", "distill", "robustness")}


class SweepJobFailed(CompactHydraException):
    """A job of a -m sweep that failed on bad input: Hydra runs the sweep's other jobs, then stops with this
    one line (a sys.exit in a job ended the whole sweep there)."""


def check_device(name: str, value: object) -> None:
    """A one-line ConfigError unless ``value`` names a torch device this machine has."""
    try:
        device = torch.device(str(value))
    except RuntimeError:
        raise ConfigError(f"{name}={value!r}: not a torch device (cpu, cuda, cuda:0, ...)") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"{name}={value}: this machine has no CUDA device (torch.cuda.is_available() is false); "
                          "use cpu")
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        raise ConfigError(f"{name}={value}: this machine has {torch.cuda.device_count()} CUDA device(s)")


def check_run(cfg: DictConfig) -> None:
    """What the command line set, against the same config files without it: unknown keys, values of the wrong
    kind, a device this machine lacks, and a sweep preset given without -m (which ran one job silently)."""
    from hydra import compose
    from hydra.types import RunMode
    from omegaconf import OmegaConf

    from formation.env.config import check_settings, command_line_keys

    hydra_cfg = HydraConfig.get()
    unpinned = set(OmegaConf.select(hydra_cfg, "sweeper.params") or {}) - command_line_keys()
    if hydra_cfg.mode != RunMode.MULTIRUN and unpinned:  # (a sweep job's recorded command pins them all)
        raise ConfigError(f"hydra.sweeper.params ({', '.join(sorted(unpinned))}) only sweep with -m (python run.py "
                          "-m ...): this single run would ignore them")
    # the same config files without the other overrides: the command line's group choices, + ones included
    groups = [o for o in hydra_cfg.overrides.task if o.split("=", 1)[0].lstrip("+~") in hydra_cfg.runtime.choices]
    try:
        base = OmegaConf.to_container(compose(hydra_cfg.job.config_name, overrides=groups), resolve=True)
    except Exception as err:  # noqa: BLE001 - a composition this check cannot redo: Hydra composed the run itself
        print(f"note: the command line is not checked against the config files ({type(err).__name__})",
              file=sys.stderr)
        return
    given = OmegaConf.to_container(cfg, resolve=True)
    check_settings({k: v for k, v in given.items() if k in CHECKED_HERE or k not in base},  # type: ignore[union-attr]
                   {k: v for k, v in base.items() if k in CHECKED_HERE},  # type: ignore[union-attr]
                   optional=("distill.teacher_method",), free=("distill.bf16",))
    for name in ("device", "train.device"):
        if OmegaConf.select(cfg, name) is not None:
            check_device(name, OmegaConf.select(cfg, name))
    keys = command_line_keys()
    unread = sorted(k for k in keys if k.split(".", 1)[0] in UNREAD_GROUPS.get(str(cfg.mode), ()))
    if unread:  # reward.avoid_weight=25 on an evaluation ran as if it were not there
        print(f"note: {', '.join(unread)}: mode={cfg.mode} does not read "
              f"{', '.join(g + '.*' for g in UNREAD_GROUPS[str(cfg.mode)])} (rewards, networks and training settings "
              "shape a policy in mode=train or mode=distill; a checkpoint carries its network), so this run ignores "
              "them", file=sys.stderr)
    dt0, dt, steps = float(base["env"]["dt"]), float(cfg.env.dt), int(cfg.env.max_steps)  # type: ignore[index]
    if "env.dt" in keys and "env.max_steps" not in keys and dt != dt0:  # the limit counts steps, not seconds
        print(f"note: env.dt={dt:g}: episodes still end after env.max_steps={steps} steps, now {steps * dt:g} s "
              f"({steps * dt0:g} s at env.dt={dt0:g}); env.max_steps={round(steps * dt0 / dt)} keeps the time limit",
              file=sys.stderr)
    if cfg.viewer.live and cfg.mode not in ("eval", "train"):
        print(f"note: viewer.live=true: mode={cfg.mode} has no live view (eval and train have)", file=sys.stderr)


def _run(cfg: DictConfig) -> None:
    from formation.methods import new_run

    new_run()  # a -m sweep runs its jobs in one process: each prints its own notes
    check_run(cfg)
    torch.set_num_threads(config_number("threads", cfg.threads, int, at_least=1))
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    env_cfg = build_env_config(cfg.env, cfg.scenario, cfg.reward, cfg.robot)
    if cfg.mode == "eval":
        from formation.env.config import command_line_overrides
        from formation.evaluate import evaluate, write_results
        from formation.methods import make_method, run_label, sensed_env

        label = run_label(cfg)  # a bad label fails before the episodes are played
        bounds = {"episodes": {"at_least": 1}, "seed": {"at_least": 0, "at_most": 2**32 - 1},  # the env's seeds
                  "num_envs": {"at_least": 1}, "record": {"at_least": 0}}
        episodes, seed, num_envs, record = (config_number(f"eval.{k}", cfg.eval[k], int, **b) for k, b in
                                            bounds.items())
        policy = make_method(cfg, env_cfg)
        env_cfg = sensed_env(policy, env_cfg)  # the K it was trained with, unless the command line set one
        live = None
        if cfg.viewer.live:
            from dashboards.live import live_view_for_run

            live = live_view_for_run(cfg, env_cfg, title="Live evaluation", x_label="episodes finished",
                                     reward_label=None)
        try:
            result = evaluate(policy, env_cfg, episodes=episodes, seed=seed, num_envs=num_envs, record=record,
                              device=cfg.device, live=live, label=label)
        finally:
            if live is not None:
                live.close()
        s = write_results(result, out_dir, label, cfg.scenario.name, seed, env_cfg,
                          figure=bool(cfg.eval.figure), checkpoint=getattr(policy, "checkpoint", None),
                          extra={"base_method": str(cfg.method.name), "overrides": command_line_overrides(),
                                 "max_entities": env_cfg.max_entities,  # the K nearest entities it saw
                                 "num_agents": env_cfg.num_agents,
                                 **({"checkpoint_made_by": policy.made_by} if getattr(policy, "made_by", None)
                                    else {}),
                                 **{k: getattr(policy, k) for k in ("checkpoint_iteration", "checkpoint_sha256")
                                    if getattr(policy, k, None) is not None}})
        lo, hi = s["success_ci95"]
        t = "-" if s["mean_time_s"] is None else f"{s['mean_time_s']:.1f} s"
        print(f"{s['method']} on {s['scenario']} ({s['episodes']} episodes, seed {s['seed']}): "
              f"success {100 * s['success_rate']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}], time {t}, "
              f"formation error {s['formation_error']:.4f}, collisions {100 * s['collision_rate']:.1f} %, "
              f"timeouts {100 * s['timeout_rate']:.1f} %, out of bounds {100 * s['out_of_bounds_rate']:.1f} %")
        print("failures: " + ", ".join(f"{k} {v}" for k, v in s["failure_causes"].items()))
        print(f"wrote {out_dir / 'results.json'} ({s['wall_time_s']:.1f} s)")
    elif cfg.mode == "train":
        from formation.train import train

        train(cfg)
    elif cfg.mode == "distill":
        from formation.policies.distill import distill

        distill(cfg, out_dir)
    elif cfg.mode == "export":
        from formation.export import export

        export(cfg, env_cfg, out_dir)
    elif cfg.mode == "robustness":
        from formation.robustness import robustness

        robustness(cfg, out_dir)
    else:
        raise ConfigError(f"mode={cfg.mode!r}: expected eval, train, distill, export or robustness")


@hydra.main(config_path="conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from formation.policies.checkpoint import Interrupted

    try:
        _run(cfg)
    except Interrupted as err:  # checkpointed, but not finished: a failing status stops what was chained after it
        print(str(err), file=sys.stderr)
        sys.exit(143)
    except (ConfigError, FileNotFoundError, ValueError) as err:
        # Bad input is the user's to fix: one line, no traceback (Hydra would print one).
        print(f"error: {err}", file=sys.stderr)
        from formation.methods import _multirun

        if _multirun():
            job = HydraConfig.get().job.num
            raise SweepJobFailed(f"error: job {job} of the sweep failed, the first that did (each failed job printed "
                                 "its error above); the other jobs ran") from None
        sys.exit(2)


if __name__ == "__main__":
    main()
