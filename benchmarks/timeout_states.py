"""Where a method's timeouts end: the state of each timed-out episode at the 60 s limit, sorted into three kinds.

For every episode of ``--seed`` that ends in a timeout, the agents' final distances to their slots, the nearest
obstacle centre to each slot, the share of the last 20 s each agent spent within the goal tolerance and its mean
speed over the last 10 s. Each timeout is then one of
- *held*: all agents but one within 0.3 m of their slots, the last one more than 1 m away;
- *near*: the same, the last one 1 m away or closer (typically beside an obstacle that sits next to its slot);
- *several*: two or more agents more than 0.3 m from their slots.
Validation episodes only (the evaluation seed 0 is refused); the episodes are the evaluator's.

    python benchmarks/timeout_states.py [--seed 9000] [--episodes 300] [--scenario dense] \\
        [method=ours_distill_shield method.edge_margin=0.2 ...]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from hydra.errors import HydraException

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from formation import CAUSES, build_env_config  # noqa: E402
from formation.env import FormationEnv  # noqa: E402
from formation.methods import env_for_method, make_method  # noqa: E402

CONF = str(Path(__file__).resolve().parents[1] / "conf")
ON_SLOT, HELD = 0.3, 1.0  # m: "on its slot" for the others, "held away" for the last agent


def kind_of(final: list[float]) -> str:
    """held / near / several from the agents' final distances to their slots (see the module docstring)."""
    *others, last = sorted(final)
    if max(others, default=0.0) > ON_SLOT:
        return "several"
    return "held" if last > HELD else "near"


def timeout_states(overrides: list[str], seed: int = 9000, episodes: int = 300,
                   scenario: str = "dense") -> tuple[dict[str, int], list[dict]]:
    """Episodes 0..episodes-1 of ``seed``: the count of each outcome, and one row per timeout."""
    if seed == 0:
        raise ValueError("seed 0 is the evaluation seed; look at validation seeds")
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=[f"scenario={scenario}", *overrides])
    env_cfg = build_env_config(cfg.env, cfg.scenario, cfg.reward, cfg.robot)
    policy = make_method(cfg, env_cfg)
    env_cfg = env_for_method(policy, env_cfg)
    env = FormationEnv(env_cfg, num_envs=episodes, seed=seed)
    obs, _ = env.reset(seed=seed, options={"episode_ids": torch.arange(episodes)})
    tail, tail_speed = int(round(20.0 / env_cfg.dt)), int(round(10.0 / env_cfg.dt))
    dist = torch.full((episodes, tail, env_cfg.num_agents), torch.inf)  # the last 20 s of slot distances
    speed = torch.zeros(episodes, tail_speed, env_cfg.num_agents)
    outcomes: dict[str, int] = {}
    rows: list[dict] = []
    done = torch.zeros(episodes, dtype=torch.bool)
    with torch.inference_mode():
        while not done.all():
            goal, active = env.goal_pos.clone(), env.obs_active.clone()
            ids = env.episode_id.clone()
            obs, _, _, _, info = env.step(policy.act(obs))
            pos, vel = env.agent_pos.clone(), env.agent_vel.clone()
            if info["done"].any():  # a finished world has already started its next episode: take its last state
                final = info["final_state"]
                pos[final["index"]], vel[final["index"]] = final["agent_pos"], final["agent_vel"]
            dist = torch.cat([dist[:, 1:], (goal - pos).norm(dim=-1).unsqueeze(1)], 1)
            speed = torch.cat([speed[:, 1:], vel.norm(dim=-1).unsqueeze(1)], 1)
            if not info["done"].any():
                continue
            for j, r in enumerate(final["index"].tolist()):
                if done[r] or int(ids[r]) >= episodes:
                    continue
                done[r] = True
                cause = CAUSES[int(info["episode"]["cause"][r])]
                outcomes[cause] = outcomes.get(cause, 0) + 1
                if cause != "timeout":
                    continue
                to_slot = (goal[r] - final["agent_pos"][j]).norm(dim=-1)
                obstacles = final["obs_pos"][j][active[r]]
                slot_obstacle = ((goal[r].unsqueeze(1) - obstacles.unsqueeze(0)).norm(dim=-1).amin(-1)
                                 if len(obstacles) else torch.full_like(to_slot, torch.inf))
                rows.append({"episode": int(ids[r]), "kind": kind_of(to_slot.tolist()),
                             "slot_distance_m": [round(x, 2) for x in to_slot.tolist()],
                             "nearest_obstacle_to_slot_m": [round(x, 2) for x in slot_obstacle.tolist()],
                             "share_within_tolerance_last_20s": [
                                 round(x, 2) for x in (dist[r] <= env_cfg.goal_tolerance).float().mean(0).tolist()],
                             "mean_speed_last_10s": [round(x, 2) for x in speed[r].mean(0).tolist()]})
            policy.reset(info["done"])
    return outcomes, sorted(rows, key=lambda row: row["episode"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=9000)
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--scenario", default="dense")
    ap.add_argument("overrides", nargs="*", default=["method=ours_distill_shield"])
    args = ap.parse_args()
    try:
        outcomes, rows = timeout_states(args.overrides, args.seed, args.episodes, args.scenario)
    except (ValueError, HydraException) as err:  # ConfigError is a ValueError; Hydra's first line names the key
        raise SystemExit(f"error: {str(err).splitlines()[0]}") from None
    for row in rows:
        print(row)
    kinds = {k: sum(row["kind"] == k for row in rows) for k in ("held", "near", "several")}
    print(f"{args.scenario} seed {args.seed}, {args.episodes} episodes: {outcomes}; timeouts by kind: {kinds}")


if __name__ == "__main__":
    main()
