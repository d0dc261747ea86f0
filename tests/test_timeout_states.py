"""benchmarks/timeout_states.py: the episodes it sorts are the evaluator's, and its three kinds."""

from __future__ import annotations

from pathlib import Path

import pytest
from _benchmarks import load_benchmark

ROOT = Path(__file__).resolve().parents[1]
timeout_states = load_benchmark("timeout_states")


def test_the_kinds_of_timeout() -> None:
    assert timeout_states.kind_of([0.26, 0.16, 1.87]) == "held"  # two on their slots, the third 1.9 m away
    assert timeout_states.kind_of([0.0, 0.37, 0.01]) == "near"
    assert timeout_states.kind_of([0.95, 0.65, 0.01]) == "several"
    assert timeout_states.kind_of([0.01, 0.31, 2.0]) == "several"  # a second agent 0.31 m off: not "held"


def test_timeout_states_counts_the_evaluators_episodes() -> None:
    """Same outcomes as formation.evaluate on the same episodes, one row per timeout; seed 0 is refused."""
    from hydra import compose, initialize_config_dir

    from formation import build_env_config
    from formation.evaluate import evaluate
    from formation.methods import env_for_method, make_method

    overrides = ["method=ours_shield"]
    outcomes, rows = timeout_states.timeout_states(overrides, seed=1000, episodes=12)
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=["scenario=dense", *overrides])
    env_cfg = build_env_config(cfg.env, cfg.scenario, cfg.reward, cfg.robot)
    policy = make_method(cfg, env_cfg)
    df = evaluate(policy, env_for_method(policy, env_cfg), episodes=12, seed=1000, num_envs=12, progress=False).episodes
    assert outcomes == df["cause"].value_counts().to_dict()
    assert [r["episode"] for r in rows] == df.index[df["cause"] == "timeout"].tolist()
    assert all(r["kind"] in ("held", "near", "several") and len(r["slot_distance_m"]) == 3 for r in rows)
    with pytest.raises(ValueError, match="seed 0 is the evaluation seed"):
        timeout_states.timeout_states(overrides, seed=0, episodes=2)
