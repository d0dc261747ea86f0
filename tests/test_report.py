"""formation.report: the paper's table layout, duplicates, the paper comparison, bad input, and real
multiruns (submitit's local executor, the joblib preset with a sweep file) read back by the report."""

from __future__ import annotations

import json
import math
import os
import runpy
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pandas as pd
import pytest

from formation.env.geometry import formation_order
from formation.evaluate import wilson_interval
from formation.report import PAPER, collect, main, report

ROOT = Path(__file__).resolve().parents[1]


def put(folder: Path, method: str, scenario: str, k: int, n: int = 100, mean_time: float | None = 14.0,
        **extra: object) -> Path:
    """A results.json as formation.evaluate writes it, k successes of n."""
    folder.mkdir(parents=True, exist_ok=True)
    rec = {"method": method, "scenario": scenario, "episodes": n, "seed": 0, "success_rate": k / n,
           "success_ci95": list(wilson_interval(k, n)), "collision_rate": (n - k) / n, "timeout_rate": 0.0,
           "out_of_bounds_rate": 0.0, "mean_time_s": mean_time if k else None, "formation_error": 0.0123,
           "distance_error_m": 0.05, "path_length_m": 12.5, "min_separation_m": 0.2,
           "failure_causes": {"collision_agent": 0, "collision_dynamic": n - k, "collision_static": 0,
                              "out_of_bounds": 0, "timeout": 0}, "wall_time_s": 1.0} | extra
    path = folder / "results.json"
    path.write_text(json.dumps(rec, indent=2))
    return path


def test_failure_rates_are_by_outcome_one_per_episode(tmp_path: Path) -> None:
    """A results.json written before session 28 counted an episode that collided and left the field in one step
    in both rates (here 6 + 2 + 1 + 91 = 101 %); the report takes the rates from its outcomes, which add up."""
    causes = {"collision_agent": 0, "collision_dynamic": 5, "collision_static": 1, "out_of_bounds": 1, "timeout": 2}
    put(tmp_path / "a", "ours_distill", "medium", 91, collision_rate=0.07, out_of_bounds_rate=0.02,
        timeout_rate=0.0, failure_causes=causes)  # every rate as written differs from the outcomes'
    row = report(tmp_path).table.iloc[0]
    assert (row["collision_rate"], row["out_of_bounds_rate"], row["timeout_rate"]) == pytest.approx((0.06, 0.01, 0.02))
    # and results.md puts each in its own column: collision, timeout, out of bounds
    line = next(x for x in (tmp_path / "results.md").read_text().splitlines() if "shield distilled" in x)
    assert [c.strip() for c in line.strip("|").split("|")][-3:] == ["6.0 %", "2.0 %", "1.0 %"]
    put(tmp_path / "a", "ours_distill", "medium", 91, failure_causes={"collision_dynamic": 120})
    with pytest.raises(Exception, match="failure_causes"):
        report(tmp_path)


def test_layout_order_and_numbers(tmp_path: Path):
    # Written in scrambled order and nesting; the table comes out in the paper's order, others last.
    put(tmp_path / "x" / "3_apf_f_dense", "apf_f", "dense", 53)
    put(tmp_path / "0_ours_sparse", "ours", "sparse", 100, mean_time=12.1)
    put(tmp_path / "deep" / "er" / "zeta_dense", "zeta", "dense", 10)
    put(tmp_path / "alpha_dense", "alpha", "dense", 20)
    put(tmp_path / "2_orca_f_dense", "orca_f", "dense", 79)
    put(tmp_path / "straight_custom", "straight", "custom", 0)
    put(tmp_path / "mappo_dense", "mappo", "dense", 93)
    put(tmp_path / "straight_empty", "straight", "empty", 5, n=5, mean_time=12.4)
    put(tmp_path / "ours_arena", "ours", "arena", 9, n=10)
    rep = report(tmp_path)
    t = rep.table
    assert list(zip(t["scenario"], t["method"], strict=True)) == [
        ("empty", "straight"), ("sparse", "ours"), ("dense", "mappo"), ("dense", "orca_f"),
        ("dense", "apf_f"), ("dense", "alpha"), ("dense", "zeta"), ("arena", "ours"), ("custom", "straight")]
    assert rep.notes == ["cells differ in protocol (episodes, seed): (5, 0), (10, 0), (100, 0); "
                         "compare only like with like"]
    csv = pd.read_csv(tmp_path / "results.csv")
    assert list(csv["method"]) == list(t["method"])
    row = csv[(csv["scenario"] == "dense") & (csv["method"] == "orca_f")].iloc[0]
    assert row["success_rate"] == 0.79 and row["collision_rate"] == pytest.approx(0.21)
    assert (row["success_ci_low"], row["success_ci_high"]) == pytest.approx(wilson_interval(79, 100))
    assert row["source"] == "2_orca_f_dense/results.json"
    assert math.isnan(csv[csv["scenario"] == "custom"].iloc[0]["mean_time_s"])  # null: nobody succeeded
    md = (tmp_path / "results.md").read_text()
    lo, hi = wilson_interval(79, 100)
    assert f"79.0 % [{100 * lo:.1f}, {100 * hi:.1f}]" in md
    assert "| ORCA-F " in md and "| ours (LSTM) " in md and "0.0123" in md and "12.1" in md
    assert "Beside the paper" not in md
    assert (tmp_path / "success_rates.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_duplicates_keep_the_newest(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    old = put(tmp_path / "run1" / "0_ours_dense", "ours", "dense", 50)
    new = put(tmp_path / "run2" / "0_ours_dense", "ours", "dense", 90)
    put(tmp_path / "run2" / "1_mappo_dense", "mappo", "dense", 80)
    os.utime(old, (1_000_000, 1_000_000))  # run1 is the older one, whatever the file system did
    assert main([str(tmp_path)]) == 0
    t = pd.read_csv(tmp_path / "results.csv")
    assert len(t) == 2 and t.iloc[0]["success_rate"] == 0.9
    assert t.iloc[0]["source"] == "run2/0_ours_dense/results.json"
    err = capsys.readouterr().err
    assert "duplicate cell (ours, dense, seed 0): kept the newest run2/0_ours_dense/results.json" in err
    assert "ignored run1/0_ours_dense/results.json" in err
    assert "duplicate cell (ours, dense, seed 0)" in (tmp_path / "results.md").read_text()
    # The other way round: touching run1 makes it the newest.
    os.utime(old, (new.stat().st_mtime + 10,) * 2)
    assert report(tmp_path).table.iloc[0]["success_rate"] == 0.5


def test_compare_to_paper(tmp_path: Path):
    put(tmp_path / "a", "ours", "dense", 97)  # the paper's 97 %: inside our interval
    put(tmp_path / "b", "orca_f", "sparse", 50)  # the paper's 92 % is far outside
    put(tmp_path / "c", "straight", "sparse", 0)  # not in the paper
    rep = report(tmp_path, compare_to_paper=True)
    t = rep.table.set_index(["scenario", "method"])
    assert t.loc[("dense", "ours"), "paper_success_rate"] == PAPER[("dense", "ours")][0] == 0.97
    assert t.loc[("dense", "ours"), "paper_mean_time_s"] == 14.1
    assert bool(t.loc[("dense", "ours"), "paper_in_ci"])
    assert not t.loc[("sparse", "orca_f"), "paper_in_ci"]
    assert math.isnan(t.loc[("sparse", "straight"), "paper_success_rate"])
    csv = pd.read_csv(tmp_path / "results.csv")
    assert {"paper_success_rate", "paper_mean_time_s", "paper_in_ci"} <= set(csv.columns)
    md = (tmp_path / "results.md").read_text()
    section = md.split("## Beside the paper")[1]
    assert "92.0 %" in section and "97.0 %" in section and "18.4" in section
    assert "straight" not in section
    # APF-F on dense: the paper gives no time.
    put(tmp_path / "d", "apf_f", "dense", 60)
    report(tmp_path, compare_to_paper=True)
    line = next(x for x in (tmp_path / "results.md").read_text().split("## Beside the paper")[1].splitlines()
                if "APF-F" in x)
    assert line.rstrip("| ").endswith("-")


def _bad(path: Path, text: str) -> Path:
    path.mkdir(parents=True)
    (path / "results.json").write_text(text)
    return path / "results.json"


@pytest.mark.parametrize(("case", "expected"), [
    ("empty", "no results.json below this folder"),
    ("missing", "no such folder"),
    ("truncated", "not valid JSON"),
    ("incomplete", "incomplete, missing success_rate, success_ci95"),
    ("not_object", "expected a JSON object"),
    ("bad_rate", "collision_rate=1.5 is not a rate in [0, 1]"),
    ("bad_ci", "success_ci95='wide' is not [low, high]"),
])
def test_bad_input_is_one_line_naming_the_file(tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str,
                                                expected: str):
    good = put(tmp_path / "good", "ours", "dense", 90)
    root = tmp_path
    named = tmp_path
    if case == "empty":
        good.unlink()
        named = root
    elif case == "missing":
        root = named = tmp_path / "nowhere"
    else:
        rec = json.loads(good.read_text())
        partial = {k: v for k, v in rec.items() if k not in ("success_rate", "success_ci95")}
        text = {"truncated": good.read_text()[:40],
                "incomplete": json.dumps(partial),
                "not_object": "[1, 2]",
                "bad_rate": json.dumps(rec | {"collision_rate": 1.5}),
                "bad_ci": json.dumps(rec | {"success_ci95": "wide"})}[case]
        named = _bad(tmp_path / "broken" / "1_x_y", text)
    assert main([str(root)]) == 2
    out = capsys.readouterr()
    lines = out.err.strip().splitlines()
    assert len(lines) == 1, out.err
    assert lines[0].startswith(f"error: {named}") and expected in lines[0]
    assert "Traceback" not in out.err and out.out == ""
    assert not (root / "results.md").exists()


def _episodes_csv(results: Path, success: list[bool]) -> None:
    pd.DataFrame({"episode": range(len(success)), "success": success,
                  "cause": ["success" if x else "collision_dynamic" for x in success]}).to_csv(
        results.parent / "episodes.csv", index=False)


def test_paired_comparison_counts_the_discordant_episodes(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """--paired A,B: same episodes, so the test is on the episodes only one method solved (exact McNemar)."""
    from scipy.stats import binomtest

    a = [True] * 14 + [False] * 2 + [True] * 2 + [False] * 2   # 16 of 20
    b = [True] * 8 + [False] * 6 + [True] * 2 + [False] * 4    # 10 of 20: A alone 8, B alone 2
    _episodes_csv(put(tmp_path / "0_ours_dense", "ours", "dense", 16, n=20), a)
    _episodes_csv(put(tmp_path / "1_orca_f_dense", "orca_f", "dense", 10, n=20), b)
    _episodes_csv(put(tmp_path / "2_ours_sparse", "ours", "sparse", 20, n=20), [True] * 20)
    _episodes_csv(put(tmp_path / "3_orca_f_sparse", "orca_f", "sparse", 20, n=20, seed=1000), [True] * 20)
    _episodes_csv(put(tmp_path / "4_ours_medium", "ours", "medium", 20, n=20), [True] * 20)
    _episodes_csv(put(tmp_path / "5_orca_f_medium", "orca_f", "medium", 20, n=20), [True] * 20)
    _episodes_csv(put(tmp_path / "6_ours_empty", "ours", "empty", 20, n=20), [True] * 20)
    _episodes_csv(put(tmp_path / "7_orca_f_empty", "orca_f", "empty", 20, n=20), [True] * 19)
    assert main([str(tmp_path), "--paired", "ours,orca_f"]) == 0
    out = capsys.readouterr()
    pairs = pd.read_csv(tmp_path / "paired.csv").set_index("scenario")
    # sparse: other episodes (seed 1000); empty: an episodes.csv one episode short. Both skipped with a note.
    assert list(pairs.index) == ["medium", "dense"]
    assert pairs.loc["medium", "p_value"] == 1.0 and pairs.loc["medium", "difference"] == 0.0  # no discordant pair
    row = pairs.reset_index().iloc[1]
    counts = (row["scenario"], row["a_success"], row["b_success"], row["only_a"], row["only_b"])
    assert counts == ("dense", 16, 10, 8, 2)
    assert row["difference"] == pytest.approx(0.3) and row["p_value"] == pytest.approx(binomtest(8, 10).pvalue)
    assert "not the same episodes" in out.err and "do not hold the same 20 episodes" in out.err
    assert f"{tmp_path / '7_orca_f_empty' / 'episodes.csv'} has 19" in out.err  # which file is short
    assert "## Paired: ours (LSTM) against ORCA-F" in out.out
    assert "## Paired" in (tmp_path / "results.md").read_text()
    # Rerun without --paired: results.md loses the section, so the old paired.csv must not stay behind.
    assert main([str(tmp_path)]) == 0
    assert "## Paired" not in (tmp_path / "results.md").read_text() and not (tmp_path / "paired.csv").exists()
    assert "removed" in capsys.readouterr().err
    # A paired.csv this tool did not write beside a results.md without the section stays.
    (tmp_path / "paired.csv").write_text("mine\n")
    assert main([str(tmp_path)]) == 0
    assert (tmp_path / "paired.csv").read_text() == "mine\n"


def test_paired_patterns_compare_recipes_across_training_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """--paired 'cand_*,base_*': one McNemar block per training run the * names in both (natural order), then the
    runs' differences and the exact sign test over them; a label with no partner is left out."""
    win = [True] * 10 + [False] * 10       # 10 of 20
    lose = [True] * 4 + [False] * 16       # 4 of 20: the candidate alone on 6
    _episodes_csv(put(tmp_path / "c10", "cand_10", "dense", 10, n=20), win)
    _episodes_csv(put(tmp_path / "b10", "base_10", "dense", 4, n=20), lose)
    _episodes_csv(put(tmp_path / "c2", "cand_2", "dense", 4, n=20), lose)
    _episodes_csv(put(tmp_path / "b2", "base_2", "dense", 10, n=20), win)
    _episodes_csv(put(tmp_path / "c3", "cand_3", "dense", 10, n=20), win)  # no base_3
    assert main([str(tmp_path), "--paired", "cand_*,base_*"]) == 0
    out = capsys.readouterr().out
    pairs = pd.read_csv(tmp_path / "paired.csv")
    assert list(pairs["a"]) == ["cand_2", "cand_10"] and list(pairs["b"]) == ["base_2", "base_10"]
    assert list(pairs["only_a"]) == [0, 6] and list(pairs["only_b"]) == [6, 0]
    runs = pd.read_csv(tmp_path / "paired_runs.csv").iloc[0]
    assert (runs["runs"], runs["favour_a"], runs["favour_b"], runs["sign_test_p"]) == (2, 1, 1, 1.0)
    assert runs["differences"] == "-0.3000;+0.3000" and runs["mean_difference"] == pytest.approx(0.0)
    assert "## Paired: cand_2 against base_2" in out and "## Paired: cand_10 against base_10" in out
    assert "## Across training runs: cand_* against base_*" in (tmp_path / "results.md").read_text()
    assert "-30.0, +30.0 pts" in out
    main([str(tmp_path)])  # without --paired the sign-test table goes with its section
    assert not (tmp_path / "paired_runs.csv").exists() and "removed" in capsys.readouterr().err


@pytest.mark.parametrize(("arg", "expected"), [
    ("cand_*,base", "needs one * in each"),
    ("cand_**,base_*", "needs one * in each"),
    ("other_*,base_*", "no run that both patterns name (other_* matches nothing; base_* matches base_1)"),
])
def test_paired_patterns_bad_input_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str], arg: str,
                                               expected: str) -> None:
    _episodes_csv(put(tmp_path / "c1", "cand_1", "dense", 10, n=20), [True] * 10 + [False] * 10)
    _episodes_csv(put(tmp_path / "b1", "base_1", "dense", 10, n=20), [True] * 10 + [False] * 10)
    assert main([str(tmp_path), "--paired", arg]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --paired") and expected in err[0], err


def test_runs_whose_overrides_change_the_episodes_are_noted_and_not_paired(tmp_path: Path,
                                                                         capsys: pytest.CaptureFixture[str]) -> None:
    """A run with scenario.* (or spawn-changing env.*) overrides drew other episodes than its seed's: the report
    says so, and a pair across such runs is skipped; sensing-side overrides (env.sensing_radius) keep the pair."""
    flags = [True] * 10 + [False] * 10
    _episodes_csv(put(tmp_path / "a", "straight", "dense", 10, n=20, overrides=["scenario=dense"]), flags)
    _episodes_csv(put(tmp_path / "b", "straight_b", "dense", 20, n=20,
                      overrides=["scenario=dense", "scenario.num_dynamic=0", "+scenario.num_static=0"]), [True] * 20)
    _episodes_csv(put(tmp_path / "c", "straight_c", "dense", 12, n=20,
                      overrides=["env.sensing_radius=8", "env.obs_noise_pos=0.05"]), [True] * 12 + [False] * 8)
    with pytest.raises(Exception, match="no scenario where both ran the same episodes"):
        report(tmp_path, pair=("straight_b", "straight"))
    rep = report(tmp_path, pair=("straight_c", "straight"))
    assert rep.paired is not None and int(rep.paired["only_a"].iloc[0]) == 2
    assert any("straight_b (dense, seed 0) ran with scenario.num_dynamic=0 scenario.num_static=0: not its "
               "scenario's own episodes" in n for n in rep.notes)
    assert not any("straight_c" in n for n in rep.notes)
    put(tmp_path / "a", "straight", "dense", 10, n=20, overrides="scenario=dense")
    assert main([str(tmp_path)]) == 2 and "overrides" in capsys.readouterr().err


def test_a_pair_with_only_a_truncated_file_says_why(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """No pairable scenario: the error names the short episodes.csv (it said only 'no scenario where both ran')."""
    _episodes_csv(put(tmp_path / "0_ours_empty", "ours", "empty", 20, n=20), [True] * 20)
    _episodes_csv(put(tmp_path / "1_orca_f_empty", "orca_f", "empty", 20, n=20), [True] * 3)
    assert main([str(tmp_path), "--paired", "ours,orca_f"]) == 2
    err = capsys.readouterr().err
    assert "no scenario where both ran the same episodes" in err and err.count("\n") == 1
    assert f"{tmp_path / '1_orca_f_empty' / 'episodes.csv'} has 3" in err


def test_several_seeds_are_cells_of_their_own_and_pool(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """Seeds 0 and 1000 of two methods: a row per seed in every table, and a pooled McNemar row."""
    from scipy.stats import binomtest

    a0, b0 = [True] * 8 + [False] * 2, [True] * 5 + [False] * 5          # A alone 3, B alone 0
    a1, b1 = [True] * 6 + [False] * 4, [True] * 5 + [True] * 3 + [False] * 2  # A alone 0, B alone 2
    for name, k, success, seed in (("a0", 8, a0, 0), ("b0", 5, b0, 0), ("a1", 6, a1, 1000), ("b1", 8, b1, 1000)):
        method = "ours" if name[0] == "a" else "orca_f"
        _episodes_csv(put(tmp_path / name, method, "dense", k, n=10, seed=seed), success)
    assert main([str(tmp_path), "--paired", "ours,orca_f"]) == 0
    out = capsys.readouterr().out
    t = pd.read_csv(tmp_path / "results.csv")
    assert list(zip(t["method"], t["seed"], strict=True)) == [("ours", 0), ("ours", 1000), ("orca_f", 0),
                                                              ("orca_f", 1000)]
    assert "| seed " in out.split("## Paired")[0]  # the main table names the seed of each row
    pairs = pd.read_csv(tmp_path / "paired.csv")
    assert list(pairs["seed"].astype(str)) == ["0", "1000", "pooled"]
    pooled = pairs.iloc[2]
    assert (pooled["episodes"], pooled["a_success"], pooled["b_success"], pooled["only_a"], pooled["only_b"]) == (
        20, 14, 13, 3, 2)
    assert pooled["p_value"] == pytest.approx(binomtest(3, 5).pvalue)
    assert "| dense      | pooled |" in out
    # a seed only one of the two ran is named in a note; the paper comparison keeps its seed column and ticks
    _episodes_csv(put(tmp_path / "a2", "ours", "dense", 9, n=10, seed=2000), [True] * 9 + [False])
    rep = report(tmp_path, compare_to_paper=True, pair=("ours", "orca_f"))
    assert any("no partner for ours seed 2000" in n for n in rep.notes), rep.notes
    assert not any("differ in protocol" in n for n in rep.notes)  # one length, three seeds: one protocol
    md = (tmp_path / "results.md").read_text()
    assert "| dense      | ours (LSTM) | 2000   |" in md.split("## Beside the paper")[1]


def test_chart_keeps_the_paper_ticks_with_several_seeds(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    import matplotlib.axes

    ticks = []
    real = matplotlib.axes.Axes.plot
    monkeypatch.setattr(matplotlib.axes.Axes, "plot", lambda self, x, y, *a, **k: ticks.append(list(y)) or
                        real(self, x, y, *a, **k))
    put(tmp_path / "a", "ours", "dense", 90, seed=0)
    put(tmp_path / "b", "ours", "dense", 80, seed=1000)
    report(tmp_path, compare_to_paper=True)
    assert ticks == [[97.0, 97.0]]  # SPEC 10's dense 97 % beside each seed's bar


def test_a_sweep_over_the_world_gives_a_cell_per_setting(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """`run.py -m method=orca_f scenario=sparse env.num_agents=3,4,5`: three results.json with the same method,
    scenario and seed but other worlds are three cells (they were one, two only named in a note), each row named by
    its overrides; a second run of one setting is still a duplicate; the paper compares only the run without
    overrides (a results.json without "overrides", as older versions wrote); --paired pairs like worlds only."""
    import matplotlib.axes

    bars, ticks = [], []
    real_bar, real_plot = matplotlib.axes.Axes.bar, matplotlib.axes.Axes.plot
    monkeypatch.setattr(matplotlib.axes.Axes, "bar", lambda self, *a, **k: bars.append(k["label"]) or
                        real_bar(self, *a, **k))
    monkeypatch.setattr(matplotlib.axes.Axes, "plot", lambda self, x, y, *a, **k: ticks.append(list(y)) or
                        real_plot(self, x, y, *a, **k))
    flags = [True] * 6 + [False] * 4
    _episodes_csv(put(tmp_path / "old", "orca_f", "sparse", 9, n=10), [True] * 9 + [False])  # no "overrides"
    for i, n in enumerate((3, 4, 5)):  # (a sensing override makes a variant row: test_a_sweep_over_a_setting_...)
        _episodes_csv(put(tmp_path / "sweep" / f"{i}_orca_f_sparse", "orca_f", "sparse", 6, n=10,
                          overrides=["method=orca_f", "scenario=sparse", f"env.num_agents={n}"]), flags)
    older = put(tmp_path / "again", "orca_f", "sparse", 1, n=10, overrides=["env.num_agents=4"])
    os.utime(older, (1_000_000, 1_000_000))
    for n, seed in ((3, 0), (4, 0), (3, 1000)):
        _episodes_csv(put(tmp_path / f"ours_{n}_{seed}", "ours", "sparse", 10, n=10, seed=seed,
                          overrides=[f"env.num_agents={n}"]), [True] * 10)
    _episodes_csv(put(tmp_path / "orca_f_3_1000", "orca_f", "sparse", 6, n=10, seed=1000,
                      overrides=["env.num_agents=3"]), flags)
    assert main([str(tmp_path), "--compare-to-paper", "--paired", "ours,orca_f"]) == 0
    err = capsys.readouterr().err
    t = pd.read_csv(tmp_path / "results.csv").fillna({"episode_overrides": ""})
    assert list(zip(t["method"], t["episode_overrides"], t["seed"], strict=True)) == [
        ("ours", "env.num_agents=3", 0), ("ours", "env.num_agents=3", 1000), ("ours", "env.num_agents=4", 0),
        ("orca_f", "", 0), ("orca_f", "env.num_agents=3", 0), ("orca_f", "env.num_agents=3", 1000),
        ("orca_f", "env.num_agents=4", 0), ("orca_f", "env.num_agents=5", 0)]
    orca = t[t["method"] == "orca_f"].set_index(["episode_overrides", "seed"])
    assert orca.loc[("env.num_agents=4", 0), "source"] == "sweep/1_orca_f_sparse/results.json"
    assert orca.loc[("env.num_agents=5", 0), "success_rate"] == 0.6 and orca.loc[("", 0), "success_rate"] == 0.9
    assert ("duplicate cell (orca_f, sparse, seed 0, env.num_agents=4): kept the newest "
            "sweep/1_orca_f_sparse/results.json, ignored again/results.json") in err
    assert err.count("duplicate cell") == 1
    # the paper's 92 % beside the run without overrides only: in the CSV, results.md and the chart
    assert orca.loc[("", 0), "paper_success_rate"] == 0.92
    assert t[t["episode_overrides"] != ""]["paper_success_rate"].isna().all()
    md = (tmp_path / "results.md").read_text()
    main_md, paper_md = md.split("## Beside the paper")
    assert "| sparse     | ORCA-F (env.num_agents=5)      | 0      |" in main_md
    assert "| sparse     | ORCA-F                         | 0      |" in main_md
    assert "num_agents" not in paper_md.split("## Notes")[0]
    assert ticks == [[92.0]]
    assert bars[:2] == ["ours (LSTM) (env.num_agents=3, seed 0)", "ours (LSTM) (env.num_agents=3, seed 1000)"]
    assert "ORCA-F (seed 0)" in bars and "ORCA-F (env.num_agents=5, seed 0)" in bars and len(bars) == 8
    # paired: like worlds with like, pooled per world; the orca_f cells without an ours partner are named
    pairs = pd.read_csv(tmp_path / "paired.csv").fillna({"episode_overrides": ""})
    assert list(zip(pairs["episode_overrides"], pairs["seed"].astype(str), pairs["only_a"], strict=True)) == [
        ("env.num_agents=3", "0", 4), ("env.num_agents=3", "1000", 4), ("env.num_agents=3", "pooled", 8),
        ("env.num_agents=4", "0", 4)]
    assert "no partner for orca_f seed 0, orca_f seed 0 (env.num_agents=5), skipped" in err
    assert "| sparse (env.num_agents=3) | pooled |" in md.split("## Paired")[1]


@pytest.mark.parametrize(("arg", "expected"), [
    ("ours", "name two different methods"),
    ("ours,ours", "name two different methods"),
    ("ours,apf_f", "no cell of method 'apf_f'"),
    ("ours,orca_f", "no episodes.csv beside"),
    ("ours,orca_f ", "not an episodes.csv"),
    (" ours,orca_f", "not True/False"),
])
def test_paired_bad_input_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str], arg: str, expected: str):
    put(tmp_path / "0_ours_dense", "ours", "dense", 16, n=20)
    put(tmp_path / "1_orca_f_dense", "orca_f", "dense", 10, n=20)
    if expected.startswith("not an"):  # a file that is not the evaluation's episode table (ragged, too)
        (tmp_path / "0_ours_dense" / "episodes.csv").write_text("id,result\n0,1\n1,2,3\n")
    if expected == "not True/False":
        (tmp_path / "0_ours_dense" / "episodes.csv").write_text("episode,success\n0,1\n1,0\n")
    assert main([str(tmp_path), "--paired", arg]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and expected in err[0], err


def test_paired_refuses_an_episodes_csv_that_contradicts_its_results_json(tmp_path: Path,
                                                                         capsys: pytest.CaptureFixture[str]):
    """The table beside the paired test shows results.json's rate: an episodes.csv of another run (15 successes
    beside a results.json of 16) would test other episodes than the table shows."""
    for name, method, k in (("0_ours_dense", "ours", 16), ("1_orca_f_dense", "orca_f", 10)):
        put(tmp_path / name, method, "dense", k, n=20)
        pd.DataFrame({"episode": range(20), "success": [i < k for i in range(20)]}).to_csv(
            tmp_path / name / "episodes.csv", index=False)
    assert main([str(tmp_path), "--paired", "ours,orca_f"]) == 0
    pd.DataFrame({"episode": range(20), "success": [i < 15 for i in range(20)]}).to_csv(
        tmp_path / "0_ours_dense" / "episodes.csv", index=False)
    capsys.readouterr()
    assert main([str(tmp_path), "--paired", "ours,orca_f"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {tmp_path / '0_ours_dense' / 'episodes.csv'}: 15 successes, but "
                   f"{tmp_path / '0_ours_dense' / 'results.json'} says 16 of 20 (files of two runs?)"]


def test_duplicates_follow_finished_at_where_results_json_has_it(tmp_path: Path):
    """cp and git do not keep modification times: a run's own finished_at orders two runs of one cell."""
    put(tmp_path / "a", "ours", "dense", 50, finished_at="2026-12-01T10:00:00.000000+00:00")
    late = put(tmp_path / "b", "ours", "dense", 90, finished_at="2026-12-02T10:00:00.000000+00:00")
    os.utime(late, (1_000_000, 1_000_000))  # b's file looks older (a copy), but its run finished later
    assert report(tmp_path).table.iloc[0]["success_rate"] == 0.9


@pytest.mark.filterwarnings("ignore:'formation.report' found in sys.modules:RuntimeWarning")
def test_module_entry_point_exit_code(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                     monkeypatch: pytest.MonkeyPatch):
    # `python -m formation.report FOLDER`, run in this process (a new interpreter costs a torch import).
    bad = _bad(tmp_path / "0_ours_dense", '{"method": "ours", "scen')
    monkeypatch.setattr(sys, "argv", ["formation.report", str(tmp_path)])
    with pytest.raises(SystemExit) as exit_info:
        runpy.run_module("formation.report", run_name="__main__", alter_sys=True)
    assert exit_info.value.code == 2
    out = capsys.readouterr()
    assert out.out == "" and out.err.startswith(f"error: {bad}: not valid JSON (") and out.err.count("\n") == 1


COMMON = ["eval.episodes=5", "eval.record=1", "eval.num_envs=5"]


@pytest.fixture(scope="module")
def multiruns(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Two real multiruns, started together: submitit's local executor (the cluster code path without a
    cluster) and the basic launcher driven by the Table II sweep file (joblib: docs/evaluation.md)."""
    base = tmp_path_factory.mktemp("multirun")
    common = COMMON
    runs = {
        "submitit": ["run.py", "-m", "method=straight", "scenario=sparse,empty", *common,
                     "hydra/launcher=submitit_local", f"hydra.sweep.dir={base / 'submitit'}"],
        # The sweep file's methods are overridden by the command line: straight on sparse, medium, dense.
        "table2": ["run.py", "-m", "+sweep=table2", "method=straight", *common, "eval.figure=false",
                   f"hydra.sweep.dir={base / 'table2'}"],
        # one plain run under its own label: a variant of a method, named apart for report --paired
        "labelled": ["run.py", "method=straight", "scenario=sparse", *common, "eval.figure=false",
                     "eval.label=straight_again", f"hydra.run.dir={base / 'labelled'}"],
    }
    env = os.environ | {"PYTHONWARNINGS": "ignore"}
    procs = {k: subprocess.Popen([sys.executable, *a], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                 stderr=subprocess.STDOUT, text=True) for k, a in runs.items()}
    for k, p in procs.items():
        out, _ = p.communicate(timeout=240)
        assert p.returncode == 0, f"{k}: {out[-3000:]}"
    return {k: base / k for k in runs}


def test_submitit_local_multirun_then_report(multiruns: dict[str, Path], capsys: pytest.CaptureFixture[str]):
    folder = multiruns["submitit"]
    found = sorted(p.parent.name for p in folder.rglob("results.json"))
    assert found == ["0_straight_sparse", "1_straight_empty"]
    assert (folder / ".submitit").is_dir()  # the jobs really went through submitit
    assert main([str(folder)]) == 0
    out = capsys.readouterr().out
    t = pd.read_csv(folder / "results.csv")
    assert list(t["scenario"]) == ["empty", "sparse"] and set(t["method"]) == {"straight"}
    empty = t.iloc[0]
    assert empty["success_rate"] == 1.0 and empty["mean_time_s"] == pytest.approx(12.4, abs=1e-4)
    assert t.iloc[1]["success_rate"] == 0.0 and t.iloc[1]["collision_rate"] == 1.0  # SPEC 12
    assert (folder / "1_straight_empty" / "trajectory.png").is_file()
    assert "| empty " in out and (folder / "success_rates.png").is_file()


def test_sweep_file_multirun_then_report(multiruns: dict[str, Path]):
    folder = multiruns["table2"]
    assert sorted(p.parent.name for p in folder.rglob("results.json")) == [
        "0_straight_sparse", "1_straight_medium", "2_straight_dense"]
    assert "+sweep=table2" in (folder / "0_straight_sparse" / ".hydra" / "overrides.yaml").read_text()
    rep = report(folder, compare_to_paper=True)
    assert list(rep.table["scenario"]) == ["sparse", "medium", "dense"]
    assert (rep.table["success_rate"] == 0).all() and not rep.notes
    # The same episodes whatever the launcher: straight on sparse from both multiruns agrees exactly.
    a = json.loads((folder / "0_straight_sparse" / "results.json").read_text())
    b = json.loads((multiruns["submitit"] / "0_straight_sparse" / "results.json").read_text())
    a.pop("wall_time_s"), b.pop("wall_time_s"), a.pop("finished_at"), b.pop("finished_at")
    # each run's own overrides (Hydra's task overrides of the job: the sweep's values, launcher settings not)
    assert a.pop("overrides") == ["method=straight", "scenario=sparse", "+sweep=table2", *COMMON,
                                  "eval.figure=False"]
    assert b.pop("overrides") == ["method=straight", "scenario=sparse", *COMMON]
    assert a == b and a["base_method"] == "straight"
    assert (folder / "0_straight_sparse" / "episodes.csv").read_bytes() == (
        multiruns["submitit"] / "0_straight_sparse" / "episodes.csv").read_bytes()


def test_labelled_run_pairs_with_its_method(multiruns: dict[str, Path], tmp_path: Path) -> None:
    rec = json.loads((multiruns["labelled"] / "results.json").read_text())
    assert rec["method"] == "straight_again" and rec["base_method"] == "straight"
    assert "eval.label=straight_again" in rec["overrides"]
    both = tmp_path / "both"
    shutil.copytree(multiruns["table2"] / "0_straight_sparse", both / "a")
    shutil.copytree(multiruns["labelled"], both / "b")
    rep = report(both, pair=("straight", "straight_again"))
    assert set(rep.table["method"]) == {"straight", "straight_again"} and not rep.notes
    row = rep.paired.iloc[0]
    assert (row["episodes"], row["only_a"], row["only_b"], row["p_value"]) == (5, 0, 0, 1.0)


@pytest.mark.parametrize("label", ["a,b", "x/y", "  ", "orca_f", "ORCA-F"])
def test_bad_eval_label_is_one_line(label: str) -> None:
    proc = subprocess.run([sys.executable, "run.py", "method=straight", "scenario=empty", "eval.episodes=1",
                           f"eval.label='{label}'", "hydra.run.dir=/tmp/formation_bad_label"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "eval.label=" in proc.stdout + proc.stderr and "Traceback" not in proc.stdout + proc.stderr


def test_trajectory_polygon_goes_around_the_formation(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """env.formation.shape=offsets with [[1.5, 0], [-1.5, 0], [0, 1.5], [0, -1.5]]: the keyframe polygon joins the
    agents by angle about the centroid (3, 0, 2, 1), as the viewer does, not in index order (a crossed bow tie)."""
    from types import SimpleNamespace

    import numpy as np

    import formation.figures as figures

    drawn = []

    class Recorded(figures.Polygon):
        def __init__(self, xy, *a, **k) -> None:
            drawn.append(np.asarray(xy))
            super().__init__(xy, *a, **k)

    monkeypatch.setattr(figures, "Polygon", Recorded)
    offsets = np.array([[1.5, 0.0], [-1.5, 0.0], [0.0, 1.5], [0.0, -1.5]], dtype=np.float32)
    ap = np.stack([offsets + [t - 2.0, 0.5 * t] for t in range(5)]).astype(np.float32)
    rec = {"agent_pos": ap, "obstacle_pos": np.zeros((5, 0, 2)), "obstacle_static": np.zeros(0, bool),
           "goals": offsets + [6.0, 2.0], "offsets": offsets}
    cfg = SimpleNamespace(bound=8.0, field_half=9.0, obstacle_radius=0.3, agent_radius=0.2, dt=0.1)
    figures.trajectory_figure(rec, cfg, tmp_path / "trajectory.png", keyframes=3)
    assert len(drawn) == 3 and (tmp_path / "trajectory.png").is_file()
    for xy in drawn:
        c = xy - xy.mean(axis=0)
        assert (np.diff(np.unwrap(np.arctan2(c[:, 1], c[:, 0]))) > 0).all()  # once around, no crossing
    np.testing.assert_array_equal(drawn[0], ap[0, [3, 0, 2, 1]])
    np.testing.assert_array_equal(formation_order(offsets), [3, 0, 2, 1])
    # without offsets (an older record) the goal slots give the same order
    drawn.clear()
    figures.trajectory_figure({k: v for k, v in rec.items() if k != "offsets"}, cfg, tmp_path / "t2.png", keyframes=1)
    np.testing.assert_array_equal(drawn[0], ap[0, [3, 0, 2, 1]])


def test_overrides_sort_by_their_numbers_and_are_noted_once_per_world(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """env.num_agents=10 comes after =3 (as text it came first), in the table and the chart, and one note per
    world names all its cells."""
    import matplotlib.axes

    from formation.report import bar_chart

    bars: list[str] = []
    real_bar = matplotlib.axes.Axes.bar
    monkeypatch.setattr(matplotlib.axes.Axes, "bar", lambda self, *a, **k: bars.append(k["label"]) or
                        real_bar(self, *a, **k))
    for n in (10, 3):
        for method in ("orca_f", "apf_f"):
            put(tmp_path / f"{method}_{n}", method, "sparse", 5, n=10, overrides=[f"env.num_agents={n}"])
    table, notes = collect(tmp_path)
    assert list(table[table["method"] == "orca_f"]["episode_overrides"]) == ["env.num_agents=3", "env.num_agents=10"]
    worlds = [n for n in notes if "ran with" in n]
    assert len(worlds) == 2 and "ran with env.num_agents=3: not their scenarios' own episodes" in worlds[0]
    assert "orca_f (sparse, seed 0)" in worlds[0] and "apf_f (sparse, seed 0)" in worlds[0]
    assert "ran with env.num_agents=10" in worlds[1]
    bar_chart(table, tmp_path / "chart.png")
    assert [b for b in bars if b.startswith("ORCA-F")] == ["ORCA-F (env.num_agents=3)", "ORCA-F (env.num_agents=10)"]


# -- numbers that contradict each other are refused (session 32's audit) --
def _put(folder: Path, **change: Any) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    rec = {"method": "orca_f", "scenario": "dense", "episodes": 10, "seed": 0, "success_rate": 0.5,
           "success_ci95": list(wilson_interval(5, 10)), "collision_rate": 0.3, "timeout_rate": 0.2,
           "out_of_bounds_rate": 0.0, "mean_time_s": 30.0, "formation_error": 0.2,
           "failure_causes": {"collision_agent": 0, "collision_dynamic": 3, "collision_static": 0,
                              "out_of_bounds": 0, "timeout": 2}} | change
    (folder / "results.json").write_text(json.dumps(rec))
    return folder / "results.json"


@pytest.mark.parametrize(("change", "expected"), [
    ({"success_rate": 0.6, "success_ci95": list(wilson_interval(6, 10))}, "do not add up"),  # 6 + 5 of 10
    ({"episodes": 100}, "do not add up"),  # 5 % of failures and 50 % of successes
    ({"failure_causes": {"collision_agent": 0, "collision_dynamic": 3, "collision_static": 0, "out_of_bounds": 0,
                         "timeouts": 2}}, "unknown: timeouts"),  # the timeouts would read 0 %
    ({"success_ci95": [0.0, 0.1]}, "an interval around success_rate=0.5"),  # the chart crashed with a traceback
])
def test_contradicting_numbers_are_one_line_naming_the_file(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                             change: dict, expected: str) -> None:
    _put(tmp_path / "good")
    bad = _put(tmp_path / "bad", **change)
    assert main([str(tmp_path)]) == 2
    out = capsys.readouterr()
    lines = out.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {bad}") and expected in lines[0], out.err
    assert not (tmp_path / "results.md").exists() and not (tmp_path / "results.csv").exists()


def test_a_consistent_results_json_still_reads(tmp_path: Path) -> None:
    _put(tmp_path / "good")
    assert main([str(tmp_path)]) == 0


def test_the_failure_outcomes_are_the_envs() -> None:
    from formation.env.world import CAUSES
    from formation.report import FAILURES

    assert FAILURES == CAUSES[1:]


def test_a_sweep_over_a_setting_that_keeps_the_episodes_gives_a_row_per_value(tmp_path: Path) -> None:
    """run.py -m method=orca_f env.sensing_radius=2,6 (or eval.checkpoint=a.pt,b.pt, method.formation_gain=...)
    wrote one row, the newest, and a note; with --compare-to-paper another checkpoint of ours sat beside the
    paper's ours. Each value is a row named by it, never beside the paper; --paired skips a method with two."""
    for i, r in enumerate((2, 6)):
        _episodes_csv(put(tmp_path / f"{i}_orca_f_sparse", "orca_f", "sparse", 6 + 3 * i, n=10,
                          overrides=["method=orca_f", "scenario=sparse", f"env.sensing_radius={r}"]),
                      [True] * (6 + 3 * i) + [False] * (4 - 3 * i))
    _episodes_csv(put(tmp_path / "2_ours_sparse", "ours", "sparse", 2, n=10,
                      overrides=["method=ours", "eval.checkpoint=mine.pt"]), [True] * 2 + [False] * 8)
    assert main([str(tmp_path), "--compare-to-paper"]) == 0
    t = pd.read_csv(tmp_path / "results.csv").fillna({"variant_overrides": ""})
    assert list(zip(t["method"], t["variant_overrides"], t["success_rate"], strict=True)) == [
        ("ours", "eval.checkpoint=mine.pt", 0.2), ("orca_f", "env.sensing_radius=2", 0.6),
        ("orca_f", "env.sensing_radius=6", 0.9)]
    assert t["paper_success_rate"].isna().all()
    md = (tmp_path / "results.md").read_text()
    assert "ORCA-F (env.sensing_radius=2)" in md and "duplicate cell" not in md
    assert "None of these cells is in the paper's tables." in md
    assert main([str(tmp_path), "--paired", "ours,orca_f"]) == 2  # which orca_f to pair is ambiguous
    # eval.label names a variant itself: its row carries the label alone
    put(tmp_path / "3_mine_sparse", "mine", "sparse", 5, n=10,
        overrides=["method=ours", "eval.checkpoint=mine.pt", "eval.label=mine"])
    t = report(tmp_path).table.fillna({"variant_overrides": ""})
    assert t.loc[t["method"] == "mine", "variant_overrides"].tolist() == [""]

