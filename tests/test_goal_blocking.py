"""benchmarks/goal_blocking.py: its closed-form obstacle paths are the simulator's, coverage counts follow
from a hand-placed obstacle, and ``--results`` rebuilds the world the evaluation ran in (overrides included)."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
import torch
from _benchmarks import load_benchmark
from omegaconf import OmegaConf

from formation import load_env_config, make_env
from formation.env.spawn import Episode

ROOT = Path(__file__).resolve().parents[1]
goal_blocking = load_benchmark("goal_blocking")


def test_closed_form_paths_are_the_simulators():
    cfg = load_env_config("dense", terminate_on_collision=False)
    ep, paths = goal_blocking.obstacle_paths(cfg, seed=5, episodes=4)
    env = make_env("dense", num_envs=4, seed=5, terminate_on_collision=False)
    env.reset(seed=5)
    still = torch.zeros(4, cfg.num_agents, dtype=torch.long)  # action 0: speed 0, nobody arrives or leaves
    active = ep.obs_active
    for t in range(1, cfg.max_steps):  # the last step resets the worlds (timeout), so up to max_steps - 1
        env.step(still)
        sim = env.obs_pos.double()
        assert torch.allclose(sim[active], paths[:, t][active], atol=1e-3), t


def test_coverage_of_a_hand_placed_obstacle(monkeypatch: pytest.MonkeyPatch):
    cfg = load_env_config("sparse")
    real = goal_blocking.obstacle_paths(cfg, 0, 1)[0]
    # One static obstacle 0.9 m from slot 0 (possibly, not certainly covered); an inactive one right on slot 1
    # (inactive slots must not count); everything else switched off and parked far from the slots.
    active = torch.zeros_like(real.obs_active)
    active[0, 0] = True
    obs_pos = torch.full_like(real.obs_pos, 100.0)
    obs_pos[0, 0] = real.goal_pos[0, 0] + torch.tensor([0.9, 0.0], dtype=obs_pos.dtype)
    obs_pos[0, 1] = real.goal_pos[0, 1]
    ep = Episode(real.start_centroid, real.heading, real.offsets, real.start_pos, real.goal_pos, obs_pos,
                 torch.zeros_like(real.obs_vel), active)
    monkeypatch.setattr(goal_blocking, "spawn", lambda *a, **k: ep)
    by_radius, dt = goal_blocking.covered_slots(cfg, 0, 1)
    assert dt == cfg.dt and by_radius["possibly"].shape == (1, cfg.max_steps + 1)
    assert bool(by_radius["possibly"].all()) and not bool(by_radius["certainly"].any())


def test_results_rebuild_the_runs_own_world(tmp_path: Path, capsys: pytest.CaptureFixture,
                                            monkeypatch: pytest.MonkeyPatch):
    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    cfg = OmegaConf.create({"env": OmegaConf.load(ROOT / "conf/env/default.yaml"),
                            "scenario": OmegaConf.load(ROOT / "conf/scenario/dense.yaml"),
                            "reward": OmegaConf.load(ROOT / "conf/reward/paper.yaml"),
                            "robot": OmegaConf.load(ROOT / "conf/robot/mecanum.yaml")})
    cfg.scenario.num_dynamic = 3  # an override on the evaluation's command line
    OmegaConf.save(cfg, run / ".hydra" / "config.yaml")
    assert goal_blocking.run_env_config(run, "dense").num_dynamic == 3
    assert goal_blocking.run_env_config(tmp_path, "dense").num_dynamic == load_env_config("dense").num_dynamic
    assert "missing" in capsys.readouterr().out

    (run / "results.json").write_text(json.dumps({"method": "x", "scenario": "dense", "seed": 0}))
    pd.DataFrame({"episode": [0, 1, 2], "cause": ["timeout", "success", "timeout"]}).to_csv(run / "episodes.csv")
    seen = []
    real = goal_blocking.covered_slots
    monkeypatch.setattr(goal_blocking, "covered_slots", lambda cfg, *a: seen.append(cfg.num_dynamic) or real(cfg, *a))
    monkeypatch.setattr("sys.argv", ["goal_blocking.py", "--results", str(run)])
    goal_blocking.main()
    out = capsys.readouterr().out
    assert seen == [3]  # the run's world, not dense's defaults
    assert "2 timeouts of 3" in out and out.count("covered at the limit") == 2

    # A config the current code cannot build: one line, no traceback.
    OmegaConf.save(OmegaConf.create({"env": {}, "scenario": {}}), run / ".hydra" / "config.yaml")
    with pytest.raises(SystemExit, match="cannot rebuild its world"):
        goal_blocking.run_env_config(run, "dense")


@pytest.mark.parametrize(("argv", "message"), [
    (["--scenarios", "foo", "--episodes", "2"], "error: unknown scenario 'foo'"),
    (["--episodes", "-3"], "--episodes -3: must be >= 1"),
    (["--seeds", "a,b"], "--seeds a,b: comma-separated whole numbers"),
    (["--results", "nowhere"], "error: --results nowhere: no results.json there"),
    (["--earliest", "100"], "must lie inside the 60 s episode"),  # an empty window read as covered throughout
    (["--tail", "100"], "must lie inside the 60 s episode"),
])
def test_bad_arguments_are_one_line(argv: list[str], message: str, monkeypatch: pytest.MonkeyPatch,
                                    capsys: pytest.CaptureFixture) -> None:
    monkeypatch.setattr("sys.argv", ["goal_blocking.py", *argv])
    with pytest.raises(SystemExit) as stop:
        goal_blocking.main()
    said = str(stop.value.code) if isinstance(stop.value.code, str) else capsys.readouterr().err
    assert message in said and "Traceback" not in said
