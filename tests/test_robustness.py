"""Robustness suite: the nominal cell is the plain evaluation; the grid's outputs and their combination."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from formation.env import ConfigError, build_env_config
from formation.env.config import CONF_DIR
from formation.evaluate import evaluate
from formation.methods import make_method
from formation.robustness import Cell, cell_env_config, combine, grid_cells, robustness, suite_config

torch.set_num_threads(1)


def _cfg(*overrides: str) -> DictConfig:
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides=["mode=robustness", *overrides])


def _baseline_available(name: str) -> bool:
    try:
        from formation.baselines import make_baseline  # noqa: F401

        cfg = _cfg(f"method={name}", "scenario=sparse")
        make_method(cfg, build_env_config(cfg.env, cfg.scenario, cfg.reward, cfg.robot))
    except Exception:  # noqa: BLE001 - a baseline still being written counts as unavailable
        return False
    return True


@pytest.mark.parametrize("method", ["straight", "orca_f"])
def test_nominal_cell_reproduces_plain_evaluation(method: str, tmp_path) -> None:  # type: ignore[no-untyped-def]
    if method != "straight" and not _baseline_available(method):
        pytest.skip(f"{method} not available")
    episodes = 6 if method == "straight" else 3
    cfg = _cfg(f"method={method}", "scenario=sparse", f"robustness.episodes={episodes}", "eval.num_envs=4",
               "robustness.scenarios=[sparse]", "robustness.obs_noise=[0.0]", "robustness.action_delay=[0]",
               "robustness.dynamics=[ideal]", "robustness.figure=false")
    table = robustness(cfg, tmp_path)
    assert len(table) == 1 and table.loc[0, "episodes"] == episodes
    # the plain evaluation, exactly as run.py mode=eval builds it
    env_cfg = build_env_config(cfg.env, cfg.scenario, cfg.reward, cfg.robot)
    plain = evaluate(make_method(cfg, env_cfg), env_cfg, episodes=episodes, seed=int(cfg.eval.seed),
                     num_envs=int(cfg.eval.num_envs), progress=False).episodes
    suite = pd.read_csv(tmp_path / "robustness_episodes.csv").set_index("episode")
    suite = suite[plain.columns]
    plain = pd.read_csv(pd.io.common.StringIO(plain.to_csv())).set_index("episode")  # same csv round trip
    pd.testing.assert_frame_equal(suite, plain)
    assert cell_env_config(cfg, Cell("sparse", "ideal", 0.0, 0)) == env_cfg


def test_grid_and_outputs(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    import formation.robustness as rob

    given = ["method=straight", "scenario=sparse", "robustness.episodes=2", "eval.num_envs=2",
             "robustness.obs_noise=[0.0,0.1]", "robustness.action_delay=[0,2]"]
    cfg = _cfg(*given)
    monkeypatch.setattr(rob, "command_line_overrides", lambda: given)  # as run.py's command line
    rc = suite_config(cfg)
    assert rc["scenarios"] == ["sparse", "arena"] and rc["dynamics"] == ["ideal", "mecanum"]
    assert len(grid_cells(rc)) == 16
    assert len(grid_cells({**rc, "grid": "axes"})) == 8  # nominal + one factor at a time, per scenario
    c = cell_env_config(cfg, Cell("arena", "mecanum", 0.1, 2))
    assert (c.scenario, c.dynamics, c.obs_noise_pos, c.obs_noise_vel, c.action_delay) == ("arena", "mecanum", 0.1,
                                                                                          0.1, 2)
    assert c.bound == 2.85 and c.robot is not None
    table = robustness(cfg, tmp_path / "straight")
    assert len(table) == 16
    for name in ("robustness.csv", "robustness_episodes.csv", "robustness.md", "robustness.png"):
        assert (tmp_path / "straight" / name).stat().st_size > 0
    # every row says which run it came from (combine keys a cell by method alone)
    assert set(pd.read_csv(tmp_path / "straight" / "robustness.csv")["overrides"]) == {" ".join(given)}
    eps = pd.read_csv(tmp_path / "straight" / "robustness_episodes.csv")
    assert len(eps) == 32
    # the factors reach the world: each changes what happens in an episode
    key = ["scenario", "episode"]
    nominal = eps[(eps.dynamics == "ideal") & (eps.obs_noise_pos == 0) & (eps.action_delay == 0)].set_index(key)
    metrics = ["path_length_m", "formation_error", "min_separation_m"]
    for sel in (eps.dynamics == "mecanum", eps.obs_noise_pos > 0, eps.action_delay > 0):
        other = eps[sel].groupby(key)[metrics].first()
        assert float((other - nominal[metrics]).abs().max().max()) > 1e-6
    # combination of several methods' folders
    fake = pd.read_csv(tmp_path / "straight" / "robustness.csv").assign(method="ours")
    (tmp_path / "ours").mkdir()
    fake.to_csv(tmp_path / "ours" / "robustness.csv", index=False)
    combined = combine([tmp_path], tmp_path / "all")
    assert list(dict.fromkeys(combined["method"])) == ["ours", "straight"] and len(combined) == 32
    md = (tmp_path / "all" / "robustness_combined.md").read_text()
    assert "ours n=0.1" in md and "Sim-to-real summary" in md
    assert (tmp_path / "all" / "robustness_combined.png").stat().st_size > 0


@pytest.mark.parametrize(("override", "message"), [
    ("robustness.episodes=null", "robustness.episodes=None: not a number"),
    ("robustness.episodes=abc", "robustness.episodes='abc': not a number"),
    ("robustness.episodes=2.7", "robustness.episodes=2.7: not a whole number"),
    ("robustness.obs_noise=[0.0,abc]", "robustness.obs_noise[1]='abc': not a number"),
    ("robustness.obs_noise=[null]", "robustness.obs_noise[0]=None: not a number"),
    ("robustness.action_delay=[0,-1]", "robustness.action_delay[1]=-1: must be >= 0"),
    ("robustness.scenarios=[dense,arnea]", "unknown scenario 'arnea'"),
])
def test_a_bad_suite_setting_fails_before_any_cell_runs(override: str, message: str) -> None:
    from formation.env import ConfigError

    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        suite_config(_cfg("method=straight", "scenario=dense", override))


def test_a_label_names_the_variant_and_combining_says_what_it_replaced(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    """eval.label names a robustness run's rows, as in mode=eval; a rerun of a method's cells replaces the older
    file's with a note, so a variant kept under its own label is not lost silently."""
    small = ("scenario=dense", "robustness.episodes=2", "eval.num_envs=2", "robustness.obs_noise=[0.0]",
             "robustness.action_delay=[0]", "robustness.dynamics=[ideal]", "robustness.scenarios=[dense]",
             "robustness.figure=false")
    table = robustness(_cfg("method=straight", "eval.label=straight_v2", *small), tmp_path / "v2")
    assert set(table["method"]) == {"straight_v2"}
    robustness(_cfg("method=straight", *small), tmp_path / "a")
    robustness(_cfg("method=straight", "robustness.episodes=3", *small[:1], *small[2:]), tmp_path / "b")
    capsys.readouterr()
    combined = combine([tmp_path], tmp_path / "all", figure=False)
    assert sorted(combined["method"]) == ["straight", "straight_v2"]
    assert int(combined.loc[combined["method"] == "straight", "episodes"].iloc[0]) == 3  # the newest file
    assert "1 straight cell(s) of" in capsys.readouterr().out



def test_combining_reads_the_failure_rates_from_the_outcome_counts(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A robustness.csv written before session 28 counted an episode that collided and left the field in one step
    in both rates; combining takes them from the cell's outcome counts, which add up."""
    from formation.robustness import COMBINED_COLUMNS

    row = {c: 0.0 for c in COMBINED_COLUMNS} | {"method": "orca_f", "scenario": "dense", "dynamics": "ideal",
                                               "episodes": 100, "success_rate": 0.56, "collision_rate": 0.34,
                                               "timeout_rate": 0.06, "out_of_bounds_rate": 0.05,
                                               "n_collision_agent": 0, "n_collision_dynamic": 30,
                                               "n_collision_static": 4, "n_out_of_bounds": 4, "n_timeout": 6}
    (tmp_path / "old").mkdir()
    pd.DataFrame([row]).to_csv(tmp_path / "old" / "robustness.csv", index=False)
    cell = combine([tmp_path / "old"], tmp_path / "all", figure=False).iloc[0]
    assert (cell["collision_rate"], cell["timeout_rate"], cell["out_of_bounds_rate"]) == pytest.approx((0.34, 0.06,
                                                                                                          0.04))


def test_robustness_refuses_a_sim_to_real_setting_its_grid_replaces(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """mode=robustness env.action_delay=2 ran every cell at the grid's delays: the override was dropped unsaid."""
    import formation.robustness as rob

    cfg = _cfg("method=straight", "robustness.episodes=1", "env.action_delay=2")
    monkeypatch.setattr(rob, "command_line_keys", lambda: {"env.action_delay"})  # as run.py's command line
    with pytest.raises(ConfigError, match=r"^env\.action_delay=2: every robustness cell sets its own value.*"
                                          r"robustness\.action_delay=\[\.\.\.\] instead"):
        robustness(cfg, tmp_path)
    assert not (tmp_path / "robustness.csv").exists()

