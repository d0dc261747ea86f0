"""Result tables (issue 5): every results.json below a folder, in the paper's layout.

    python -m formation.report FOLDER [--compare-to-paper]

FOLDER is usually a Hydra multirun folder (``multirun/<stamp>``, one ``<num>_<method>_<scenario>/``
subfolder per run), but any folder works: results.json files are found recursively. Writes into FOLDER:

- ``results.md``: rows scenario x method (paper order), success rate with its 95 % Wilson interval, mean
  time of the successful episodes, formation error, collision / timeout / out-of-bounds rates;
- ``results.csv``: the same numbers unformatted, plus where each row came from;
- ``success_rates.png``: success rates with their intervals as error bars, grouped by scenario.

``--compare-to-paper`` adds SPEC section 10's numbers beside ours (a Markdown section and CSV columns).
``--paired A,B`` compares two methods episode by episode where both ran the same episodes (every method
sees the same episode k of a seed): the episodes only A solved, only B solved, and the exact McNemar test
on them (a two-sided binomial test of the discordant pairs), which is far more sensitive than comparing two
intervals; a section of results.md and ``paired.csv``.
``--paired 'A_*,B_*'`` does that for every training run the ``*`` names in both (labels ``A_31`` / ``B_31``,
``A_32`` / ``B_32``, ...), then compares the two recipes across the runs: how many runs favour each and the exact
sign test on them (``paired_runs.csv``). A McNemar p says which of two checkpoints solves more of these episodes;
only the spread over training runs says whether that holds for the recipe.
A cell is one (scenario, method, evaluation seed, episode-changing overrides); where a folder holds several seeds,
the tables get a seed column and ``--paired`` adds a pooled row per scenario (the discordant episodes of every seed
together, per set of overrides). Runs whose command-line overrides change the episodes (:func:`episode_overrides`,
e.g. a sweep over ``env.num_agents=3,4,5``) are cells of their own, their rows named by those overrides
("ORCA-F (env.num_agents=4)"; results.csv: the ``episode_overrides`` column), and only cells without them are
compared to the paper.
Two results for the same cell: the newest run (results.json's ``finished_at``; the file's modification time for
files without it) is kept and the others are named in a note. Bad input (no results.json, an unreadable or
incomplete one) is one line on stderr naming the file, and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import pandas as pd

SCENARIO_ORDER = ("empty", "sparse", "medium", "dense", "extreme", "arena")
METHOD_ORDER = ("ours", "ours_edge", "ours_shield", "ours_distill", "ours_distill_ft", "ours_distill_shield",
                "ours_fast", "mappo", "mappo_shield", "orca_f", "apf_f", "straight")
METHOD_LABELS = {"ours": "ours (LSTM)", "ours_edge": "ours + edge mask", "ours_shield": "ours + edge mask + shield",
                 "ours_distill": "ours, shield distilled",
                 "ours_distill_ft": "ours distilled, MAPPO fine-tune",
                 "ours_distill_shield": "ours distilled + edge mask + shield + terminal",
                 "ours_fast": "ours, fast pipeline (masked MAPPO, distilled)",
                 "mappo": "MAPPO (no LSTM)", "mappo_shield": "MAPPO + edge mask + shield",
                 "orca_f": "ORCA-F", "apf_f": "APF-F",
                 "straight": "straight"}

# SPEC section 10 (the paper's Tables II and III, 100 episodes per cell): (scenario, method) ->
# (success rate, mean time in s or None where the paper gives none).
PAPER: dict[tuple[str, str], tuple[float, float | None]] = {
    ("sparse", "orca_f"): (0.92, 18.4), ("sparse", "apf_f"): (0.77, 13.1), ("sparse", "ours"): (1.00, 12.1),
    ("medium", "orca_f"): (0.84, 19.1), ("medium", "apf_f"): (0.61, 18.8), ("medium", "ours"): (0.98, 13.5),
    ("dense", "orca_f"): (0.79, 19.2), ("dense", "apf_f"): (0.53, None), ("dense", "mappo"): (0.93, 14.5),
    ("dense", "ours"): (0.97, 14.1),
}

RATE_KEYS = ("success_rate", "collision_rate", "timeout_rate")
# every outcome but success: formation.env.world.CAUSES[1:] (the report imports no torch; a test keeps them equal)
FAILURES = ("collision_agent", "collision_dynamic", "collision_static", "out_of_bounds", "timeout")
REQUIRED = ("method", "scenario", "episodes", "seed", *RATE_KEYS, "success_ci95", "mean_time_s",
            "formation_error")
OPTIONAL_NUMBERS = ("out_of_bounds_rate", "distance_error_m", "path_length_m", "min_separation_m",
                    "wall_time_s")

CSV_COLUMNS = ("scenario", "method", "episode_overrides", "variant_overrides", "episodes", "seed", "success_rate",
               "success_ci_low",
               "success_ci_high", "mean_time_s", "formation_error", "collision_rate", "timeout_rate",
               "out_of_bounds_rate", "distance_error_m", "path_length_m", "min_separation_m", "source")


# env settings that change what the agents sense or how their commands run, not the episodes a seed draws; any
# other scenario.* or env.* override on the command line makes a run's episodes its own
SAME_EPISODES = frozenset({"sensing_radius", "max_entities", "sense_walls", "compile", "spawn_pool", "dynamics",
                           "obs_noise_pos", "obs_noise_vel", "action_delay", "consensus_gain", "speed_levels",
                           "num_directions", "terminate_on_collision"})  # not max_speed: spawn times obstacles by it


def _overrides(rec: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    """(override without its +/~, key, group, the key's first part after the group) of each command-line override
    of a results.json."""
    out = []
    for override in rec.get("overrides") or []:
        override = override.lstrip("+~")
        key = override.partition("=")[0]
        group, _, name = key.partition(".")
        out.append((override, key, group, name.split(".")[0]))
    return out


def episode_overrides(rec: dict[str, Any]) -> tuple[str, ...]:
    """The command-line overrides of a results.json that change the episodes its seed draws (sorted)."""
    return tuple(sorted(o for o, _, group, name in _overrides(rec)
                        if name and (group == "scenario" or (group == "env" and name not in SAME_EPISODES))))


def variant_overrides(rec: dict[str, Any]) -> tuple[str, ...]:
    """The command-line overrides of a results.json that change how its method acts but not the episodes: the
    method's settings, another checkpoint, sampling, the sensing and execution settings of SAME_EPISODES, the robot
    (sorted). Runs that differ in them are different rows (a sweep env.sensing_radius=2,6 kept only the newest).
    A run given ``eval.label`` has none: the label names the variant."""
    parsed = _overrides(rec)
    if any(key == "eval.label" for _, key, _, _ in parsed):
        return ()
    return tuple(sorted(o for o, key, group, name in parsed
                        if name and (group in ("method", "robot") or key in ("eval.checkpoint", "eval.greedy")
                                     or (group == "env" and name in SAME_EPISODES))))


def outcome_rates(causes: Mapping[str, Any], episodes: Any) -> dict[str, Any]:
    """The failure rates of ``episodes`` by outcome, one per episode, from the counts per failure cause
    (results.json's ``failure_causes``; numbers, or a table's columns): an episode that collided and left the field
    in one step is a collision (the event priority), so success + collision + timeout + out of bounds = 1."""
    return {"collision_rate": sum(c for k, c in causes.items() if k.startswith("collision_")) / episodes,
            "timeout_rate": causes.get("timeout", 0) / episodes,
            "out_of_bounds_rate": causes.get("out_of_bounds", 0) / episodes}


class ReportError(Exception):
    """Bad input, reported as one line (the message names the file)."""


@dataclass
class Report:
    table: pd.DataFrame  # one row per cell (scenario, method, seed, episode overrides), in paper order; columns
    #                      CSV_COLUMNS (+ paper_*)
    notes: list[str] = field(default_factory=list)
    paths: dict[str, Path] = field(default_factory=dict)
    paired: pd.DataFrame | None = None  # --paired A,B: a row per scenario, overrides and seed, + pooled (see paired)
    runs: pd.DataFrame | None = None  # --paired 'A_*,B_*': a row per scenario and overrides (see across_runs)


# ----------------------------------------------------------------------------------------------- reading
def _number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def load_result(path: Path) -> dict[str, Any]:
    """One results.json, checked: a JSON object with the keys and types that formation.evaluate writes."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ReportError(f"{path}: cannot read ({err})") from None
    try:
        rec = json.loads(text)
    except json.JSONDecodeError as err:
        raise ReportError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(rec, dict):
        raise ReportError(f"{path}: expected a JSON object, got {type(rec).__name__}")
    missing = [k for k in REQUIRED if k not in rec]
    if missing:
        raise ReportError(f"{path}: incomplete, missing {', '.join(missing)}")

    def bad(key: str, expected: str) -> ReportError:
        return ReportError(f"{path}: {key}={rec[key]!r} is not {expected}")

    for key in ("method", "scenario"):
        if not isinstance(rec[key], str) or not rec[key]:
            raise bad(key, "a non-empty string")
    if not isinstance(rec["episodes"], int) or isinstance(rec["episodes"], bool) or rec["episodes"] < 1:
        raise bad("episodes", "an integer >= 1")
    if not isinstance(rec["seed"], int) or isinstance(rec["seed"], bool):
        raise bad("seed", "an integer")
    for key in RATE_KEYS + (("out_of_bounds_rate",) if "out_of_bounds_rate" in rec else ()):
        if not _number(rec[key]) or not 0.0 <= rec[key] <= 1.0:
            raise bad(key, "a rate in [0, 1]")
    ci = rec["success_ci95"]
    ok = isinstance(ci, list) and len(ci) == 2 and all(_number(c) for c in ci)
    if not (ok and 0 <= ci[0] <= ci[1] <= 1):
        raise bad("success_ci95", "[low, high] with 0 <= low <= high <= 1")
    if not ci[0] - 1e-9 <= rec["success_rate"] <= ci[1] + 1e-9:  # (the chart's error bars would be negative)
        raise bad("success_ci95", f"an interval around success_rate={rec['success_rate']!r}")
    if rec["mean_time_s"] is not None and not _number(rec["mean_time_s"]):
        raise bad("mean_time_s", "a number or null")
    if not _number(rec["formation_error"]):
        raise bad("formation_error", "a finite number")
    for key in OPTIONAL_NUMBERS:
        if key in rec and rec[key] is not None and not _number(rec[key]):
            raise bad(key, "a finite number")
    if "overrides" in rec and not (isinstance(rec["overrides"], list)
                                   and all(isinstance(o, str) for o in rec["overrides"])):
        raise bad("overrides", "a list of command-line overrides")
    causes = rec.get("failure_causes")
    if causes:  # absent or empty: the rates as written
        counts = list(causes.values()) if isinstance(causes, dict) else []
        if not (counts and all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in counts)
                and sum(counts) <= rec["episodes"]):
            raise bad("failure_causes", "episode counts per outcome (integers >= 0, summing to <= episodes)")
        unknown = sorted(set(causes) - set(FAILURES))
        if unknown:  # a count under another name would drop out of the rates below without a word
            raise bad("failure_causes", f"counts of the outcomes {', '.join(FAILURES)} (unknown: {', '.join(unknown)})")
        if abs(rec["success_rate"] * rec["episodes"] + sum(counts) - rec["episodes"]) > 1e-6 * rec["episodes"]:
            raise bad("failure_causes", f"the failures of the {rec['episodes']} episodes beside success_rate="
                                        f"{rec['success_rate']!r} (successes and failures do not add up to episodes)")
        # results.json files written before session 28 counted an episode that collided and left the field in the
        # same step in both rates (their sum could pass 1)
        rec.update(outcome_rates(causes, rec["episodes"]))
    return rec


def find_results(folder: Path) -> list[Path]:
    """results.json files below folder (recursively), sorted by path."""
    if not folder.exists():
        raise ReportError(f"{folder}: no such folder")
    if not folder.is_dir():
        raise ReportError(f"{folder}: not a folder")
    found = sorted(p for p in folder.rglob("results.json") if p.is_file())
    if not found:
        raise ReportError(f"{folder}: no results.json below this folder (run `python run.py -m ...` first)")
    return found


def _rank(name: str, order: Sequence[str]) -> tuple[int, str]:
    return (order.index(name), "") if name in order else (len(order), name)


def _natural(text: str) -> list[tuple[int, float, str]]:
    """Sort key that orders the numbers in ``text`` by value (env.num_agents=3 before =10)."""
    return [(0, float(part), "") if i % 2 else (1, 0.0, part)
            for i, part in enumerate(re.split(r"(-?\d+(?:\.\d+)?(?:e-?\d+)?)", text))]


def _finished_at(path: Path, rec: Mapping[str, Any]) -> float:
    """When the run that wrote ``rec`` finished: its results.json's ``finished_at``, which a copy keeps (cp and git
    do not keep modification times), else (files written before session 32) the file's modification time."""
    try:
        return datetime.fromisoformat(str(rec["finished_at"])).timestamp()
    except (KeyError, ValueError):
        return path.stat().st_mtime


def collect(folder: Path) -> tuple[pd.DataFrame, list[str]]:
    """All results below folder, one row per (scenario, method, seed, episode overrides) cell in paper order
    (column ``episode_overrides``: :func:`episode_overrides` joined by spaces, "" for none), and notes."""
    cells: dict[tuple[str, str, int, str, str], list[tuple[float, Path, dict[str, Any]]]] = {}
    for path in find_results(folder):
        rec = load_result(path)
        key = (rec["scenario"], rec["method"], rec["seed"], " ".join(episode_overrides(rec)),
               " ".join(variant_overrides(rec)))
        cells.setdefault(key, []).append((_finished_at(path, rec), path, rec))
    notes: list[str] = []
    rows = []
    other_worlds: dict[str, list[str]] = {}  # overrides -> the cells that ran with them
    for (scenario, method, seed, own, variant), found in cells.items():
        found.sort(key=lambda t: (t[0], str(t[1])))
        _, path, rec = found[-1]
        if len(found) > 1:
            older = ", ".join(str(p.relative_to(folder)) for _, p, _ in found[:-1])
            notes.append(f"duplicate cell ({method}, {scenario}, seed {seed}"
                         f"{''.join(', ' + o for o in (own, variant) if o)}): kept the "
                         f"newest {path.relative_to(folder)}, ignored {older}")
        if own:
            other_worlds.setdefault(own, []).append(f"{method} ({scenario}, seed {seed})")
        lo, hi = rec["success_ci95"]
        rows.append({
            "scenario": scenario, "method": method, "episode_overrides": own, "variant_overrides": variant,
            "episodes": rec["episodes"],
            "seed": rec["seed"],
            "success_rate": rec["success_rate"], "success_ci_low": lo, "success_ci_high": hi,
            "mean_time_s": math.nan if rec["mean_time_s"] is None else rec["mean_time_s"],
            "formation_error": rec["formation_error"], "collision_rate": rec["collision_rate"],
            "timeout_rate": rec["timeout_rate"],
            **{k: math.nan if rec.get(k) is None else rec[k] for k in
               ("out_of_bounds_rate", "distance_error_m", "path_length_m", "min_separation_m")},
            "source": str(path.relative_to(folder)),
        })
    for own, where in sorted(other_worlds.items(), key=lambda t: _natural(t[0])):
        whose = "their scenarios'" if len(where) > 1 else "its scenario's"
        notes.append(f"{', '.join(where)} ran with {own}: not {whose} own episodes (rows named by it)")
    rows.sort(key=lambda r: (_rank(r["scenario"], SCENARIO_ORDER), _rank(r["method"], METHOD_ORDER),
                             _natural(r["episode_overrides"]), _natural(r["variant_overrides"]), r["seed"]))
    table = pd.DataFrame(rows, columns=list(CSV_COLUMNS))
    protocols = sorted({(int(r["episodes"]), int(r["seed"])) for r in rows})
    if len({e for e, _ in protocols}) > 1:  # several seeds of one length are a protocol, not a mismatch
        notes.append("cells differ in protocol (episodes, seed): "
                     + ", ".join(f"({e}, {s})" for e, s in protocols) + "; compare only like with like")
    return table, notes


def add_paper(table: pd.DataFrame) -> pd.DataFrame:
    """SPEC 10 beside ours: columns paper_success_rate, paper_mean_time_s, paper_in_ci (NaN/None: absent, and for
    a cell whose overrides drew other episodes than its scenario's)."""
    out = table.copy()
    paper = [None if own or variant else PAPER.get((s, m))  # a variant (another checkpoint, ...) is not the method
             for s, m, own, variant in zip(out["scenario"], out["method"], out["episode_overrides"],
                                           out["variant_overrides"], strict=True)]
    out["paper_success_rate"] = [math.nan if p is None else p[0] for p in paper]
    out["paper_mean_time_s"] = [math.nan if p is None or p[1] is None else p[1] for p in paper]
    out["paper_in_ci"] = [None if p is None else bool(lo - 1e-12 <= p[0] <= hi + 1e-12) for p, lo, hi in
                          zip(paper, out["success_ci_low"], out["success_ci_high"], strict=True)]
    return out


# ----------------------------------------------------------------------------------------------- writing
def _pct(x: float) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f} %"


def _sec(x: float) -> str:
    return "-" if x is None or math.isnan(x) else f"{x:.1f}"


def _label(method: str, own: str = "") -> str:
    """A method's name in the tables and the chart, with the overrides that drew its cell's episodes if any."""
    name = METHOD_LABELS.get(method, method)
    return f"{name} ({own})" if own else name


def _md(df: pd.DataFrame, names: int = 2) -> str:
    """Markdown via tabulate; cells are already formatted text (no re-parsing), the first ``names`` columns
    (names) left, numbers right."""
    align = ["left"] * names + ["right"] * (df.shape[1] - names)
    return df.to_markdown(index=False, disable_numparse=True, colalign=align)


def _several_seeds(table: pd.DataFrame) -> bool:
    """Whether the cells span several evaluation seeds (then tables name each row's seed, the chart a bar each)."""
    return table["seed"].nunique() > 1


def main_table(table: pd.DataFrame) -> str:
    """The Markdown table of every cell: success [CI], mean time, formation error, failure rates."""
    several = _several_seeds(table)
    main = pd.DataFrame({
        "scenario": table["scenario"],
        "method": [_label(m, " ".join(x for x in (o, v) if x)) for m, o, v in
                   zip(table["method"], table["episode_overrides"], table["variant_overrides"], strict=True)],
        **({"seed": table["seed"].astype(str)} if several else {}),
        "episodes": table["episodes"],
        "success [95 % CI]": [f"{_pct(p)} [{100 * lo:.1f}, {100 * hi:.1f}]" for p, lo, hi in
                              zip(table["success_rate"], table["success_ci_low"], table["success_ci_high"],
                                  strict=True)],
        "mean time (s)": [_sec(t) for t in table["mean_time_s"]],
        "formation error": [f"{f:.4f}" for f in table["formation_error"]],
        "collision": [_pct(x) for x in table["collision_rate"]],
        "timeout": [_pct(x) for x in table["timeout_rate"]],
        "out of bounds": [_pct(x) for x in table["out_of_bounds_rate"]],
    })
    return _md(main, names=3 if several else 2)


def markdown(table: pd.DataFrame, notes: Sequence[str] = (), compare_to_paper: bool = False) -> str:
    """results.md: the main table, optionally the paper comparison, then the notes."""
    seeds = sorted(set(int(s) for s in table["seed"]))
    parts = ["# Results", "",
             f"{len(table)} cells, evaluation seed{'s' if len(seeds) > 1 else ''} "
             f"{', '.join(map(str, seeds))}. Success with its 95 % Wilson interval; mean time over the "
             "successful episodes only (- when none succeeded); formation error is the mean per-step f of SPEC 2.", "",
             main_table(table), ""]
    if compare_to_paper:
        t = add_paper(table)
        t = t[t["paper_success_rate"].notna()]
        parts += ["## Beside the paper (SPEC 10, Tables II and III)", ""]
        if len(t):
            several = _several_seeds(table)
            cmp = pd.DataFrame({
                "scenario": t["scenario"], "method": [_label(m) for m in t["method"]],
                **({"seed": t["seed"].astype(str)} if several else {}),
                "success (ours) [95 % CI]": [f"{_pct(p)} [{100 * lo:.1f}, {100 * hi:.1f}]" for p, lo, hi in
                                             zip(t["success_rate"], t["success_ci_low"], t["success_ci_high"],
                                                 strict=True)],
                "success (paper)": [_pct(p) for p in t["paper_success_rate"]],
                "paper inside our CI": ["yes" if x else "no" for x in t["paper_in_ci"]],
                "time s (ours)": [_sec(x) for x in t["mean_time_s"]],
                "time s (paper)": [_sec(x) for x in t["paper_mean_time_s"]],
            })
            parts += [_md(cmp, names=3 if several else 2), "",
                      "The paper gives no error bars, seeds or obstacle counts and used its own baseline "
                      "implementations; ours are measured on our scenarios, so the numbers may differ.", ""]
        else:
            parts += ["None of these cells is in the paper's tables.", ""]
    if notes:
        parts += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    return "\n".join(parts)


def _episodes(folder: Path, cell: Mapping[str, Any]) -> pd.Series:
    """Success per episode id from the episodes.csv beside a cell's results.json, which must count as many
    successes (the table beside the paired test shows results.json's)."""
    source = cell["source"]
    path = (folder / source).parent / "episodes.csv"
    try:
        eps = pd.read_csv(path)
        success = eps.set_index("episode")["success"].sort_index()
    except FileNotFoundError:
        raise ReportError(f"{path}: no episodes.csv beside {source} (--paired needs every episode)") from None
    except OSError as err:
        raise ReportError(f"{path}: cannot read ({err.strerror or err})") from None
    except (KeyError, ValueError, pd.errors.ParserError) as err:
        why = " ".join(str(err).split())  # pandas' parser messages end in a newline
        raise ReportError(f"{path}: not an episodes.csv with episode and success columns ({why})") from None
    if success.dtype != bool:
        raise ReportError(f"{path}: the success column holds {success.dtype}, not True/False")
    said = round(float(cell["success_rate"]) * int(cell["episodes"]))
    if len(success) == int(cell["episodes"]) and int(success.sum()) != said:
        raise ReportError(f"{path}: {int(success.sum())} successes, but {folder / source} says {said} of "
                          f"{int(cell['episodes'])} (files of two runs?)")
    return success


def _paired_row(scenario: str, seed: int | str, own: str, a: str, b: str, sa: pd.Series, sb: pd.Series
                ) -> dict[str, Any]:
    from scipy.stats import binomtest

    only_a, only_b = int((sa & ~sb).sum()), int((~sa & sb).sum())
    n = len(sa)
    return {"scenario": scenario, "seed": seed, "episode_overrides": own, "episodes": n, "a": a, "b": b,
            "a_success": int(sa.sum()), "b_success": int(sb.sum()), "only_a": only_a, "only_b": only_b,
            "difference": (only_a - only_b) / n,
            "p_value": binomtest(only_a, only_a + only_b).pvalue if only_a + only_b else 1.0}


def _cell(seed: int, own: str) -> str:
    return f"seed {seed}" + (f" ({own})" if own else "")


def paired(table: pd.DataFrame, folder: Path, a: str, b: str) -> tuple[pd.DataFrame, list[str]]:
    """Per scenario, episode overrides and seed where both ``a`` and ``b`` have a cell on the same episodes: the
    paired success counts and the exact McNemar p-value (a two-sided binomial test of the episodes only one of the
    two solved); where a scenario has several such seeds (with the same overrides), a row ``seed = "pooled"`` tests
    them together."""
    for m in (a, b):
        if m not in set(table["method"]):
            raise ReportError(f"--paired {a},{b}: no cell of method {m!r} below {folder}")
    rows, notes = [], []
    for scenario in table["scenario"].drop_duplicates():
        here = table[table["scenario"] == scenario]
        cells_a, cells_b = {}, {}
        for m, cells in ((a, cells_a), (b, cells_b)):
            variants: dict[tuple[int, str], list[Any]] = {}
            for _, r in here[here["method"] == m].iterrows():
                variants.setdefault((int(r["seed"]), r["episode_overrides"]), []).append(r)
            for k, found in variants.items():
                if len(found) > 1:  # which of them to pair is the user's choice: eval.label names each apart
                    notes.append(f"paired {a},{b} in {scenario}: {m} has {len(found)} variants on {_cell(*k)} ("
                                 + "; ".join(r["variant_overrides"] or "no overrides" for r in found)
                                 + "), skipped; name them apart with eval.label")
                else:
                    cells[k] = found[0]
        if not cells_a or not cells_b:
            continue
        keys = [k for k in cells_a if k in cells_b]  # the same seed and the same episode-changing overrides
        if not keys:
            notes.append(f"paired {a},{b} in {scenario}: not the same episodes ({', '.join(_cell(*k) for k in cells_a)}"
                         f" against {', '.join(_cell(*k) for k in cells_b)}), skipped")
            continue
        alone = [f"{m} {_cell(*k)}" for m, cells in ((a, cells_a), (b, cells_b)) for k in cells if k not in keys]
        if alone:
            notes.append(f"paired {a},{b} in {scenario}: no partner for {', '.join(alone)}, skipped")
        for own in dict.fromkeys(o for _, o in keys):
            pool_a, pool_b = [], []
            for seed in (x for x, o in keys if o == own):
                ca, cb = cells_a[seed, own], cells_b[seed, own]
                if ca["episodes"] != cb["episodes"]:
                    notes.append(f"paired {a},{b} in {scenario}: not the same episodes ({_cell(seed, own)}: "
                                 f"{ca['episodes']} against {cb['episodes']}), skipped")
                    continue
                sa, sb = _episodes(folder, ca), _episodes(folder, cb)
                if not sa.index.equals(sb.index) or len(sa) != int(ca["episodes"]):
                    short = [f"{folder / Path(c['source']).parent / 'episodes.csv'} has {len(e)}"
                             for c, e in ((ca, sa), (cb, sb)) if len(e) != int(ca["episodes"])]
                    notes.append(f"paired {a},{b} in {scenario}: the episodes.csv files do not hold the same "
                                 f"{int(ca['episodes'])} episodes ({_cell(seed, own)}"
                                 + (f"; {', '.join(short)}" if short else "") + "), skipped")
                    continue
                rows.append(_paired_row(scenario, seed, own, a, b, sa, sb))
                pool_a.append(sa.reset_index(drop=True))
                pool_b.append(sb.reset_index(drop=True))
            if len(pool_a) > 1:
                rows.append(_paired_row(scenario, "pooled", own, a, b, pd.concat(pool_a), pd.concat(pool_b)))
    if not rows:
        why = f": {'; '.join(notes)}" if notes else ""  # what kept each scenario out (a truncated file, ...)
        raise ReportError(f"--paired {a},{b}: no scenario where both ran the same episodes below {folder}{why}")
    return pd.DataFrame(rows), notes


def expand_pair(methods: Sequence[str], a: str, b: str) -> list[tuple[str, str]]:
    """``(a, b)`` itself, or for patterns with one ``*`` each, the pairs of method labels whose ``*`` part (a
    training run: ``ours_*`` matches ``ours_31``) is the same, in natural order."""
    if "*" not in a + b:
        return [(a, b)]
    if a.count("*") != 1 or b.count("*") != 1:
        raise ReportError(f"--paired {a},{b}: a pair of patterns needs one * in each, standing for the same training "
                          "run in both (e.g. --paired 'candidate_*,baseline_*')")
    found = []
    for pattern in (a, b):
        regex = re.compile(re.escape(pattern).replace(r"\*", "(.+)"))
        found.append({m.group(1): name for name in methods if (m := regex.fullmatch(name))})
    runs = sorted(set(found[0]) & set(found[1]), key=_natural)
    if not runs:
        def named(f: dict[str, str]) -> str:
            return ", ".join(sorted(f.values(), key=_natural)) or "nothing"
        raise ReportError(f"--paired {a},{b}: no run that both patterns name ({a} matches {named(found[0])}; {b} "
                          f"matches {named(found[1])})")
    return [(found[0][r], found[1][r]) for r in runs]


def across_runs(pairs: pd.DataFrame, a: str, b: str) -> pd.DataFrame:
    """Per scenario and episode overrides: each training run's difference in success (its pooled row where it ran
    several seeds), the runs that favour each pattern, and the exact two-sided sign test over the runs that differ
    (no more than 0.5 from two runs, however many episodes each played)."""
    from scipy.stats import binomtest

    rows = []
    for (scenario, own), here in pairs.groupby(["scenario", "episode_overrides"], sort=False):
        per_run = []
        for (ra, rb), rows_ab in here.groupby(["a", "b"], sort=False):
            pooled = rows_ab[rows_ab["seed"].astype(str) == "pooled"]
            per_run.append((ra, rb, float((pooled if len(pooled) else rows_ab).iloc[0]["difference"])))
        diffs = [d for *_, d in per_run]
        favour_a, favour_b = sum(d > 0 for d in diffs), sum(d < 0 for d in diffs)
        rows.append({"scenario": scenario, "episode_overrides": own, "a": a, "b": b, "runs": len(per_run),
                     "runs_a": ";".join(x for x, *_ in per_run), "runs_b": ";".join(x for _, x, *_ in per_run),
                     "differences": ";".join(f"{d:+.4f}" for d in diffs),
                     "mean_difference": sum(diffs) / len(diffs), "favour_a": favour_a, "favour_b": favour_b,
                     "sign_test_p": (binomtest(favour_a, favour_a + favour_b).pvalue
                                     if favour_a + favour_b else 1.0)})
    return pd.DataFrame(rows)


def runs_markdown(runs: pd.DataFrame) -> str:
    a, b = runs["a"].iloc[0], runs["b"].iloc[0]
    t = pd.DataFrame({
        "scenario": [f"{x} ({o})" if o else x for x, o in zip(runs["scenario"], runs["episode_overrides"],
                                                                 strict=True)],
        "training runs": runs["runs"],
        "difference per run": [", ".join(f"{100 * float(d):+.1f}" for d in ds.split(";")) + " pts"
                               for ds in runs["differences"]],
        "mean": [f"{100 * d:+.1f} pts" for d in runs["mean_difference"]],
        f"runs favouring {a}": runs["favour_a"], f"runs favouring {b}": runs["favour_b"],
        "sign test p": [f"{p:.3g}" for p in runs["sign_test_p"]],
    })
    return "\n".join([f"## Across training runs: {a} against {b}", "",
                      "Each run's difference in success on the same episodes (its pooled row where it ran several "
                      "seeds); p is the exact two-sided sign test over the runs that differ. The McNemar tests "
                      "above compare checkpoints; this compares the recipes, and needs at least 6 runs to reach "
                      "p < 0.05.", "", _md(t, names=1), ""])


def paired_markdown(pairs: pd.DataFrame) -> str:
    if pairs[["a", "b"]].drop_duplicates().shape[0] > 1:  # --paired 'A_*,B_*': one section per training run
        return "\n".join(paired_markdown(rows) for _, rows in pairs.groupby(["a", "b"], sort=False))
    a, b = pairs["a"].iloc[0], pairs["b"].iloc[0]
    t = pd.DataFrame({
        "scenario": [f"{x} ({o})" if o else x for x, o in zip(pairs["scenario"], pairs["episode_overrides"],
                                                                 strict=True)],
        "seed": pairs["seed"].astype(str), "episodes": pairs["episodes"],
        f"{_label(a)} success": [f"{k} ({_pct(k / n)})" for k, n in zip(pairs["a_success"], pairs["episodes"],
                                                                        strict=True)],
        f"{_label(b)} success": [f"{k} ({_pct(k / n)})" for k, n in zip(pairs["b_success"], pairs["episodes"],
                                                                        strict=True)],
        f"only {a}": pairs["only_a"], f"only {b}": pairs["only_b"],
        "difference": [f"{100 * d:+.1f} pts" for d in pairs["difference"]],
        "McNemar p": [f"{p:.3g}" for p in pairs["p_value"]],
    })
    return "\n".join([f"## Paired: {_label(a)} against {_label(b)}", "",
                      "The same episodes for both; p is the exact McNemar test (two-sided binomial test of the "
                      "episodes only one of the two solved); a pooled row tests the seeds above it together.", "",
                      _md(t, names=2), ""])


def bar_chart(table: pd.DataFrame, path: Path, compare_to_paper: bool = False) -> Path:
    """Success rates (%) with Wilson 95 % error bars, one group of bars per scenario."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = list(dict.fromkeys(table["scenario"]))
    several = _several_seeds(table)  # then one bar per (method, episode overrides, seed)

    def series(r: Any) -> str:  # a bar's name: the method, its cell's episode overrides and (several) seed
        return _label(r.method, ", ".join(x for x in (r.episode_overrides, r.variant_overrides,
                                                      f"seed {r.seed}" if several else "") if x))

    rows = sorted(table.itertuples(index=False), key=lambda r: (_rank(r.method, METHOD_ORDER),
                                                                  _natural(r.episode_overrides), r.seed))
    methods = list(dict.fromkeys(series(r) for r in rows))
    width = 0.8 / len(methods)
    legend = max(2.0, 0.07 * max(map(len, methods)))  # inches right of the axes for the longest name
    fig, ax = plt.subplots(figsize=(max(4.5, 1.1 * len(scenarios) * max(1, len(methods)) ** 0.5 + legend), 4),
                           dpi=120)
    cells = {(r.scenario, series(r)): r for r in rows}
    paper_x: list[float] = []
    paper_y: list[float] = []
    for j, method in enumerate(methods):
        xs, ys, lo, hi = [], [], [], []
        for i, scenario in enumerate(scenarios):
            r = cells.get((scenario, method))
            if r is None:
                continue
            x = i - 0.4 + width * (j + 0.5)
            xs.append(x)
            ys.append(100 * r.success_rate)
            lo.append(100 * (r.success_rate - r.success_ci_low))
            hi.append(100 * (r.success_ci_high - r.success_rate))
            if (compare_to_paper and not r.episode_overrides and not r.variant_overrides
                    and (scenario, r.method) in PAPER):
                paper_x.append(x)
                paper_y.append(100 * PAPER[(scenario, r.method)][0])
        # tab10 repeats after ten methods (the full table has eleven); tab20 keeps every bar its own colour
        # (its dark shades first, then the light ones, so neighbours differ)
        color = f"C{j}" if len(methods) <= 10 else plt.get_cmap("tab20")((2 * j) % 20 + (2 * j // 20) % 2)
        ax.bar(xs, ys, width * 0.92, yerr=[lo, hi], capsize=3, label=method, color=color,
               error_kw={"lw": 1})
    if paper_x:
        ax.plot(paper_x, paper_y, ls="none", marker="_", ms=14, mew=2, color="k", label="paper (SPEC 10)")
    ax.set_xticks(range(len(scenarios)), scenarios)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success rate (%)")
    ax.set_title("Success rate with 95 % Wilson interval")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def report(folder: Path | str, compare_to_paper: bool = False, pair: tuple[str, str] | None = None) -> Report:
    """Gather, then write results.md, results.csv and success_rates.png (and paired.csv) into folder."""
    folder = Path(folder)
    table, notes = collect(folder)
    csv_table = add_paper(table) if compare_to_paper else table
    pairs = runs = None
    if pair is not None:
        found, pair_notes = [], []
        for a, b in expand_pair(list(dict.fromkeys(table["method"])), *pair):
            rows, more = paired(table, folder, a, b)
            found.append(rows)
            pair_notes += more
        pairs = pd.concat(found, ignore_index=True)
        notes = notes + pair_notes
        if "*" in "".join(pair):
            runs = across_runs(pairs, *pair)
    paths = {"md": folder / "results.md", "csv": folder / "results.csv", "png": folder / "success_rates.png"}
    paired_csv, runs_csv = folder / "paired.csv", folder / "paired_runs.csv"
    try:
        text = markdown(table, notes, compare_to_paper)
        if pairs is not None:
            text += "\n" + paired_markdown(pairs)
            paths["paired"] = paired_csv
            pairs.to_csv(paired_csv, index=False)
        if runs is not None:
            text += "\n" + runs_markdown(runs)
            paths["runs"] = runs_csv
            runs.to_csv(runs_csv, index=False)
        old_md = paths["md"].read_text(encoding="utf-8") if paths["md"].is_file() else ""
        paths["md"].write_text(text, encoding="utf-8")
        csv_table.to_csv(paths["csv"], index=False)
        bar_chart(table, paths["png"], compare_to_paper)
        if pairs is None and "## Paired" in old_md and paired_csv.is_file():
            paired_csv.unlink()  # an earlier --paired run's table: the results.md written now has no such section
            notes = notes + [f"removed {paired_csv} (written by an earlier --paired run; rerun with --paired to keep "
                             "it)"]
        if runs is None and "## Across training runs" in old_md and runs_csv.is_file():
            runs_csv.unlink()
            notes = notes + [f"removed {runs_csv} (written by an earlier --paired 'A_*,B_*' run)"]
    except OSError as err:
        raise ReportError(f"{err.filename or folder}: cannot write ({err.strerror or err})") from None
    return Report(csv_table, notes, paths, pairs, runs)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m formation.report", description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", type=Path,
                        help="a multirun folder, or any folder with results.json files below it")
    parser.add_argument("--compare-to-paper", action="store_true",
                        help="put SPEC section 10's numbers (the paper's Tables II and III) beside ours")
    parser.add_argument("--paired", metavar="A,B",
                        help="compare two methods episode by episode (exact McNemar test) where both ran the same "
                             "episodes; 'A_*,B_*' pairs the labels of each training run and adds a sign test across "
                             "the runs")
    args = parser.parse_args(argv)
    pair = None
    if args.paired is not None:
        pair = tuple(m.strip() for m in args.paired.split(","))
        if len(pair) != 2 or not all(pair) or pair[0] == pair[1]:
            print(f"error: --paired {args.paired!r}: name two different methods, e.g. --paired ours_distill,orca_f",
                  file=sys.stderr)
            return 2
    try:
        rep = report(args.folder, compare_to_paper=args.compare_to_paper, pair=pair)
    except ReportError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for note in rep.notes:
        print(f"note: {note}", file=sys.stderr)
    print(main_table(rep.table))
    if rep.paired is not None:
        print("\n" + paired_markdown(rep.paired))
    if rep.runs is not None:
        print("\n" + runs_markdown(rep.runs))
    print("wrote " + ", ".join(str(p) for p in rep.paths.values()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
