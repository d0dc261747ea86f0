"""SPEC's numbers, pinned where the config and code keep them: a config edit that changes one of the paper's
values (network=paper's sizes, the PPO settings, a scenario's counts, the episode limit, the paper's table) or a
formula's known answer (the consensus velocity, the critic's state, ORCA-F's preferred velocity, the wheel PID)
fails here, not silently in a result."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from torch import nn

from formation import load_env_config, make_env
from formation.policies.models import (
    ACTOR_GROUPS,
    CRITIC_GROUPS,
    CentralCritic,
    build_actor,
    critic_cfg,
    dummy_obs,
    network_spec,
)

CONF = str(Path(__file__).resolve().parents[1] / "conf")


def _composed(*overrides: str):
    from formation.train import resolve_settings

    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=["mode=train", "method=ours", *overrides])
        return cfg, resolve_settings(cfg)["train"]


def test_network_paper_and_the_ppo_settings_are_the_papers() -> None:
    """SPEC 7-8: LSTM 128 over K = 16 entities, FC 128 + 2 x 128, critic 128-128; lr 5e-4 (fixed), 15 epochs, clip
    0.2, gamma 0.99, lambda 0.95, 300 worlds (the paper's rollout of 64 steps is network=paper's)."""
    cfg, tc = _composed("network=paper")
    net = cfg.network
    assert (net.encoder_hidden, list(net.hidden_dims), list(net.critic_hidden_dims)) == (128, [128] * 3, [128] * 2)
    assert net.max_entities is None and load_env_config("dense").max_entities == 16  # null: the env's K = 16
    assert (net.frame, net.relative_velocity, net.bf16) == ("world", False, False)  # the paper's input, fp32
    ppo = tc["ppo"]
    assert (ppo["learning_rate"], ppo["schedule"], ppo["num_learning_epochs"]) == (5e-4, "fixed", 15)
    assert (ppo["clip_param"], ppo["gamma"], ppo["lam"]) == (0.2, 0.99, 0.95)
    assert (tc["num_envs"], tc["num_steps"]) == (300, 64)
    assert cfg.method.encoder == "lstm"


def test_the_paper_sized_networks_have_the_papers_layers() -> None:
    """SPEC 7: LSTM(4 -> 128); [128 LSTM state + 6 own] -> 128 -> 128 -> 128 -> 40 logits; critic: global state
    (+ the agent's one-hot, this project's agent-specific state) -> 128 -> 128 -> 1."""
    cfg, _ = _composed("network=paper")
    spec = network_spec({**cfg.network, "encoder": "lstm"}, num_agents=3, max_entities=16)
    actor = build_actor(spec)
    (lstm,) = [m for m in actor.modules() if isinstance(m, nn.LSTM)]
    assert (lstm.input_size, lstm.hidden_size, lstm.num_layers) == (4, 128, 1)
    linears = [(m.in_features, m.out_features) for m in actor.mlp.modules() if isinstance(m, nn.Linear)]
    assert linears == [(128 + 6, 128), (128, 128), (128, 128), (128, 40)]
    ccfg = critic_cfg(spec, value_norm=True)
    ccfg.pop("class_name")
    critic = CentralCritic(dummy_obs(3, 16), {"critic": CRITIC_GROUPS}, "critic", 1, **ccfg)
    state = 3 * (6 + 4 * 16)
    linears = [(m.in_features, m.out_features) for m in critic.mlp.modules() if isinstance(m, nn.Linear)]
    assert linears == [(state + 3, 128), (128, 128), (128, 1)]
    assert set(ACTOR_GROUPS) == {"own", "entities", "entity_count"}  # the actor never reads the global state


@pytest.mark.parametrize(("scenario", "dynamic", "static"), [
    ("sparse", 5, 2), ("medium", 10, 3), ("dense", 15, 4), ("extreme", 25, 6), ("empty", 0, 0), ("arena", 3, 0)])
def test_scenario_counts(scenario: str, dynamic: int, static: int) -> None:
    """SPEC 1 (sparse, medium, dense; extreme beyond the paper), SPEC 11 (the arena's 3 moving obstacles)."""
    cfg = load_env_config(scenario)
    assert (cfg.num_dynamic, cfg.num_static) == (dynamic, static)


def test_world_constants() -> None:
    """SPEC 1, 4, 5: 0.1 s decisions, episodes of at most 600 steps (60 s), 1 m/s, the 5 x 8 action set."""
    cfg = load_env_config("dense")
    assert (cfg.dt, cfg.max_steps, cfg.max_speed, cfg.sensing_radius) == (0.1, 600, 1.0, 6.0)
    assert list(cfg.speed_levels) == [0.0, 0.25, 0.5, 0.75, 1.0] and cfg.num_directions == 8


def _still(env, positions: torch.Tensor):
    """One step with every agent stopped at ``positions`` [N, 2] (no obstacles): the observation there."""
    env.reset(seed=0)
    env.agent_pos[:] = positions
    env.agent_vel.zero_()
    obs, *_ = env.step(torch.zeros(env.num_envs, env.num_agents, dtype=torch.long))
    return obs


def test_consensus_velocity_known_answer() -> None:
    """SPEC 2 [corrected]: v_f,i = -k_f sum_j ((p_i - p_j) - (d_i - d_j)), k_f = 0.5, clipped to the maximum speed;
    own[4:6] of the observation."""
    env = make_env("empty", num_envs=1)
    shift = torch.tensor([[0.2, 0.0], [0.0, 0.0], [0.0, -0.1]], dtype=torch.float64)  # small: no clipping
    env.reset(seed=0)
    d = env.offsets[0].double()
    start = env.agent_pos[0].mean(0).double()  # 12 m from the goal: the step ends no episode
    p = start + d + shift
    obs = _still(env, p.float())
    assert not obs["own"][0, :, 2].any()  # the episode goes on (a collision would have reset it)
    e = p - d
    expected = -0.5 * (3 * e - e.sum(0, keepdim=True))  # sum_j (e_i - e_j) = N e_i - sum e
    assert torch.allclose(obs["own"][0, :, 4:6].double(), expected, atol=1e-5)
    # a formation kept exactly has no consensus velocity; one far off is clipped to 1 m/s
    assert obs["own"][0, :, 4:6].abs().max() > 0.01
    far = _still(env, (start.float() + env.offsets[0] + torch.tensor([[4.0, 0], [0, 0], [0, 0]])))
    assert torch.allclose(far["own"][0, :, 4:6].norm(dim=-1).max(), torch.tensor(1.0), atol=1e-5)


def test_the_critics_state_is_every_agents_observation_in_agent_order() -> None:
    """SPEC 3: the global state is the full observations of all agents concatenated in a fixed agent order."""
    env = make_env("dense", num_envs=4, seed=3)
    obs, _ = env.reset(seed=3)
    for _ in range(5):
        obs, *_ = env.step(torch.randint(0, 40, (4, 3), generator=torch.Generator().manual_seed(1)))
    per_agent = torch.cat([obs["own"], obs["entities"].flatten(2)], dim=-1)  # [B, N, 6 + 4K]
    assert torch.equal(obs["state"], per_agent.flatten(1))


def test_orca_f_preferred_velocity_known_answer() -> None:
    """SPEC 9: the goal-seeking velocity plus the formation consensus velocity, clipped to the maximum speed."""
    from formation.baselines.orca_f import OrcaFPolicy

    cfg = load_env_config("dense")
    policy = OrcaFPolicy({"goal_gain": 0.5, "formation_gain": 0.5}, cfg)
    own = torch.zeros(1, 2, 6)
    own[0, 0, :2] = torch.tensor([0.4, 0.0])  # 0.4 m from the slot: 0.5 x 0.4 = 0.2 m/s towards it
    own[0, 0, 4:6] = torch.tensor([0.0, 0.2])  # plus 0.5 x the consensus velocity
    own[0, 1, :2] = torch.tensor([0.0, -10.0])  # far: the goal term saturates at 1 m/s, the sum is clipped
    own[0, 1, 4:6] = torch.tensor([1.0, 0.0])
    pref = policy.preferred_velocity(own)
    assert torch.allclose(pref[0, 0], torch.tensor([0.2, 0.1]), atol=1e-6)
    expected = torch.tensor([0.5, -1.0]) / math.hypot(0.5, 1.0)
    assert torch.allclose(pref[0, 1], expected, atol=1e-6)


def test_wheel_pid_known_answer() -> None:
    """SPEC 11: N = K_m V; u = K_p [e + (T_s / T_I) sum e + (T_D / T_s) de], e in increments per period; two ticks
    by hand (no saturation, no quantisation) against MecanumDynamics.wheel_tick."""
    from formation.robot import MecanumDynamics

    dyn = MecanumDynamics({"quantize_encoder": False}, num_envs=1, num_agents=1, dtype=torch.float64)
    km, kp, ts, ti, td = dyn.K_m, dyn.K_p, dyn.Ts, dyn.T_I, dyn.T_D
    tau, gain = dyn.tau, dyn.motor_gain
    target = torch.full((1, 1, 4), 0.05, dtype=torch.float64)  # small: the duty stays inside its limits
    a = math.exp(-ts / tau)
    b = tau / ts * (1 - a)
    v = measured = prev = total = 0.0
    for _ in range(2):
        e = km * 0.05 - measured
        total += e
        u = kp * (e + ts / ti * total + td / ts * (e - prev))
        assert abs(u) < dyn.saturation
        drive = gain * u
        mean = drive + (v - drive) * b
        v = drive + (v - drive) * a
        measured, prev = km * mean, e
        got = dyn.wheel_tick(target)
        assert torch.allclose(got, torch.full_like(got, mean), rtol=1e-12)
        assert torch.allclose(dyn.wheel_vel, torch.full_like(got, v), rtol=1e-12)


def test_wheel_speeds_are_specs_formulas() -> None:
    """SPEC 11: V_A = V_x - V_y - w (H + W), V_B = V_x + V_y + w (H + W), V_C = V_x + V_y - w (H + W),
    V_D = V_x - V_y + w (H + W)."""
    from formation.robot import wheel_speeds

    vx, vy, w, h, wd = 0.3, -0.2, 0.5, 0.1, 0.12
    got = wheel_speeds(torch.tensor([vx]), torch.tensor([vy]), torch.tensor([w]), h, wd)
    got = torch.stack(list(got), -1) if isinstance(got, tuple) else got
    lever = w * (h + wd)
    assert torch.allclose(got.flatten(), torch.tensor([vx - vy - lever, vx + vy + lever, vx + vy - lever,
                                                       vx - vy + lever]), atol=1e-7)


def test_the_papers_table_is_specs() -> None:
    """SPEC 10, every cell, read from SPEC.md itself: what --compare-to-paper sets beside our numbers."""
    from formation.report import PAPER

    spec = Path(__file__).resolve().parents[2] / "shared" / "SPEC.md"
    if not spec.is_file():
        pytest.skip(f"SPEC.md not found at {spec} (the shared/ folder next to the repository)")
    text = spec.read_text().split("## 10.")[1].split("## 11.")[0]
    table = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells[0] not in ("sparse", "medium", "dense"):
            continue
        for method, cell in zip(("orca_f", "apf_f", "mappo", "ours"), cells[1:], strict=True):
            if cell == "-":
                continue
            rate, time_s = (c.strip() for c in cell.split("/"))
            table[(cells[0], method)] = (float(rate.rstrip(" %")) / 100,
                                         None if time_s == "-" else float(time_s.rstrip(" s")))
    assert len(table) == 10 and PAPER == table
