"""Were the collisions a shielded policy still has preceded by a cornered agent (every move unsafe)?

A cornered agent is one whose collision shield (formation/env/masks.py, at the method's horizon and margin;
the default shield for an unshielded method) finds every one of the 40 moves within the margin of contact:
the shield then keeps the least bad moves, and a collision may follow. For each collision the script reports
how many decisions before the end the colliding world last had a cornered agent (any of its agents), and as
the base rate the share of all decisions with a cornered agent that close before them. Cornered is judged at
the short horizon, also for a method with ``shield_moving_horizon``. Validation episodes only.

    python benchmarks/shield_cornered.py [--seed 1000] [--episodes 300] [--window 10] \\
        [method=ours_shield eval.checkpoint=formation/policies/shipped/ours_distill.pt ...]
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
from formation.env.masks import CollisionShield  # noqa: E402
from formation.methods import env_for_method, make_method  # noqa: E402
from formation.policies.learned import agent_rows  # noqa: E402

CONF = str(Path(__file__).resolve().parents[1] / "conf")


def cornered_before_collisions(overrides: list[str], seed: int = 1000, episodes: int = 300,
                               window: int = 10) -> dict[str, int | str]:
    """Episodes 0..episodes-1 of dense ``seed`` with the method the overrides name: successes, collisions,
    and collisions with a cornered agent in the colliding world within the last ``window`` decisions."""
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=["scenario=dense", *overrides])
    env_cfg = build_env_config(cfg.env, cfg.scenario, cfg.reward, cfg.robot)
    policy = make_method(cfg, env_cfg)
    env_cfg = env_for_method(policy, env_cfg)
    shield = getattr(policy, "shield", None) or CollisionShield.for_env(env_cfg)
    num = min(episodes, 300)
    env = FormationEnv(env_cfg, num_envs=num, seed=seed)
    obs, _ = env.reset(seed=seed, options={"episode_ids": torch.arange(num)})
    since = torch.full((num,), 10**6)  # decisions since a world last had a cornered agent
    outcome: dict[int, tuple[str, int]] = {}
    steps = near_steps = 0  # the base rate: world-decisions with a cornered agent within the last `window`
    with torch.inference_mode():
        while len(outcome) < episodes:
            _, ent, _ = agent_rows(obs)
            clear = shield.clearance(ent, obs["entity_kind"].reshape(ent.shape[0], -1))
            cornered = (clear < shield.margin).all(-1).view(num, -1).any(-1)
            since = torch.where(cornered, 0, since + 1)
            counted = env.episode_id < episodes
            steps += int(counted.sum())
            near_steps += int((counted & (since < window)).sum())
            ids = env.episode_id.clone()
            obs, _, _, _, info = env.step(policy.act(obs))
            if info["done"].any():
                idx = info["final_state"]["index"]
                for r in idx.tolist():
                    k = int(ids[r])
                    if k < episodes and k not in outcome:
                        outcome[k] = (CAUSES[int(info["episode"]["cause"][r])], int(since[r]))
                since[idx] = 10**6
                policy.reset(info["done"])
    hits = [s for c, s in outcome.values() if c.startswith("collision")]
    return {"method": policy.name, "episodes": episodes, "success": sum(c == "success" for c, _ in outcome.values()),
            "collisions": len(hits), "cornered_before": sum(s < window for s in hits),
            "base_rate": near_steps / max(steps, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--window", type=int, default=10, help="decisions before a collision that count")
    ap.add_argument("overrides", nargs="*", default=["method=ours_shield",
                                                      "eval.checkpoint=formation/policies/shipped/ours_distill.pt"])
    args = ap.parse_args()
    if args.seed == 0:
        raise SystemExit("error: seed 0 is the evaluation seed; look at validation seeds")
    try:
        r = cornered_before_collisions(args.overrides, args.seed, args.episodes, args.window)
    except (ValueError, HydraException) as err:  # ConfigError is a ValueError; Hydra's first line names the key
        raise SystemExit(f"error: {str(err).splitlines()[0]}") from None
    print(f"{r['method']} dense seed {args.seed}: {r['success']} of {r['episodes']} succeed, {r['collisions']} "
          f"collide; {r['cornered_before']} of the {r['collisions']} collisions had a cornered agent within the last "
          f"{args.window} decisions (of all decisions, {100 * r['base_rate']:.1f} % had one that close)")


if __name__ == "__main__":
    main()
