"""Success against training wall time: evaluate a run's checkpoints on validation episodes and plot them.

The answer to "how long must I train": each checkpoint carries its iteration, world steps and wall clock
(accumulated over resumes), so evaluating the stage_*.pt / snap/*.pt files of one lineage on the same episodes
gives the success a user would have had by stopping there. Never use the evaluation seed (0) for this.
A distilled checkpoint (mode=distill) counts its teacher's training clock plus its distillation's and, when
the teacher was itself distilled, the teacher's distillations (written into the checkpoint since session 20
as ``distill.earlier_minutes``). That is the whole cost when the student started from the teacher's weights
(method=ours_fast); a student started from another file than its teacher leaves that file's training out.

    python benchmarks/wall_time_curve.py CKPT [CKPT ...] --out docs/results/dense_vs_wall_time.png \\
        [--scenario dense] [--seed 1000] [--episodes 300] [--edge] [--shield] [--reference orca_f] \\
        [--compare docs/results/dense_vs_wall_time.csv --compare-label "ours, the paper's recipe"]

``--edge`` adds each checkpoint with ours_edge's mask, ``--shield`` with ours_shield's two masks (settings
from conf/method/ours_edge.yaml and ours_shield.yaml, or --edge-margin).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402
import torch  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from formation import group_file, load_env_config  # noqa: E402
from formation.env.config import ConfigError  # noqa: E402
from formation.evaluate import validation_score  # noqa: E402
from formation.methods import make_method  # noqa: E402
from formation.policies.checkpoint import load_checkpoint  # noqa: E402
from formation.policies.distill import distill_minutes  # noqa: E402
from formation.policies.learned import LearnedPolicy, load_learned_policy, masks_for_method  # noqa: E402

CONF = str(Path(__file__).resolve().parents[1] / "conf")


def training_clock(ckpt: dict) -> dict:
    """Iteration, world steps and minutes of training a checkpoint carries; for a distilled one also its round,
    and its minutes are the teacher's training run (the top-level clock) plus the distillations' (its own and,
    for a teacher that was itself distilled, the teacher's)."""
    clock = {"iteration": int(ckpt["iteration"]), "world_steps": int(ckpt.get("world_steps", 0)),
             "minutes": float(ckpt["wall_time_s"]) / 60}
    if "distill" in ckpt:
        clock["round"] = int(ckpt["distill"]["round"])
        clock["minutes"] += distill_minutes(ckpt)
    return clock


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", type=Path, nargs="+")
    ap.add_argument("--out", type=Path, required=True, help="PNG; a CSV of the same name is written beside it")
    ap.add_argument("--scenario", default="dense")
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--edge", action="store_true", help="also evaluate each checkpoint with the edge mask")
    ap.add_argument("--shield", action="store_true", help="also evaluate each checkpoint with edge mask + shield")
    ap.add_argument("--edge-margin", type=float, default=None,
                    help="the edge mask's margin, m (default: conf/method/ours_edge.yaml's edge_margin)")
    ap.add_argument("--reference", default=None, help="a baseline (e.g. orca_f) drawn as a line")
    ap.add_argument("--label", default=None, help="these checkpoints' name in the legend (default: their methods)")
    ap.add_argument("--compare", type=Path, default=None,
                    help="a CSV this script wrote for another lineage: its curves for the masks evaluated here "
                         "drawn beside, not re-evaluated")
    ap.add_argument("--compare-label", default=None, help="its name in the legend (default: its method column)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    if args.seed == 0:
        ap.error("--seed 0 is the evaluation seed: choose checkpoints on validation seeds (>= 1000)")
    compare = None
    if args.compare is not None:
        try:
            compare = pd.read_csv(args.compare)
        except (OSError, pd.errors.ParserError) as err:
            ap.error(f"--compare {args.compare}: {err}")
        missing = {"minutes", "mask", "success", "ci_low", "ci_high", "method"} - set(compare.columns)
        if missing:
            ap.error(f"--compare {args.compare}: not a CSV of this script (no column {', '.join(sorted(missing))})")
    if args.episodes < 1:
        ap.error(f"--episodes {args.episodes}: must be >= 1")
    try:
        if args.reference:
            group_file("method", args.reference)
    except ConfigError as err:
        ap.error(f"--reference: {err}")
    for path in args.checkpoints:  # every checkpoint readable before the first one is evaluated
        try:
            load_checkpoint(path)
        except (FileNotFoundError, ValueError) as err:
            ap.error(str(err))
    torch.set_num_threads(args.threads)
    try:
        env_cfg = load_env_config(args.scenario)
    except ConfigError as err:
        ap.error(f"--scenario: {err}")

    variants = {"plain": {}}
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        for flag, name in ((args.edge, "ours_edge"), (args.shield, "ours_shield")):
            if flag:
                method = OmegaConf.to_container(compose("config", overrides=[f"method={name}"]).method)
                if args.edge_margin is not None:
                    method["edge_margin"] = args.edge_margin
                edge, shield = masks_for_method(method, env_cfg)
                variants["edge" if name == "ours_edge" else "shield"] = {"edge_mask": edge, "shield": shield}
    rows = []
    for path in args.checkpoints:
        ckpt = load_checkpoint(path)
        if "wall_time_s" not in ckpt:
            print(f"{path}: no wall clock in this checkpoint (written before it was recorded): skipped")
            continue
        meta = {"checkpoint": str(path)} | training_clock(ckpt)
        plain = load_learned_policy(path)
        meta["method"] = plain.name
        for mask, masks in variants.items():
            policy = LearnedPolicy(plain.actor, name=plain.name, **masks)
            policy.max_entities = plain.max_entities
            rows.append(meta | {"mask": mask} | validation_score(policy, env_cfg, args.episodes, args.seed))
        print(f"{path}: iteration {meta['iteration']}, {meta['minutes']:.1f} min: "
              + ", ".join(f"{x['mask']} {100 * x['success']:.1f} %" for x in rows if x["checkpoint"] == str(path)),
              flush=True)
    table = pd.DataFrame(rows).sort_values(["minutes", "mask"])
    ref = None
    if args.reference:
        with initialize_config_dir(config_dir=CONF, version_base="1.3"):
            cfg = compose("config", overrides=[f"method={args.reference}", f"scenario={args.scenario}"])
        ref = validation_score(make_method(cfg, env_cfg), env_cfg, args.episodes, args.seed)
        print(f"{args.reference}: {100 * ref['success']:.1f} %")

    args.out.parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out.with_suffix(".csv"), index=False)
    fig, ax = plt.subplots(figsize=(7, 5.5), dpi=110)
    curves = [(table, args.label or " / ".join(dict.fromkeys(table["method"])), ("C0", "C1", "C3"), "-")]
    if compare is not None:
        label = args.compare_label or " / ".join(dict.fromkeys(compare["method"].astype(str)))
        like = compare[compare["mask"].isin(list(variants))]  # like with like: the masks evaluated here
        curves.append((like.sort_values("minutes"), label, ("C7", "C5", "C4"), "--"))
    for data, name, colors, ls in curves:
        labels = {"plain": (name, colors[0]), "edge": (f"{name} + edge mask", colors[1]),
                  "shield": (f"{name} + edge mask + shield", colors[2])}
        for mask, (label, color) in labels.items():
            t = data[data["mask"] == mask]
            if len(t):
                y = 100 * t["success"]
                err = [y - 100 * t["ci_low"], 100 * t["ci_high"] - y]
                ax.errorbar(t["minutes"], y, yerr=err, marker="o", capsize=3, color=color, ls=ls, label=label)
    if ref is not None:
        ax.axhline(100 * ref["success"], color="C2", ls="--", label=f"{args.reference} (not trained)")
    ax.axvline(60, color="grey", ls=":", lw=1)
    ax.set_xlabel("training wall time (min, the checkpoints' own clock; distillation included)")
    ax.set_ylabel(f"{args.scenario} success (%)")
    ax.set_title(f"{args.scenario}, validation seed {args.seed}, {args.episodes} episodes, greedy (95 % Wilson)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), fontsize=8)  # below the axes: it hides no curve
    fig.tight_layout()
    fig.savefig(args.out, bbox_inches="tight")  # the legend sits below the axes
    print(f"wrote {args.out} and {args.out.with_suffix('.csv')}")


if __name__ == "__main__":
    main()
