"""benchmarks/shield_cornered.py: the episodes it counts are the evaluator's."""

from __future__ import annotations

from pathlib import Path

from _benchmarks import load_benchmark

ROOT = Path(__file__).resolve().parents[1]


def test_shield_cornered_counts_the_evaluators_episodes() -> None:
    """benchmarks/shield_cornered.py plays the same episodes as formation.evaluate (same successes and
    collisions), and a collision can only count as cornered if it is one."""
    from hydra import compose, initialize_config_dir

    from formation import build_env_config
    from formation.evaluate import evaluate
    from formation.methods import make_method

    cornered = load_benchmark("shield_cornered")
    overrides = ["method=ours_shield"]
    r = cornered.cornered_before_collisions(overrides, seed=1000, episodes=12)
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=["scenario=dense", *overrides])
    env_cfg = build_env_config(cfg.env, cfg.scenario, cfg.reward, cfg.robot)
    policy = make_method(cfg, env_cfg)
    from formation.methods import env_for_method

    df = evaluate(policy, env_for_method(policy, env_cfg), episodes=12, seed=1000, num_envs=12, progress=False).episodes
    assert (r["success"], r["collisions"]) == (int(df.success.sum()), int(df.collision.sum()))
    assert 0 <= r["cornered_before"] <= r["collisions"] and r["method"] == "ours_shield"
