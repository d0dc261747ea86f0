"""How much of ours_shield is the shield: the collision shield on every method, and its horizon and margin.

The collision shield (formation/env/masks.py) vetoes moves; whatever is left, the policy chooses. This script
asks what the policy contributes. Part 1 evaluates each method plain and with the edge mask + shield at the
defaults of conf/method/ours_shield.yaml: the learned ones mask their logits (as method=ours_shield does);
the velocity controllers (straight, ORCA-F, APF-F) are snapped to the action whose velocity is nearest theirs
among the moves the masks leave (the same 40 moves the learned policies choose from). Part 2 varies the
shield's horizon and margin for ours. Validation episodes only (never the evaluation seed 0).

    python benchmarks/shield_controls.py [--scenario dense] [--seed 1000] [--episodes 300] \\
        [--horizons 0.2,0.3,0.5,0.7,1,2] [--margins 0,0.05,0.2] [--out docs/results/shield_controls.csv]
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping
from pathlib import Path

import pandas as pd
import torch
from hydra import compose, initialize_config_dir

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from formation import group_file, load_env_config  # noqa: E402
from formation.env.config import ConfigError  # noqa: E402
from formation.env.masks import CollisionShield, EdgeMask, unavailable_moves  # noqa: E402
from formation.evaluate import validation_score  # noqa: E402
from formation.methods import make_method  # noqa: E402
from formation.policies.base import Policy  # noqa: E402
from formation.policies.learned import LearnedPolicy  # noqa: E402

CONF = str(Path(__file__).resolve().parents[1] / "conf")


class SnappedShieldPolicy(Policy):
    """A velocity controller restricted to the masked action table: the available move nearest its velocity."""

    def __init__(self, inner: Policy, table: torch.Tensor, edge: EdgeMask, shield: CollisionShield) -> None:
        self.inner, self.table, self.edge, self.shield = inner, table.float(), edge, shield
        self.name = f"{inner.name}+shield"
        if hasattr(inner, "max_entities"):
            self.max_entities = inner.max_entities

    def reset(self, done_mask: torch.Tensor | None = None) -> None:
        self.inner.reset(done_mask)

    def act(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        v = self.inner.act(obs)
        b, n = v.shape[:2]
        ent, kind = obs["entities"].reshape(b * n, -1, 4).float(), obs["entity_kind"].reshape(b * n, -1)
        bad = unavailable_moves(ent, kind, self.edge, self.shield)
        dist = (self.table.unsqueeze(0) - v.reshape(b * n, 1, 2).float()).square().sum(-1)
        return dist.masked_fill(bad, torch.inf).argmin(-1).view(b, n)  # action indices, as the learned policies


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="dense")
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--methods", default="straight,ours,mappo,orca_f,apf_f")
    ap.add_argument("--horizons", default="0.2,0.3,0.5,0.7,1,2", help="s, at the default margin")
    ap.add_argument("--margins", default="0,0.05,0.2", help="m, at the default horizon")
    ap.add_argument("--out", type=Path, default=None, help="CSV of every row")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    if args.seed == 0:
        ap.error("--seed 0 is the evaluation seed: measure on validation seeds (>= 1000)")
    if args.episodes < 1:
        ap.error(f"--episodes {args.episodes}: must be >= 1")
    try:
        horizons = [float(h) for h in args.horizons.split(",")] if args.horizons else []
        margins = [float(m) for m in args.margins.split(",")] if args.margins else []
    except ValueError:
        ap.error(f"--horizons {args.horizons} / --margins {args.margins}: comma-separated numbers")
    methods = args.methods.split(",")
    for m in methods:
        try:
            group_file("method", m)
        except ConfigError as err:
            ap.error(f"--methods: {err}")
    torch.set_num_threads(args.threads)
    try:
        env_cfg = load_env_config(args.scenario)
    except ConfigError as err:
        ap.error(f"--scenario: {err}")
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        base = compose("config", overrides=["method=ours_shield", f"scenario={args.scenario}"]).method
        policies = {m: make_method(compose("config", overrides=[f"method={m}", f"scenario={args.scenario}"]), env_cfg)
                    for m in methods}
    horizon, margin = float(base.shield_horizon), float(base.shield_margin)
    edge = EdgeMask.for_env(env_cfg, float(base.edge_margin))

    rows = []

    def run(part: str, method: str, policy: Policy, h: float | None, m: float | None) -> None:
        r = {"part": part, "method": method, "shield_horizon": h, "shield_margin": m}
        r |= validation_score(policy, env_cfg, args.episodes, args.seed)
        rows.append(r)
        print(f"{part:9s} {method:8s} horizon {h} margin {m}: success {100 * r['success']:.1f} % "
              f"[{100 * r['ci_low']:.1f}, {100 * r['ci_high']:.1f}], collisions {100 * r['collision']:.1f} %, "
              f"timeouts {100 * r['timeout']:.1f} %, out of bounds {100 * r['out_of_bounds']:.1f} %", flush=True)

    for name, policy in policies.items():
        shield = CollisionShield.for_env(env_cfg, horizon, margin)
        run("plain", name, policy, None, None)
        if isinstance(policy, LearnedPolicy):
            masked = LearnedPolicy(policy.actor, name=f"{name}+shield", edge_mask=edge, shield=shield,
                                   terminal=policy.terminal)
            masked.max_entities = policy.max_entities
        else:
            masked = SnappedShieldPolicy(policy, env_cfg.action_table(), edge, shield)
        run("shielded", name, masked, horizon, margin)
    if "ours" in policies:
        ours = policies["ours"]
        sweep = [(h, margin) for h in horizons if h != horizon]
        sweep += [(horizon, m) for m in margins if m != margin]
        for h, m in sweep:
            masked = LearnedPolicy(ours.actor, name="ours+shield", edge_mask=edge,
                                   shield=CollisionShield.for_env(env_cfg, h, m))
            masked.max_entities = ours.max_entities
            run("sweep", "ours", masked, h, m)
    table = pd.DataFrame(rows)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        table.to_csv(args.out, index=False)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
