"""How often an obstacle sits on a goal slot: what the goal area of an episode allows, whatever the method.

Obstacles ignore the agents (SPEC 1), so where every obstacle is at every step of an episode is fixed by the
episode alone: a straight line from its spawn, reflected at the field edge, which ``spawn.fold`` gives in
closed form (it matches the simulator's recordings to float precision). Two radii around a slot centre:

- *possibly covered*: an obstacle centre within contact (agent radius + obstacle radius, 1.0 m) of the slot:
  an agent exactly on its slot would touch it;
- *certainly covered*: within contact minus the goal tolerance (0.75 m): no agent that counts as arrived
  (within 0.25 m of the slot) can be clear of it.

For each scenario, seed and radius the script counts the episodes in which a slot is covered at the 60 s
limit, covered during the whole of the last ``--tail`` seconds, and those where no instant after
``--earliest`` seconds (11.75 s: 12 m at full speed, less the tolerance) has every slot free at once. With
the certain radius that last count is a hard ceiling: no method can succeed in those episodes.

``--results <folder>`` (an evaluation's run folder, with episodes.csv and results.json; the world is rebuilt
from the run's own .hydra/config.yaml, so its overrides count) splits that run's timeouts by whether a slot
was covered at the limit.

    python benchmarks/goal_blocking.py [--scenarios sparse,medium,dense] [--seeds 0,1000] [--episodes 300] \\
        [--results outputs/<run>] [--out docs/results/goal_blocking.csv]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import pandas as pd
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from formation import ConfigError, EnvConfig, build_env_config, load_env_config  # noqa: E402
from formation.env.spawn import Episode, fold, spawn  # noqa: E402


def obstacle_paths(cfg: EnvConfig, seed: int, episodes: int) -> tuple[Episode, torch.Tensor]:
    """Episodes 0..episodes-1 of ``seed`` and every obstacle centre at steps 0..max_steps, ``[E, T, M, 2]``
    (float64): the closed form of what the simulator steps, since obstacles ignore the agents."""
    ids = torch.arange(episodes)
    ep = spawn(cfg, seed, ids, torch.full_like(ids, cfg.num_dynamic), torch.full_like(ids, cfg.num_static))
    t = torch.arange(cfg.max_steps + 1, dtype=torch.float64) * cfg.dt
    return ep, fold(ep.obs_pos[:, None] + ep.obs_vel[:, None] * t[None, :, None, None], cfg.bound)[0]


def covered_slots(cfg: EnvConfig, seed: int, episodes: int) -> tuple[dict[str, torch.Tensor], float]:
    """Bool ``[episodes, max_steps + 1]`` per radius ("possibly", "certainly"): some goal slot covered at step
    t; and dt. Spawns and moves the obstacles once; both radii threshold the same nearest gap."""
    ep, pos = obstacle_paths(cfg, seed, episodes)
    gap = (pos[:, :, None] - ep.goal_pos[:, None, :, None]).norm(dim=-1)  # [E, T, N, M]
    nearest = gap.masked_fill(~ep.obs_active[:, None, None], torch.inf).flatten(2).amin(-1)  # [E, T]
    contact = cfg.agent_radius + cfg.obstacle_radius
    return {"possibly": nearest < contact, "certainly": nearest < contact - cfg.goal_tolerance}, cfg.dt


def run_env_config(folder: Path, scenario: str) -> EnvConfig:
    """The world an evaluation ran in: from its .hydra/config.yaml (overrides included), else the defaults."""
    composed = folder / ".hydra" / "config.yaml"
    if not composed.is_file():
        print(f"note: {composed} missing: rebuilding scenario={scenario} from its defaults")
        return load_env_config(scenario)
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(composed)
    try:
        return build_env_config(cfg.env, cfg.scenario, cfg.reward, cfg.robot)
    except (ConfigError, AttributeError, KeyError, TypeError) as err:  # a run folder from an older or foreign config
        raise SystemExit(f"error: {composed}: cannot rebuild its world ({err})") from None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default="sparse,medium,dense")
    ap.add_argument("--seeds", default="0,1000")
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--tail", type=float, default=20.0, help="seconds before the limit a slot must stay covered")
    ap.add_argument("--earliest", type=float, default=11.75, help="seconds before which no formation can arrive")
    ap.add_argument("--results", type=Path, help="an evaluation run folder: split its timeouts by coverage")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    if args.episodes < 1:
        ap.error(f"--episodes {args.episodes}: must be >= 1")
    if not args.tail > 0 or not args.earliest >= 0:
        ap.error(f"--tail {args.tail:g} must be > 0 and --earliest {args.earliest:g} >= 0 (seconds)")
    from formation import load_env_config

    limit = load_env_config("dense").max_steps * load_env_config("dense").dt  # every scenario's 60 s
    if args.tail > limit or args.earliest >= limit:  # an empty window would read as covered the whole time
        ap.error(f"--tail {args.tail:g} and --earliest {args.earliest:g} must lie inside the {limit:g} s episode")
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        ap.error(f"--seeds {args.seeds}: comma-separated whole numbers, e.g. 0,1000")
    try:
        run(args, seeds)
    except (ConfigError, FileNotFoundError, KeyError, ValueError) as err:  # bad input: one line
        raise SystemExit(f"error: {err}") from None


def _read_run(folder: Path) -> tuple[dict, pd.DataFrame]:
    """An evaluation run folder's results.json and episodes.csv, or a one-line error naming what is wrong."""
    import json

    for name in ("results.json", "episodes.csv"):
        if not (folder / name).is_file():
            raise FileNotFoundError(f"--results {folder}: no {name} there (give an evaluation's run folder)")
    try:
        summary = json.loads((folder / "results.json").read_text())
        eps = pd.read_csv(folder / "episodes.csv")
    except (json.JSONDecodeError, pd.errors.EmptyDataError, pd.errors.ParserError) as err:
        raise ValueError(f"--results {folder}: unreadable ({type(err).__name__}: {err})") from None
    missing = [k for k in ("method", "scenario", "seed") if k not in summary]
    missing += [c for c in ("episode", "cause") if c not in eps.columns]
    if missing:
        raise ValueError(f"--results {folder}: results.json / episodes.csv lack {', '.join(missing)}")
    return summary, eps


def run(args: argparse.Namespace, seeds: list[int]) -> None:
    if args.results:
        summary, eps = _read_run(args.results)
        out = torch.as_tensor(eps.loc[eps["cause"] == "timeout", "episode"].to_numpy().copy())
        world = run_env_config(args.results, summary["scenario"])
        by_radius, dt = covered_slots(world, int(summary["seed"]), int(eps["episode"].max()) + 1)
        tail = round(args.tail / dt)
        for how, covered in by_radius.items():
            print(f"{summary['method']} on {summary['scenario']} (seed {summary['seed']}): {len(out)} timeouts of "
                  f"{len(eps)}; a slot {how} covered at the limit in {int(covered[out, -1].sum())}, during the "
                  f"last {args.tail:g} s in {int(covered[out, -tail - 1:].all(1).sum())}")
        return
    rows = []
    for scenario in args.scenarios.split(","):
        for seed in seeds:
            by_radius, dt = covered_slots(load_env_config(scenario), seed, args.episodes)
            tail, earliest = round(args.tail / dt), math.floor(args.earliest / dt)
            for how, covered in by_radius.items():
                rows.append({"scenario": scenario, "seed": seed, "episodes": args.episodes, "covered": how,
                             "at_limit": int(covered[:, -1].sum()),
                             f"last_{args.tail:g}s": int(covered[:, -tail - 1:].all(1).sum()),
                             f"no_free_instant_after_{args.earliest:g}s": int(covered[:, earliest:].all(1).sum())})
    table = pd.DataFrame(rows)
    print(table.to_markdown(index=False))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        table.to_csv(args.out, index=False)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
