"""Training curve (mean episode reward, success rate and curriculum stage against iterations) from one or more
metrics.jsonl files, concatenated in order (a resumed run continues the previous one).

    python benchmarks/plot_training.py OUT.png RUN/metrics.jsonl [MORE/metrics.jsonl ...] [--label ours]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

NEEDED = ("iteration", "Train/mean_episode_reward", "Episode/success_rate", "Curriculum/num_dynamic",
          "Curriculum/num_static")


def load(paths: list[Path]) -> pd.DataFrame:
    """The iterations of mode=train metrics.jsonl files, or SystemExit with one line naming the bad file."""
    rows = []
    for p in paths:
        try:
            lines = [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
        except (OSError, json.JSONDecodeError) as err:
            raise SystemExit(f"error: {p}: not a readable metrics.jsonl ({err})") from None
        missing = [k for k in NEEDED if lines and k not in lines[0]]
        if not lines or missing:
            raise SystemExit(f"error: {p}: not a mode=train metrics.jsonl (missing {', '.join(missing) or 'rows'}; "
                             "a distillation's has rounds, not iterations)")
        rows += lines
    df = pd.DataFrame(rows).drop_duplicates("iteration", keep="last").sort_values("iteration")
    return df.set_index("iteration")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("metrics", type=Path, nargs="+")
    ap.add_argument("--label", default="ours")
    ap.add_argument("--smooth", type=int, default=20, help="rolling mean window, iterations")
    args = ap.parse_args()
    df = load(args.metrics)
    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True, dpi=110)
    roll = lambda s: s.rolling(args.smooth, min_periods=1).mean()  # noqa: E731
    axes[0].plot(roll(df["Train/mean_episode_reward"]), color="C0")
    axes[0].set_ylabel("mean episode reward")
    axes[1].plot(roll(df["Episode/success_rate"]), color="C2", label="training success (sampled actions)")
    axes[1].set_ylabel("success rate")
    axes[1].set_ylim(0, 1)
    axes[2].step(df.index, df["Curriculum/num_dynamic"], where="post", label="dynamic obstacles")
    axes[2].step(df.index, df["Curriculum/num_static"], where="post", label="static obstacles")
    axes[2].set_ylabel("curriculum")
    axes[2].legend(fontsize=8)
    axes[2].set_xlabel("PPO iteration")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].set_title(f"{args.label}: training curve ({args.smooth}-iteration rolling mean)", fontsize=10)
    fig.tight_layout()
    fig.savefig(args.out)
    print(f"wrote {args.out} ({len(df)} iterations)")


if __name__ == "__main__":
    main()
