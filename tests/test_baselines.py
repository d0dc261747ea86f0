"""ORCA-F and APF-F on constructed cases in the real environment."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from formation import make_env
from formation.baselines import make_baseline
from formation.baselines.apf_f import ApfFPolicy, repulsion
from formation.env import CAUSES, FormationEnv
from formation.env.geometry import formation_error
from formation.env.spawn import FAR
from formation.policies.base import Policy

CONF = OmegaConf.load
METHOD_DIR = Path(__file__).resolve().parents[1] / "conf" / "method"


def method_cfg(name: str, **over) -> dict:
    cfg = OmegaConf.to_container(CONF(METHOD_DIR / f"{name}.yaml"))
    cfg.update(over)
    return cfg


def world(num_agents: int = 3, **kw) -> FormationEnv:
    env = make_env("empty", num_envs=1, seed=0, num_agents=num_agents, max_dynamic=2, max_static=2, **kw)
    env.reset()
    return env


def place(env: FormationEnv, agents, goals, dynamic=(), static=()) -> dict:
    """Put agents, goals and obstacles at given places in world 0; returns the fresh observation."""
    env.agent_pos[0] = torch.tensor(agents, dtype=torch.float32)
    env.agent_vel[0] = 0.0
    env.goal_pos[0] = torch.tensor(goals, dtype=torch.float32)
    env.offsets[0] = env.goal_pos[0] - env.goal_pos[0].mean(0)
    env._prev_goal_dist = (env.goal_pos - env.agent_pos).norm(dim=-1)
    env.obs_pos[0], env.obs_vel[0], env.obs_active[0] = FAR, 0.0, False
    for j, (p, v) in enumerate(dynamic):
        env.obs_pos[0, j], env.obs_vel[0, j], env.obs_active[0, j] = torch.tensor(p), torch.tensor(v), True
    for j, p in enumerate(static):
        s = env.cfg.max_dynamic + j
        env.obs_pos[0, s], env.obs_active[0, s] = torch.tensor(p), True
    env._obs = env._observe()
    return env._obs


def run(env: FormationEnv, policy: Policy, obs: dict, steps: int = 600) -> tuple[str, float]:
    """Step world 0 until its episode ends; returns (cause, minimum body gap seen)."""
    for _ in range(steps):
        obs, _, _, _, info = env.step(policy.act(obs))
        if bool(info["done"][0]):
            ep = info["episode"]
            return CAUSES[int(ep["cause"][0])], float(ep["min_separation_m"][0])
    raise AssertionError("episode did not end")


TRI = [[-6.0, 0.0], [-7.7320508, 1.0], [-7.7320508, -1.0]]  # 2 m sides, agent 0 in front (+x)
TRI_GOAL = [[p[0] + 12.0, p[1]] for p in TRI]


def test_orca_f_passes_static_obstacle_straight_ahead() -> None:
    env = world()
    obs = place(env, TRI, TRI_GOAL, static=[(0.0, 0.0)])  # on agent 0's straight line, half way
    cause, gap = run(env, make_baseline("orca_f", method_cfg("orca_f"), env.cfg), obs)
    assert cause == "success" and gap > 0.0


def test_orca_f_passes_dynamic_obstacle_head_on() -> None:
    env = world()
    obs = place(env, TRI, TRI_GOAL, dynamic=[((6.0, 0.0), (-1.0, 0.0))])
    cause, gap = run(env, make_baseline("orca_f", method_cfg("orca_f"), env.cfg), obs)
    assert cause == "success" and gap > 0.0


def test_apf_f_passes_static_obstacle_ahead() -> None:
    # Slightly off the axis: exactly on it, attraction and repulsion are collinear (APF's local minimum).
    env = world()
    obs = place(env, TRI, TRI_GOAL, static=[(0.0, 0.3)])
    cause, gap = run(env, make_baseline("apf_f", method_cfg("apf_f"), env.cfg), obs)
    assert cause == "success" and gap > 0.0


def test_two_agents_swapping_places_do_not_collide() -> None:
    for name, lateral in (("orca_f", 0.0), ("apf_f", 0.2)):
        env = world(num_agents=2)
        start = [[-4.0, lateral / 2], [4.0, -lateral / 2]]
        obs = place(env, start, start[::-1])
        policy = make_baseline(name, method_cfg(name, formation_gain=0.0), env.cfg)
        cause, gap = run(env, policy, obs)
        assert cause == "success" and gap > 0.0, (name, cause, gap)


def test_formation_term_restores_perturbed_triangle() -> None:
    for name in ("orca_f", "apf_f"):
        env = world()
        perturbed = [list(p) for p in TRI]
        perturbed[1][1] += 0.5  # one vertex 0.5 m off its place
        obs = place(env, perturbed, TRI_GOAL)
        f0 = float(formation_error(env.agent_pos, env.desired_laplacian)[0])
        policy = make_baseline(name, method_cfg(name, goal_gain=0.0), env.cfg)  # formation term only
        for _ in range(200):  # 20 s: v_f decays the error at formation_gain * k_f * N per second
            obs, *_ = env.step(policy.act(obs))
        f1 = float(formation_error(env.agent_pos, env.desired_laplacian)[0])
        assert f0 > 0.02 and f1 < 0.01 * f0, (name, f0, f1)


def test_apf_repulsion_zero_outside_influence_distance() -> None:
    rel = torch.tensor([[1.0, 0.0]])
    gain, influence = torch.tensor([2.0]), torch.tensor([1.5])
    for gap in (1.5, 1.5001, 3.0, 100.0):
        assert torch.equal(repulsion(rel, torch.tensor([gap]), gain, influence), torch.zeros(1, 2))
    inside = repulsion(rel, torch.tensor([1.0]), gain, influence)
    assert inside[0, 0] < 0 and inside[0, 1] == 0  # pushes away from the entity
    near_edge = repulsion(rel, torch.tensor([1.4999]), gain, influence)
    assert near_edge.norm() < 1e-3  # continuous at the influence distance

    # In the policy: an obstacle just beyond the influence distance changes nothing.
    env = world()
    cfg = method_cfg("apf_f")
    policy = ApfFPolicy(cfg, env.cfg)
    reach = cfg["static_influence"] + env.cfg.agent_radius + env.cfg.obstacle_radius
    base = policy.act(place(env, TRI, TRI_GOAL))
    far = policy.act(place(env, TRI, TRI_GOAL, static=[(TRI[0][0] + reach + 0.01, 0.0)]))
    near = policy.act(place(env, TRI, TRI_GOAL, static=[(TRI[0][0] + reach - 0.3, 0.0)]))
    assert torch.equal(base, far)
    assert not torch.allclose(base[0, 0], near[0, 0])


def test_per_scenario_values_apply_only_to_their_scenario() -> None:
    import pytest

    from formation.baselines import scenario_params

    cfg = method_cfg("apf_f")
    arena, dense = scenario_params(cfg, "arena"), scenario_params(cfg, "dense")
    assert arena["agent_influence"] == cfg["per_scenario"]["arena"]["agent_influence"] != dense["agent_influence"]
    assert dense == {k: v for k, v in cfg.items() if k != "per_scenario"}
    with pytest.raises(ValueError, match=r"per_scenario.arena: unknown key\(s\) \['agent_gian'\]"):
        scenario_params({"agent_gain": 1.0, "per_scenario": {"arena": {"agent_gian": 2.0}}}, "arena")


def test_a_setting_given_for_the_arena_wins_over_its_tuned_value() -> None:
    """method.agent_influence=0.25 with scenario=arena was replaced by per_scenario.arena's 0.35 without a word
    (run.py and tune.py alike); the given value now wins (with a note in run.py), and tune.py refuses a misspelt key."""
    import subprocess
    import sys

    from formation.baselines.tune import method_config

    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "run.py", "method=apf_f", "scenario=arena", "method.agent_influence=0.25",
                           "eval.episodes=1", "eval.record=0", "eval.figure=false",
                           "hydra.run.dir=/tmp/formation_test_arena_override"], cwd=root, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-500:]
    assert "note: method.agent_influence=0.25 (command line) replaces per_scenario.arena's 0.35" in proc.stderr
    cfg = method_config("apf_f", {"agent_influence": 0.25})
    from formation.baselines import scenario_params

    assert scenario_params(cfg, "arena")["agent_influence"] == 0.25
    assert scenario_params(cfg, "arena")["agent_gain"] == cfg["per_scenario"]["arena"]["agent_gain"]  # the rest stays
    with pytest.raises(ValueError, match="apf_f has no setting formation_gian"):
        method_config("apf_f", {"formation_gian": 1.0})


def test_apf_f_reaches_the_goal_in_the_arena() -> None:
    """With the dense-field gains the arena formation sits inside its own repulsion and never arrives."""
    from formation.evaluate import evaluate

    cfg = make_env("arena", num_envs=1).cfg
    res = evaluate(make_baseline("apf_f", method_cfg("apf_f"), cfg), cfg, episodes=40, seed=1000, num_envs=40,
                   progress=False)
    assert res.episodes["success"].mean() >= 0.8


def test_a_partial_config_gets_the_tuned_settings_and_the_sensing_radius() -> None:
    """make_baseline filled what a Python caller left out with the classes' untuned values (hard obstacle lines, no
    margins: 27 % dense against the tuned 73 %), and ORCA-F's neighbor_dist stayed 6 m when the robots sensed 8."""
    dense = make_env("dense", num_envs=1).cfg
    orca = make_baseline("orca_f", {"goal_gain": 2.0}, dense)
    assert orca.goal_gain == 2.0 and orca.formation_gain == method_cfg("orca_f")["formation_gain"] == 0.5
    assert (orca.params.obstacles_hard, orca.params.agent_margin, orca.params.neighbor_dist) == (False, 0.05, 6.0)
    apf = make_baseline("apf_f", {}, dense)
    assert apf.formation_gain == method_cfg("apf_f")["formation_gain"]
    far = make_env("dense", num_envs=1, sensing_radius=8.0).cfg
    assert make_baseline("orca_f", method_cfg("orca_f"), far).params.neighbor_dist == 8.0  # sees what ours sees
    assert make_baseline("orca_f", method_cfg("orca_f", neighbor_dist=4.0), far).params.neighbor_dist == 4.0
    assert make_baseline("orca_f", method_cfg("orca_f", neighbor_dist=10.0), far).params.neighbor_dist == 8.0
    with pytest.raises(ValueError, match="unknown baseline 'zzz'"):
        make_baseline("zzz", {}, dense)


def test_tune_composes_a_variant_of_a_baseline(tmp_path: Path) -> None:
    """formation.baselines.tune loaded conf/method/<name>.yaml raw, so a variant (defaults: [apf_f, _self_]) had
    no controller and none of its parent's gains; now it is composed as run.py composes it."""
    from formation.baselines.tune import method_config, score

    (tmp_path / "method").mkdir()
    (tmp_path / "method" / "apf_soft.yaml").write_text("defaults: [apf_f, _self_]\nname: apf_soft\n"
                                                       "dynamic_gain: 0.02\n")
    variant = method_config("apf_soft", config_dir=tmp_path)
    parent = method_config("apf_f")
    assert variant["dynamic_gain"] == 0.02 and variant["name"] == "apf_soft"
    assert {k: v for k, v in variant.items() if k not in ("dynamic_gain", "name")} == {
        k: v for k, v in parent.items() if k not in ("dynamic_gain", "name")}
    # the variant set back to its parent's gain plays the parent's episodes exactly
    back = method_config("apf_soft", {"dynamic_gain": parent["dynamic_gain"]}, config_dir=tmp_path)
    a, b = score("apf_soft", back, "sparse", 1000, episodes=8), score("apf_f", parent, "sparse", 1000, episodes=8)
    timing = ("policy_s", "env_s")
    assert {k: v for k, v in a.items() if k not in timing} == {k: v for k, v in b.items() if k not in timing}
    with pytest.raises(ValueError, match="method 'ours' is not a tunable baseline"):
        method_config("ours")
    with pytest.raises(ValueError, match="unknown method 'apf_sfot'; options: .*apf_f"):
        method_config("apf_sfot", config_dir=tmp_path)
