"""Robustness suite (issue 7): one method over observation noise x decision delay x dynamics x scenario.

``python run.py mode=robustness method=M [scenario=S] [robustness.episodes=20]`` evaluates M with
:func:`formation.evaluate.evaluate` in every cell of the grid of conf/robustness/default.yaml: the
composed scenario and the paper's arena, observation noise 0 / 0.05 / 0.1 (m on positions, the same in
m/s on velocities), decision delay 0 / 1 / 2 steps, ideal integration vs Mecanum wheels with PID speed
loops. Each cell's environment is the plain evaluation's (``build_env_config(cfg.env, scenario,
cfg.reward, cfg.robot)``) with only the four sim-to-real fields replaced, so the cell (noise 0, delay 0,
ideal) reproduces ``mode=eval`` episode for episode, and every method faces the same episodes; the noise draws
are a function of seed, episode, step and the number of sensed entities, so methods with the same K see the same.
The command line's ``env.*`` settings apply to every cell, except that the arena cells keep the keys the arena's
own env block sets (its lengths: they were given for the composed scenario); the four the grid sets
(``env.obs_noise_pos``, ``env.obs_noise_vel``, ``env.action_delay``, ``env.dynamics``) are refused, since every cell
replaces them (give ``robustness.obs_noise`` and the other axes instead).

Writes into the run folder: ``robustness.csv`` (one row per cell: the results.json metrics),
``robustness_episodes.csv`` (every episode of every cell), ``robustness.md`` (tables) and
``robustness.png`` (success rate across the grid).

``python -m formation.robustness <folder> [<folder> ...] [--out DIR]`` combines the robustness.csv
files found under the folders (e.g. outputs/robustness/ after running ours, mappo, orca_f and apf_f)
into ``robustness_combined.{csv,md,png}``: one success table with a column per method, a sim-to-real
summary, and one row of heatmaps per method.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import math
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
from omegaconf import DictConfig, OmegaConf

from formation.env import ConfigError, EnvConfig, build_env_config, config_number
from formation.env.config import CONF_DIR, command_line_keys, command_line_overrides, validate
from formation.report import METHOD_ORDER, outcome_rates

CELL_KEYS = ("scenario", "dynamics", "obs_noise_pos", "obs_noise_vel", "action_delay")
# the env settings every cell replaces, and the grid axis (robustness.<axis>) that sets them instead
GRID_SETTINGS = {"env.obs_noise_pos": "obs_noise", "env.obs_noise_vel": "obs_noise", "env.action_delay": "action_delay",
                 "env.dynamics": "dynamics"}


@dataclass(frozen=True)
class Cell:
    scenario: str
    dynamics: str
    noise: float  # position std in m; velocity std the same number in m/s
    delay: int

    @property
    def nominal(self) -> bool:
        return self.dynamics == "ideal" and self.noise == 0 and self.delay == 0

    def label(self) -> str:
        return f"{self.scenario} {self.dynamics} noise {self.noise:g} delay {self.delay}"


# --------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------
def suite_config(cfg: DictConfig) -> dict[str, Any]:
    """cfg.robustness (conf/robustness/default.yaml when the group is absent), resolved and checked."""
    node = OmegaConf.select(cfg, "robustness")
    if node is None:
        node = OmegaConf.load(CONF_DIR / "robustness" / "default.yaml")
        merged = OmegaConf.merge(cfg, {"robustness": node})
        node = merged.robustness
    rc: dict[str, Any] = OmegaConf.to_container(node, resolve=True)  # type: ignore[assignment]
    for key, bounds in (("episodes", {"at_least": 1}), ("seed", {}), ("num_envs", {"at_least": 1})):
        rc[key] = config_number(f"robustness.{key}", rc.get(key), int, **bounds)
    for key in ("scenarios", "obs_noise", "action_delay", "dynamics"):
        if not isinstance(rc.get(key), list) or not rc[key]:
            raise ConfigError(f"robustness.{key} must be a non-empty list, got {rc.get(key)!r}")
    rc["obs_noise"] = [config_number(f"robustness.obs_noise[{i}]", x, float, at_least=0)
                       for i, x in enumerate(rc["obs_noise"])]
    rc["action_delay"] = [config_number(f"robustness.action_delay[{i}]", x, int, at_least=0)
                          for i, x in enumerate(rc["action_delay"])]
    bad = [d for d in rc["dynamics"] if d not in ("ideal", "mecanum")]
    if bad:
        raise ConfigError(f"robustness.dynamics: unknown {bad}; expected ideal or mecanum")
    if rc.get("grid", "full") not in ("full", "axes"):
        raise ConfigError(f"robustness.grid={rc.get('grid')!r}: expected full or axes")
    rc["scenarios"] = list(dict.fromkeys(str(s) for s in rc["scenarios"]))  # drop duplicates, keep order
    for name in rc["scenarios"]:
        scenario_node(cfg, name)  # an unknown one fails now, not after the cells before it have run
    return rc


def grid_cells(rc: dict[str, Any]) -> list[Cell]:
    """The cells to run, scenario-major; ``axes`` keeps the nominal cell and one-factor variations."""
    noises = [float(x) for x in rc["obs_noise"]]
    delays = [int(x) for x in rc["action_delay"]]
    cells = []
    for scen in rc["scenarios"]:
        for dyn, delay, noise in itertools.product(rc["dynamics"], delays, noises):
            cell = Cell(scen, str(dyn), noise, delay)
            off_nominal = (dyn != rc["dynamics"][0]) + (delay != delays[0]) + (noise != noises[0])
            if rc.get("grid", "full") == "full" or off_nominal <= 1:
                cells.append(cell)
    return cells


def scenario_node(cfg: DictConfig, name: str, setting: str = "robustness.scenarios") -> Any:
    """The composed scenario when ``name`` is it (command-line overrides kept), else conf/scenario/<name>."""
    if name == str(cfg.scenario.name):
        return cfg.scenario
    path = CONF_DIR / "scenario" / f"{name}.yaml"
    if not path.is_file():
        options = sorted(p.stem for p in (CONF_DIR / "scenario").glob("*.yaml"))
        raise ConfigError(f"{setting}: unknown scenario {name!r}; options: {', '.join(options)}")
    return OmegaConf.load(path)


def cell_env_config(cfg: DictConfig, cell: Cell) -> EnvConfig:
    """The plain evaluation's EnvConfig of the cell's scenario, with the cell's sim-to-real values."""
    base = build_env_config(cfg.env, scenario_node(cfg, cell.scenario), cfg.reward, cfg.robot)
    env_cfg = dataclasses.replace(base, dynamics=cell.dynamics, obs_noise_pos=float(cell.noise),
                                  obs_noise_vel=float(cell.noise), action_delay=int(cell.delay))
    validate(env_cfg)
    return env_cfg


# --------------------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------------------
def run_cell(cfg: DictConfig, cell: Cell, episodes: int, seed: int, num_envs: int
             ) -> tuple[pd.DataFrame, float, str, int]:
    """Evaluate cfg's method in one cell; per-episode results (as evaluate returns them), wall time, the
    learned policy's checkpoint ("" for a baseline) and the K nearest entities it sensed."""
    from formation.evaluate import evaluate
    from formation.methods import make_method, sensed_env

    env_cfg = cell_env_config(cfg, cell)
    policy = make_method(cfg, env_cfg)  # per cell: baselines read radii and dt from the world
    env_cfg = sensed_env(policy, env_cfg)  # a learned policy keeps its trained K, unless the command line set one
    result = evaluate(policy, env_cfg, episodes=episodes, seed=seed, num_envs=num_envs, record=0,
                      device=str(cfg.device), progress=False)
    return result.episodes, result.wall_time_s, str(getattr(policy, "checkpoint", "")), env_cfg.max_entities


def cell_row(method: str, cell: Cell, episodes: pd.DataFrame, seed: int, wall: float,
             checkpoint: str = "") -> dict[str, Any]:
    from formation.evaluate import summarize

    s = summarize(episodes, method, cell.scenario, seed)
    lo, hi = s.pop("success_ci95")
    causes = s.pop("failure_causes")
    return {"method": method, "scenario": cell.scenario, "dynamics": cell.dynamics,
            "obs_noise_pos": cell.noise, "obs_noise_vel": cell.noise, "action_delay": cell.delay,
            "episodes": s.pop("episodes"), "seed": seed, "success_rate": s.pop("success_rate"),
            "success_ci_lo": lo, "success_ci_hi": hi,
            **{k: v for k, v in s.items() if k not in ("method", "scenario")},
            **{f"n_{k}": v for k, v in causes.items()}, "wall_time_s": round(wall, 2), "checkpoint": checkpoint}


def robustness(cfg: DictConfig, out_dir: Path) -> pd.DataFrame:
    """``mode=robustness``: run the grid for cfg.method, write csv/md/png into ``out_dir``; return the table."""
    from formation.methods import run_label

    rc = suite_config(cfg)
    given = sorted(k for k in command_line_keys() if k in GRID_SETTINGS)
    if given:  # every cell sets these itself: env.action_delay=2 ran each cell at the grid's delays instead
        shown = ", ".join(f"{k}={OmegaConf.select(cfg, k)}" for k in given)
        raise ConfigError(f"{shown}: every robustness cell sets its own value (the grid's axes); give "
                          f"{', '.join(sorted({'robustness.' + GRID_SETTINGS[k] for k in given}))}=[...] instead")
    method = run_label(cfg)  # eval.label names a variant, as in mode=eval
    episodes, seed, num_envs = int(rc["episodes"]), int(rc["seed"]), int(rc["num_envs"])
    cells = grid_cells(rc)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    print(f"robustness of {method}: {len(cells)} cells x {episodes} episodes (seed {seed}) -> {out_dir}")
    rows, per_episode = [], []
    overrides = " ".join(command_line_overrides())
    t0 = time.perf_counter()
    for i, cell in enumerate(cells):
        df, wall, checkpoint, k = run_cell(cfg, cell, episodes, seed, num_envs)
        # overrides: which run this was (env.num_agents=4, method.* gains), since combine keys cells by method alone
        row = cell_row(method, cell, df, seed, wall, checkpoint) | {"max_entities": k, "overrides": overrides}
        rows.append(row)
        ep = df.reset_index()
        for key, value in zip(CELL_KEYS, (cell.scenario, cell.dynamics, cell.noise, cell.noise, cell.delay),
                              strict=True):
            ep.insert(0, key, value)
        ep.insert(0, "method", method)
        per_episode.append(ep)
        print(f"  [{i + 1}/{len(cells)}] {cell.label()}: success {100 * row['success_rate']:.1f} % "
              f"[{100 * row['success_ci_lo']:.1f}, {100 * row['success_ci_hi']:.1f}], collisions "
              f"{100 * row['collision_rate']:.1f} %, timeouts {100 * row['timeout_rate']:.1f} % ({wall:.1f} s)")
        # written after every cell, so an interrupted suite keeps what it measured
        table = pd.DataFrame(rows)
        table.to_csv(out_dir / "robustness.csv", index=False)
        pd.concat(per_episode, ignore_index=True).to_csv(out_dir / "robustness_episodes.csv", index=False)
    table = pd.DataFrame(rows)
    (out_dir / "robustness.md").write_text(markdown_report(table, title=f"Robustness of {method}"))
    if bool(rc.get("figure", True)):
        success_figure(table, out_dir / "robustness.png", title=f"{method}: success rate across the grid")
    print(f"wrote {out_dir / 'robustness.csv'}, robustness.md" + (", robustness.png" if rc.get("figure", True)
                                                                   else "") + f" ({time.perf_counter() - t0:.0f} s)")
    return table


# --------------------------------------------------------------------------------------
# Tables and figures (also used for the combination of several methods)
# --------------------------------------------------------------------------------------
def _pct(x: float) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.0f}"


def _methods(table: pd.DataFrame) -> list[str]:
    present = list(dict.fromkeys(table["method"]))
    return [m for m in METHOD_ORDER if m in present] + [m for m in present if m not in METHOD_ORDER]


def _md_table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _nominal(table: pd.DataFrame) -> pd.Series:
    return (table["dynamics"] == "ideal") & (table["obs_noise_pos"] == 0) & (table["action_delay"] == 0)


def gap_summary(table: pd.DataFrame) -> str:
    """Per method and scenario: nominal success and the success under each factor alone and all together."""
    rows: list[list[str]] = []
    header_probes: list[str] = []
    for scen in dict.fromkeys(table["scenario"]):
        t = table[table["scenario"] == scen]
        noise_max, delay_max = t["obs_noise_pos"].max(), t["action_delay"].max()
        probes = {
            "nominal": _nominal(t),
            "mecanum": (t["dynamics"] == "mecanum") & (t["obs_noise_pos"] == 0) & (t["action_delay"] == 0),
            f"noise {noise_max:g}": (t["dynamics"] == "ideal") & (t["obs_noise_pos"] == noise_max)
            & (t["action_delay"] == 0),
            f"delay {delay_max}": (t["dynamics"] == "ideal") & (t["obs_noise_pos"] == 0)
            & (t["action_delay"] == delay_max),
            "all three": (t["dynamics"] == "mecanum") & (t["obs_noise_pos"] == noise_max)
            & (t["action_delay"] == delay_max),
        }
        for m in _methods(t):
            tm = t[t["method"] == m]
            vals = {k: tm.loc[sel[tm.index], "success_rate"] for k, sel in probes.items()}
            cells = [_pct(float(v.iloc[0])) if len(v) else "-" for v in vals.values()]
            worst = tm["success_rate"].min()
            rows.append([scen, m, *cells, _pct(float(worst))])
        header_probes = list(probes)
    return _md_table(["scenario", "method", *[f"{p} (%)" for p in header_probes], "worst cell (%)"], rows)


def markdown_report(table: pd.DataFrame, title: str) -> str:
    """Markdown: a sim-to-real summary, then per scenario a success table (rows dynamics x delay, columns
    noise; one column block per method when several), then all metrics of every cell."""
    methods = _methods(table)
    eps = sorted(set(table["episodes"]))
    seeds = sorted(set(table["seed"]))
    out = [f"# {title}", "",
           f"Episodes per cell: {', '.join(map(str, eps))}; seed {', '.join(map(str, seeds))}. Success rate in %;"
           " noise is the std of the observation noise on positions (m) and velocities (m/s), delay in decisions"
           " (0.1 s). The nominal cell (ideal, noise 0, delay 0) is the plain evaluation.", "",
           "## Sim-to-real summary", "", gap_summary(table), ""]
    noises = sorted(set(table["obs_noise_pos"]))
    for scen in dict.fromkeys(table["scenario"]):
        t = table[table["scenario"] == scen]
        out += [f"## {scen}: success rate (%)", ""]
        header = ["dynamics", "delay"] + [f"{m} n={n:g}" if len(methods) > 1 else f"noise {n:g}"
                                         for m in methods for n in noises]
        rows = []
        for dyn in dict.fromkeys(t["dynamics"]):
            for delay in sorted(set(t["action_delay"])):
                r: list[str] = [dyn, str(delay)]
                for m in methods:
                    for n in noises:
                        sel = t[(t["method"] == m) & (t["dynamics"] == dyn) & (t["action_delay"] == delay)
                                & (t["obs_noise_pos"] == n)]
                        r.append(_pct(float(sel["success_rate"].iloc[0])) if len(sel) else "-")
                rows.append(r)
        out += [_md_table(header, rows), ""]
    out += ["## All cells", ""]
    cols = ["method", "scenario", "dynamics", "obs_noise_pos", "action_delay", "episodes", "success_rate",
            "success_ci_lo", "success_ci_hi", "collision_rate", "timeout_rate", "out_of_bounds_rate",
            "mean_time_s", "formation_error"]
    rows = []
    for _, r in table[cols].iterrows():
        rows.append([r["method"], r["scenario"], r["dynamics"], f"{r['obs_noise_pos']:g}", int(r["action_delay"]),
                     int(r["episodes"]), f"{_pct(r['success_rate'])} [{_pct(r['success_ci_lo'])}, "
                     f"{_pct(r['success_ci_hi'])}]", _pct(r["collision_rate"]), _pct(r["timeout_rate"]),
                     _pct(r["out_of_bounds_rate"]),
                     "-" if pd.isna(r["mean_time_s"]) else f"{r['mean_time_s']:.1f}", f"{r['formation_error']:.3g}"])
    out += [_md_table(["method", "scenario", "dynamics", "noise", "delay", "episodes", "success % [95 % CI]",
                       "collision %", "timeout %", "out of bounds %", "time (s)", "formation error"], rows), ""]
    return "\n".join(out)


def success_figure(table: pd.DataFrame, path: Path, title: str = "") -> Path:
    """Heatmaps of success rate (x noise, y delay): one row per method, one column per scenario x dynamics."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    methods = _methods(table)
    panels = list(dict.fromkeys(zip(table["scenario"], table["dynamics"], strict=True)))
    noises = sorted(set(table["obs_noise_pos"]))
    delays = sorted(set(table["action_delay"]))
    fig, axes = plt.subplots(len(methods), len(panels), squeeze=False,
                             figsize=(2.6 * len(panels) + 1.2, 2.3 * len(methods) + 0.8), dpi=110)
    im = None
    for i, m in enumerate(methods):
        for j, (scen, dyn) in enumerate(panels):
            ax = axes[i, j]
            grid = np.full((len(delays), len(noises)), np.nan)
            t = table[(table["method"] == m) & (table["scenario"] == scen) & (table["dynamics"] == dyn)]
            for _, r in t.iterrows():
                grid[delays.index(r["action_delay"]), noises.index(r["obs_noise_pos"])] = 100 * r["success_rate"]
            im = ax.imshow(grid, vmin=0, vmax=100, cmap="RdYlGn", origin="lower", aspect="auto")
            for (y, x), v in np.ndenumerate(grid):
                if not np.isnan(v):
                    ax.text(x, y, f"{v:.0f}", ha="center", va="center", fontsize=9)
            ax.set_xticks(range(len(noises)), [f"{n:g}" for n in noises])
            ax.set_yticks(range(len(delays)), [str(d) for d in delays])
            if i == 0:
                ax.set_title(f"{scen}, {dyn}", fontsize=9)
            if i == len(methods) - 1:
                ax.set_xlabel("obs. noise (m, m/s)", fontsize=8)
            if j == 0:
                ax.set_ylabel(f"{m}\ndelay (steps)", fontsize=9)
    if im is not None:
        fig.colorbar(im, ax=axes, shrink=0.8, label="success rate (%)")
    if title:
        fig.suptitle(title, fontsize=10, y=1.02)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path


# --------------------------------------------------------------------------------------
# Combining methods: python -m formation.robustness <folder> ...
# --------------------------------------------------------------------------------------
# the columns the combined tables and figure read
COMBINED_COLUMNS = ("method", *CELL_KEYS, "episodes", "seed", "success_rate", "success_ci_lo", "success_ci_hi",
                    "collision_rate", "timeout_rate", "out_of_bounds_rate", "mean_time_s", "formation_error")


def _read_cells(path: Path) -> pd.DataFrame:
    """One robustness.csv, or a one-line ConfigError naming it (empty, not CSV, truncated, other columns)."""
    try:
        table = pd.read_csv(path)
    except (pd.errors.EmptyDataError, pd.errors.ParserError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: not a robustness table ({type(err).__name__}: "
                          f"{str(err).splitlines()[0] if str(err) else ''})") from None
    missing = [c for c in COMBINED_COLUMNS if c not in table.columns]
    if missing:
        raise ConfigError(f"{path}: missing columns {', '.join(missing)} (truncated, or not written by "
                          "mode=robustness?)")
    if table.empty:
        raise ConfigError(f"{path}: no cells (a header only)")
    numbers = [c for c in COMBINED_COLUMNS if c not in ("method", "scenario", "dynamics", "mean_time_s")]
    for col in numbers:
        values = pd.to_numeric(table[col], errors="coerce")
        if values.isna().any():
            row = int(values.isna().to_numpy().nonzero()[0][0])
            raise ConfigError(f"{path}: row {row + 1} has {col}={table[col].iloc[row]!r}, not a number "
                              "(a truncated or edited file?)")
        table[col] = values
    counts = [f"n_{c}" for c in ("collision_agent", "collision_dynamic", "collision_static", "out_of_bounds",
                                 "timeout")]
    if all(c in table.columns for c in counts):
        # the failure rates by outcome, one per episode (files written before session 28 counted an episode that
        # collided and left the field in one step in both rates)
        number = {c[2:]: pd.to_numeric(table[c], errors="coerce") for c in counts}
        if not any(v.isna().any() for v in number.values()):
            for key, rate in outcome_rates(number, table["episodes"]).items():  # column-wise, the same formula
                table[key] = rate
    table["source"] = str(path)
    return table


def combine(folders: Sequence[str | Path], out_dir: str | Path | None = None,
            methods: Sequence[str] | None = None, figure: bool = True) -> pd.DataFrame:
    """Concatenate every robustness.csv under ``folders`` (the newest file wins for a method's cell)."""
    for f in folders:
        if not Path(f).is_dir():
            raise ConfigError(f"{f}: {'not a folder' if Path(f).exists() else 'no such folder'}")
    files = sorted({p for f in folders for p in Path(f).rglob("robustness.csv")}, key=lambda p: p.stat().st_mtime)
    if not files:
        raise ConfigError(f"no robustness.csv under {', '.join(map(str, folders))} (run python run.py "
                          "mode=robustness method=<m> first)")
    out = Path(out_dir) if out_dir else Path(folders[0])
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: a file, not a folder")
    table = pd.concat([_read_cells(p) for p in files], ignore_index=True)
    replaced = table[table.duplicated(subset=["method", *CELL_KEYS], keep="last")]
    for (method, source), rows in replaced.groupby(["method", "source"], sort=False):
        print(f"note: {len(rows)} {method} cell(s) of {source} replaced by a newer robustness.csv's (the newest "
              "file wins for a method's cell; give a variant its own eval.label to keep both)")
    table = table.drop_duplicates(subset=["method", *CELL_KEYS], keep="last").drop(columns="source")
    if methods:
        missing = [m for m in methods if m not in set(table["method"])]
        if len(missing) == len(methods):
            raise ConfigError(f"--methods {','.join(methods)}: none of them is in {len(files)} robustness.csv "
                              f"(they hold {', '.join(_methods(table))})")
        if missing:
            print(f"note: no robustness results for {', '.join(missing)}")
        table = table[table["method"].isin(methods)]
    order = {m: i for i, m in enumerate(METHOD_ORDER)}
    rank = table["method"].map(order).fillna(len(order))
    table = table.iloc[rank.argsort(kind="stable")].reset_index(drop=True)  # methods in paper order, cells kept
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "robustness_combined.csv", index=False)
    (out / "robustness_combined.md").write_text(markdown_report(table, "Robustness: " + ", ".join(_methods(table))))
    if figure:
        success_figure(table, out / "robustness_combined.png", "success rate across the robustness grid")
    print(f"combined {len(files)} files ({', '.join(_methods(table))}) -> {out / 'robustness_combined.md'}")
    return table


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m formation.robustness", description=combine.__doc__)
    ap.add_argument("folders", nargs="+", help="folders searched recursively for robustness.csv")
    ap.add_argument("--out", default=None, help="output folder (default: the first folder)")
    ap.add_argument("--methods", default=None, help="comma-separated methods to keep, e.g. ours,mappo,orca_f,apf_f")
    ap.add_argument("--no-figure", action="store_true")
    args = ap.parse_args(argv)
    try:
        combine(args.folders, args.out, args.methods.split(",") if args.methods else None, figure=not args.no_figure)
    except ConfigError as err:  # bad input: one line, as run.py and formation.report print it
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
