"""How often do a masked method's masks overrule its network? The share of decisions whose first-ranked move
(the unmasked argmax) the masks remove, along the method's own masked episodes.

A network that has learned its masks (the shield loss behind them, docs/training.md "Session 18"; distillation,
"Session 7") is overruled rarely, and then runs nearly as well without them; one trained only behind them is
overruled wherever it leans on them. Also the share of decisions on which the masks remove anything at all,
and, of the overruled decisions, how many the edge mask alone accounts for. Validation episodes only.

    python benchmarks/bind_rate.py [--seed 1000] [--episodes 300] [--scenario dense] \\
        [method=ours_shield eval.checkpoint=outputs/train/<run>/last.pt ...]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from hydra.errors import HydraException

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from formation import build_env_config  # noqa: E402
from formation.env import FormationEnv  # noqa: E402
from formation.methods import env_for_method, make_method  # noqa: E402
from formation.policies.learned import agent_rows  # noqa: E402
from formation.policies.models import to_local_mask  # noqa: E402

CONF = str(Path(__file__).resolve().parents[1] / "conf")


def bind_rate(overrides: list[str], seed: int = 1000, episodes: int = 300, scenario: str = "dense") -> dict:
    """Decisions of episodes 0..episodes-1 of ``scenario`` / ``seed`` played by the (masked) method the overrides
    name: how many there were, how many the masks touched, how many they overruled (and of those, by the edge
    mask), and the episodes' successes."""
    if seed == 0:
        raise SystemExit("--seed 0 is the evaluation seed of the README's tables: use a validation seed")
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=[f"scenario={scenario}", *overrides])
    env_cfg = build_env_config(cfg.env, cfg.scenario, cfg.reward, cfg.robot)
    policy = make_method(cfg, env_cfg)
    if getattr(policy, "edge_mask", None) is None and getattr(policy, "shield", None) is None:
        raise SystemExit(f"method {policy.name} has no action masks to overrule it (e.g. method=ours_shield)")
    env_cfg = env_for_method(policy, env_cfg)
    num = min(episodes, 300)
    env = FormationEnv(env_cfg, num_envs=num, seed=seed)
    obs, _ = env.reset(seed=seed, options={"episode_ids": torch.arange(num)})
    done_ids: set[int] = set()
    successes = 0
    counts = dict.fromkeys(("decisions", "touched", "overruled", "overruled_by_edge"), 0)
    with torch.inference_mode():
        while len(done_ids) < episodes:
            logits, bad, q = policy.decide(obs)  # local order, the network's logits before the masks
            first = logits.argmax(-1, keepdim=True)
            live = (env.episode_id < episodes).repeat_interleave(env_cfg.num_agents)
            over = bad.gather(1, first).squeeze(1) & live
            counts["decisions"] += int(live.sum())
            counts["touched"] += int((bad.any(-1) & live).sum())
            counts["overruled"] += int(over.sum())
            if policy.edge_mask is not None:
                _, ent, _ = agent_rows(obs)
                edge = to_local_mask(policy.edge_mask.unavailable(ent, obs["entity_kind"].reshape(ent.shape[0], -1)), q)
                counts["overruled_by_edge"] += int((edge.gather(1, first).squeeze(1) & over).sum())
            ids = env.episode_id.clone()
            obs, _, _, _, info = env.step(policy.act(obs))
            if info["done"].any():
                for r in info["final_state"]["index"].tolist():
                    k = int(ids[r])
                    if k < episodes and k not in done_ids:
                        done_ids.add(k)
                        successes += int(info["episode"]["cause"][r]) == 0
                policy.reset(info["done"])
    return {"method": policy.name, "checkpoint": getattr(policy, "checkpoint", ""), "episodes": episodes,
            "success": successes, **counts}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--scenario", default="dense")
    ap.add_argument("overrides", nargs="*", default=["method=ours_shield"])
    args = ap.parse_args()
    try:
        r = bind_rate(args.overrides, args.seed, args.episodes, args.scenario)
    except (ValueError, HydraException) as err:  # ConfigError is a ValueError; Hydra's first line names the key
        raise SystemExit(f"error: {str(err).splitlines()[0]}") from None
    n = max(r["decisions"], 1)
    print(f"{r['method']} ({r['checkpoint']}) {args.scenario} seed {args.seed}: {r['success']} of {r['episodes']} "
          f"succeed behind the masks; of {r['decisions']} decisions the masks removed something on "
          f"{100 * r['touched'] / n:.1f} % and overruled the network's first choice on "
          f"{100 * r['overruled'] / n:.2f} % ({r['overruled_by_edge']} of those {r['overruled']} by the edge mask)")


if __name__ == "__main__":
    main()
