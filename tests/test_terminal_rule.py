"""The terminal approach (method.terminal_radius, formation.env.masks.TerminalApproach): near its slot an agent
takes the available move that ends nearest it; elsewhere, and where every move is masked, the policy decides.
And benchmarks/terminal_rule.py, which sweeps its radius."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from _benchmarks import load_benchmark
from hydra import compose, initialize_config_dir

from formation import build_env_config, load_env_config, make_env
from formation.env import FormationEnv
from formation.env.config import action_table
from formation.env.masks import CollisionShield, EdgeMask, TerminalApproach, unavailable_moves
from formation.export import random_actor
from formation.methods import make_method
from formation.policies.learned import LearnedPolicy, agent_rows, terminal_for_method
from formation.policies.models import network_spec

ROOT = Path(__file__).resolve().parents[1]
CONF = str(ROOT / "conf")
terminal_rule = load_benchmark("terminal_rule")


def test_near_the_slot_the_move_that_ends_on_it() -> None:
    rule = TerminalApproach(action_table([0.0, 0.25, 0.5, 0.75, 1.0], 8), dt=0.1, radius=0.5)
    policy = torch.full((6,), 39)  # the policy's own choice: full speed, 315 degrees
    # 5 cm east of the slot: 0.5 m/s east (speed 2 of 5, direction 0) ends on it; at the slot: standing (speed
    # 0, the first of its 8 equal entries); 0.5 m away (the radius counts): 1 m/s towards it; 2 m away: the
    # policy's move
    to_slot = torch.tensor([[0.05, 0.0], [0.0, 0.0], [2.0, 0.0], [0.0, 0.5], [0.0, -2.0], [-0.05, 0.0]])
    assert rule.choose(policy, to_slot).tolist() == [2 * 8 + 0, 0, 39, 4 * 8 + 2, 39, 2 * 8 + 4]
    assert rule.near(to_slot).tolist() == [True, True, False, True, False, True]
    # the masks count: with 0.5 and 0.75 m/s east unavailable, the nearest available end is 0.25 m/s east
    # (0.025 m left; the diagonals leave 0.037 m, standing 0.05 m); with every move unavailable, the policy's
    bad = torch.zeros(2, 40, dtype=torch.bool)
    bad[0, [16, 24]] = True
    bad[1] = True
    assert rule.choose(policy[:2], torch.tensor([[0.05, 0.0], [0.05, 0.0]]), bad).tolist() == [1 * 8 + 0, 39]


def test_with_consensus_max_an_agent_parks_only_once_its_partners_are_assembled() -> None:
    """terminal_consensus_max: the rule decides a row near its slot only while the consensus velocity it observes
    is at most the limit (its partners' displacement from the formation around it is small)."""
    table = action_table([0.0, 0.25, 0.5, 0.75, 1.0], 8)
    rule = TerminalApproach(table, dt=0.1, radius=0.5, consensus_max=0.5)
    to_slot = torch.tensor([[0.05, 0.0], [0.05, 0.0], [0.05, 0.0], [2.0, 0.0]])
    consensus = torch.tensor([[0.0, 0.0], [0.3, 0.4], [1.0, 0.0], [0.0, 0.0]])  # |v_f| 0, 0.5 (counts), 1, 0
    assert rule.choose(torch.full((4,), 39), to_slot, None, consensus).tolist() == [16, 16, 39, 39]
    assert rule.near(to_slot, consensus).tolist() == [True, True, False, False]
    with pytest.raises(ValueError, match="needs the observed consensus velocity"):
        rule.near(to_slot)
    with pytest.raises(ValueError, match="terminal_consensus_max=-1: must be a finite speed > 0 in m/s"):
        TerminalApproach(table, dt=0.1, radius=0.5, consensus_max=-1)
    with pytest.raises(ValueError, match="method.terminal_consensus_max=0.5: needs method.terminal_radius"):
        terminal_for_method({"name": "ours_shield", "terminal_consensus_max": 0.5}, load_env_config("dense"))
    # the observed consensus velocity is clipped at max_speed (1 m/s): a limit there would never wait
    with pytest.raises(ValueError, match="terminal_consensus_max=1.0: must be below max_speed=1 m/s"):
        TerminalApproach.for_env(load_env_config("dense"), 0.5, consensus_max=1.0)
    assert TerminalApproach(table, dt=0.1, radius=np.float32(0.5), consensus_max=np.float64(0.75)).radius == 0.5


@pytest.mark.parametrize("radius", [0, -0.5, float("nan"), float("inf"), True, "near"])
def test_a_radius_that_is_no_distance_is_refused(radius: object) -> None:
    env_cfg = load_env_config("dense")
    with pytest.raises(ValueError, match="terminal_radius="):
        terminal_for_method({"name": "ours_shield", "terminal_radius": radius}, env_cfg)
    assert terminal_for_method({"name": "ours_shield", "terminal_radius": None}, env_cfg) is None
    assert terminal_for_method({"name": "ours_shield"}, env_cfg) is None


def _near_slots(seed: int = 3) -> tuple[FormationEnv, dict[str, torch.Tensor]]:
    """Dense worlds a few steps in, every agent put within 0.8 m of its slot (half of them within 0.5 m)."""
    env = make_env("dense", num_envs=32, seed=seed, max_entities=8)
    env.reset()
    gen = torch.Generator().manual_seed(seed)
    for _ in range(30):
        env.step(torch.randint(0, 40, (env.num_envs, env.num_agents), generator=gen))
    angle = torch.rand(env.num_envs, env.num_agents, generator=gen) * 2 * torch.pi
    dist = torch.rand(env.num_envs, env.num_agents, generator=gen) * 0.8
    env.agent_pos[:] = env.goal_pos - dist.unsqueeze(-1) * torch.stack([angle.cos(), angle.sin()], -1)
    return env, env._observe()


def test_a_learned_policy_with_the_rule_behind_its_masks() -> None:
    """method.terminal_radius: rows near their slots take the rule's move among what the masks leave, greedy or
    sampled; the others keep the masked policy's; and make_method builds it from the config."""
    env, obs = _near_slots()
    actor = random_actor(network_spec({"encoder": "lstm", "encoder_hidden": 16, "hidden_dims": [32, 32],
                                       "critic_hidden_dims": [32], "frame": "goal"}, 3, 8), seed=1)
    edge, shield = EdgeMask.for_env(env.cfg), CollisionShield.for_env(env.cfg)
    rule = TerminalApproach.for_env(env.cfg, 0.5)
    masked = LearnedPolicy(actor, edge_mask=edge, shield=shield).act(obs).reshape(-1)
    ruled = LearnedPolicy(actor, edge_mask=edge, shield=shield, terminal=rule).act(obs).reshape(-1)
    rows, ents, _ = agent_rows(obs)
    bad = unavailable_moves(ents, obs["entity_kind"].reshape(rows.shape[0], -1), edge, shield)
    near = rule.near(rows[:, :2])
    assert 10 < int(near.sum()) < near.numel() - 10
    assert torch.equal(ruled[~near], masked[~near])
    assert torch.equal(ruled[near], rule.choose(masked, rows[:, :2], bad)[near])
    assert not bad.gather(1, ruled.unsqueeze(1)).any()  # never a move the masks removed
    assert (ruled[near] != masked[near]).any()  # the rule had something to do
    # waiting for the partners: the rows near their slots whose consensus velocity is above the limit keep the
    # policy's move
    waiting = TerminalApproach.for_env(env.cfg, 0.5, consensus_max=0.3)
    waited = LearnedPolicy(actor, edge_mask=edge, shield=shield, terminal=waiting).act(obs).reshape(-1)
    parks = waiting.near(rows[:, :2], rows[:, 4:6])
    assert 0 < int(parks.sum()) < int(near.sum())
    assert torch.equal(waited[parks], ruled[parks]) and torch.equal(waited[~parks], masked[~parks])
    sampled = LearnedPolicy(actor, greedy=False, generator=torch.Generator().manual_seed(0), edge_mask=edge,
                            shield=shield, terminal=rule).act(obs).reshape(-1)
    assert torch.equal(sampled[near], ruled[near])
    # from the config: ours_shield with method.terminal_radius (the shipped distilled weights)
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=["method=ours_shield", "method.terminal_radius=0.5",
                                           "eval.checkpoint=formation/policies/shipped/ours_distill.pt"])
    policy = make_method(cfg, env.cfg)
    assert policy.terminal is not None and policy.terminal.radius == 0.5 and policy.shield is not None


def test_the_evaluation_seed_is_refused(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setattr("sys.argv", ["terminal_rule.py", "--seeds", "1000,0"])
    with pytest.raises(SystemExit, match="0 is the evaluation seed"):
        terminal_rule.main()


def test_the_probe_sweeps_the_waiting_too(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    """--consensus-max takes a list (none: without waiting): one row per radius and limit, each paired with the
    policy alone; a bad limit is one line."""
    out = tmp_path / "rule.csv"
    monkeypatch.setattr("sys.argv", ["terminal_rule.py", "--seeds", "1000", "--episodes", "3", "--radii", "0.5",
                                     "--consensus-max", "none,0.75", "--out", str(out)])
    terminal_rule.main()
    table = pd.read_csv(out)
    assert table[["radius", "consensus_max"]].astype(str).values.tolist() == [["0.0", "none"], ["0.5", "none"],
                                                                             ["0.5", "0.75"]]
    assert "pooled over the seeds" in capsys.readouterr().out
    for bad, match in (("fast", "--radii / --consensus-max"), ("1.0", "must be below max_speed")):
        monkeypatch.setattr("sys.argv", ["terminal_rule.py", "--seeds", "1000", "--episodes", "1", "--radii", "0.5",
                                         "--consensus-max", bad])
        with pytest.raises(SystemExit, match=match):
            terminal_rule.main()


def test_the_probe_sets_the_radius_itself(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("sys.argv", ["terminal_rule.py", "--seeds", "1000", "--override", "method.terminal_radius=0.5"])
    with pytest.raises(SystemExit, match="the probe sets it itself"):
        terminal_rule.main()


def test_an_override_of_no_setting_is_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("sys.argv", ["terminal_rule.py", "--seeds", "1000", "--override", "method.nonexistent=1"])
    with pytest.raises(SystemExit, match=r"--override: Could not override 'method.nonexistent'"):
        terminal_rule.main()


def test_the_named_method_is_the_confirmed_combination() -> None:
    """method=ours_distill_shield: the distilled weights behind both masks, the shield's 1 s look at moving
    obstacles, the terminal approach within 0.5 m once the partners are assembled (observed consensus
    velocity at most 0.75 m/s; docs/results/session14_prereg.md, session14_prereg_wait.md), and a 0.4 m edge
    margin on the field, 0.2 m in the arena (session15_prereg_edge.md)."""
    env_cfg = load_env_config("dense")
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        policy = make_method(compose("config", overrides=["method=ours_distill_shield"]), env_cfg)
    assert policy.checkpoint == "formation/policies/shipped/ours_distill.pt" and policy.name == "ours_distill_shield"
    assert policy.edge_mask is not None and policy.shield is not None
    assert (policy.shield.horizon, policy.shield.moving_horizon, policy.terminal.radius) == (0.5, 1.0, 0.5)
    assert policy.terminal.consensus_max == 0.75
    assert policy.edge_mask.margin == 0.4 and policy.shield.margin == 0.1
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        arena = compose("config", overrides=["method=ours_distill_shield", "scenario=arena"])
    arena_env = build_env_config(arena.env, arena.scenario, arena.reward, arena.robot)
    assert make_method(arena, arena_env).edge_mask.margin == 0.2


def test_every_seed_is_paired_with_the_policy_alone(monkeypatch: pytest.MonkeyPatch) -> None:
    """The probe's baseline of each seed runs without the rule (the radius loop must not leak into the next seed)."""
    import pandas as pd

    calls = []

    class Result:
        episodes = pd.DataFrame({"success": [True, False], "cause": ["success", "timeout"], "collision": [0.0, 0.0],
                                 "timeout": [0.0, 1.0], "time_s": [10.0, 60.0]})

    def fake_evaluate(policy, env_cfg, episodes, seed, progress):
        calls.append((seed, None if policy.terminal is None else policy.terminal.radius))
        return Result()

    monkeypatch.setattr(terminal_rule, "evaluate", fake_evaluate)
    monkeypatch.setattr("sys.argv", ["terminal_rule.py", "--seeds", "1000,2000", "--radii", "0.5,1.0",
                                     "--episodes", "2"])
    terminal_rule.main()
    assert calls == [(1000, None), (1000, 0.5), (1000, 1.0), (2000, None), (2000, 0.5), (2000, 1.0)]
