"""benchmarks/bind_rate.py: the episodes it plays are the evaluator's, and its counts are consistent."""

from __future__ import annotations

from pathlib import Path

import pytest
from _benchmarks import load_benchmark

ROOT = Path(__file__).resolve().parents[1]


def _module():
    return load_benchmark("bind_rate")


def test_bind_rate_plays_the_evaluators_episodes_and_counts_consistently() -> None:
    from hydra import compose, initialize_config_dir

    from formation import build_env_config
    from formation.evaluate import evaluate
    from formation.methods import env_for_method, make_method

    bind = _module()
    r = bind.bind_rate(["method=ours_shield"], seed=1000, episodes=12)
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=["scenario=dense", "method=ours_shield"])
    env_cfg = build_env_config(cfg.env, cfg.scenario, cfg.reward, cfg.robot)
    policy = make_method(cfg, env_cfg)
    df = evaluate(policy, env_for_method(policy, env_cfg), episodes=12, seed=1000, num_envs=12, progress=False).episodes
    assert r["success"] == int(df.success.sum()) and r["method"] == "ours_shield"
    assert 0 < r["overruled"] <= r["touched"] <= r["decisions"]
    assert 0 <= r["overruled_by_edge"] <= r["overruled"]
    # with the edge mask alone, every overruled choice is the edge mask's
    edge = bind.bind_rate(["method=ours_edge"], seed=1000, episodes=12)
    assert edge["overruled_by_edge"] == edge["overruled"]


def test_bind_rate_refuses_an_unmasked_method_and_the_evaluation_seed() -> None:
    bind = _module()
    with pytest.raises(SystemExit, match="method ours has no action masks"):
        bind.bind_rate(["method=ours"], seed=1000, episodes=2)
    with pytest.raises(SystemExit, match="--seed 0 is the evaluation seed"):
        bind.bind_rate(["method=ours_shield"], seed=0, episodes=2)
