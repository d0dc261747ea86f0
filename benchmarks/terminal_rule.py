"""A terminal rule on top of a learned policy: near its slot, an agent takes the allowed move that ends nearest it.

The distilled policy drives at full speed everywhere, also beside its own slot, where the 40 moves include
slower ones that would stop on it (docs/training.md "Session 13": its timeouts end with the agents circling
their slots). This probe asks what a classical final approach adds: within ``--radii`` m of its slot, an agent
replaces the policy's move by the move (of the same 40, among those the policy's masks allow) whose end point
is nearest the slot; at the slot that is standing still. Elsewhere the policy decides. The rule is the
method option ``method.terminal_radius`` (formation.env.masks.TerminalApproach); the probe sweeps it. Without
masks nothing keeps the approach off an obstacle that sits on the slot, so compare with and without them.
Validation episodes only (never the evaluation seed 0); each run is paired with the policy alone on the same episodes.

    python benchmarks/terminal_rule.py [--method ours_shield] \\
        [--checkpoint formation/policies/shipped/ours_distill.pt] [--override method.shield_moving_horizon=1.0] \\
        [--radii 0.5,1.0] [--consensus-max none,0.75] [--seeds 1000,2000,3000,5000] [--episodes 300] \\
        [--out docs/results/terminal_rule.csv]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd
from hydra import compose, initialize_config_dir
from hydra.errors import HydraException
from scipy.stats import binomtest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from formation import build_env_config  # noqa: E402
from formation.env.masks import TerminalApproach  # noqa: E402
from formation.evaluate import evaluate  # noqa: E402
from formation.methods import env_for_method, make_method  # noqa: E402
from formation.policies.learned import LearnedPolicy  # noqa: E402

CONF = str(Path(__file__).resolve().parents[1] / "conf")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="ours_shield")
    ap.add_argument("--checkpoint", default="formation/policies/shipped/ours_distill.pt")
    ap.add_argument("--override", action="append", default=[], help="a Hydra override, e.g. of the method "
                    "(repeatable)")
    ap.add_argument("--scenario", default="dense")
    ap.add_argument("--radii", default="0.5,1.0")
    ap.add_argument("--consensus-max", default="none", help="m/s, comma-separated: park only while the observed "
                    "consensus velocity is at most this (method.terminal_consensus_max); none: without waiting")
    ap.add_argument("--seeds", default="1000,2000,3000,5000")
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--out", default=None, help="CSV of the table")
    args = ap.parse_args()
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        raise SystemExit(f"--seeds {args.seeds}: comma-separated integers, e.g. 1000,2000") from None
    if args.episodes < 1:
        raise SystemExit(f"--episodes {args.episodes}: must be >= 1")
    if 0 in seeds:
        raise SystemExit("--seeds: 0 is the evaluation seed; probe on validation seeds")
    try:
        limits = [None if c.strip().lower() == "none" else float(c) for c in args.consensus_max.split(",")]
        radii = [float(r) for r in args.radii.split(",")]
    except ValueError as err:
        raise SystemExit(f"--radii / --consensus-max: {err}") from None
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)  # before the evaluations, not after
    overrides = [f"method={args.method}", f"eval.checkpoint={args.checkpoint}", f"scenario={args.scenario}",
                 *args.override]
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        try:
            cfg = compose("config", overrides=overrides)
        except HydraException as err:  # a typo'd key or a bad value: Hydra's first line says which
            raise SystemExit(f"--override: {str(err).splitlines()[0]}") from None
    env_cfg = build_env_config(cfg.env, cfg.scenario, cfg.reward, cfg.robot)
    try:
        policy = make_method(cfg, env_cfg)
    except ValueError as err:  # e.g. a bad method.terminal_consensus_max
        raise SystemExit(str(err)) from None
    if not isinstance(policy, LearnedPolicy):
        raise SystemExit(f"--method {args.method}: a learned method is needed")
    if policy.terminal is not None:
        raise SystemExit(f"--method {args.method} has a terminal approach already (method.terminal_radius): the probe "
                         "sets it itself (--radii, --consensus-max); pass method.terminal_radius=null "
                         "method.terminal_consensus_max=null")
    env_cfg = env_for_method(policy, env_cfg)
    try:  # every setting checked before the first episode
        rules = {(r, c): TerminalApproach.for_env(env_cfg, r, c) for r in radii for c in limits}
    except ValueError as err:  # e.g. a limit at max_speed
        raise SystemExit(str(err)) from None
    rows = []
    for seed in seeds:
        policy.terminal = None  # the policy alone (the loop below leaves the last radius set)
        alone = evaluate(policy, env_cfg, episodes=args.episodes, seed=seed, progress=False).episodes
        base = alone["success"]
        for radius, limit in [(0.0, None), *((r, c) for r in radii for c in limits)]:  # radius 0: the policy alone
            policy.terminal = rules[(radius, limit)] if radius else None
            df = evaluate(policy, env_cfg, episodes=args.episodes, seed=seed, progress=False).episodes if radius \
                else alone
            gain, loss = int((df["success"] & ~base).sum()), int((~df["success"] & base).sum())
            causes = df["cause"].value_counts()
            rows.append({"method": args.method, "seed": seed, "radius": radius,
                         "consensus_max": "none" if limit is None else f"{limit:g}", "success": df["success"].mean(),
                         "only_rule": gain, "only_policy": loss,
                         "p": binomtest(gain, gain + loss).pvalue if gain + loss else 1.0,
                         "collision": df["collision"].mean(), "timeout": df["timeout"].mean(),
                         "time_s": df["time_s"].mean(),
                         **{f"n_{c}": int(causes.get(c, 0)) for c in ("collision_dynamic", "collision_static",
                                                                      "collision_agent", "out_of_bounds")}})
            print(rows[-1], flush=True)
    table = pd.DataFrame(rows)
    pooled = table[table.radius > 0].groupby(["radius", "consensus_max"])[["only_rule", "only_policy"]].sum()
    table.insert(2, "checkpoint", args.checkpoint)
    table.insert(3, "overrides", " ".join(args.override))
    pooled["p"] = [binomtest(g, g + lo).pvalue if g + lo else 1.0 for g, lo in zip(pooled.only_rule,
                                                                                  pooled.only_policy, strict=True)]
    shown = table.astype(str).assign(**{k: table[k].map(f"{{:.{d}f}}".format) for k, d in
                                        (("radius", 1), ("success", 3), ("p", 3), ("collision", 3),
                                         ("timeout", 3), ("time_s", 1))})
    print(shown.drop(columns=["method", "checkpoint", "overrides"]).to_markdown(index=False, disable_numparse=True))
    pooled["p"] = pooled["p"].map("{:.3f}".format)
    print("pooled over the seeds:\n" + pooled.astype(str).to_markdown(disable_numparse=True))
    if args.out:
        table.to_csv(args.out, index=False)


if __name__ == "__main__":
    main()
