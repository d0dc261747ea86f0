"""formation.runtime: the on-robot observation equals the env's, and its actions equal the live policy's."""

from __future__ import annotations

import contextlib
import json
import math
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from formation import make_env
from formation.env import FormationEnv
from formation.export import export_actor, random_actor
from formation.policies.learned import LearnedPolicy
from formation.policies.models import network_spec
from formation.robot import wheel_speeds
from formation.runtime import FormationRuntime

torch.set_num_threads(1)
# TorchScript is deprecated in torch 2.13 but still the second export format the issue asks for
pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:DeprecationWarning")
K = 8
SPEC = network_spec(
    {"encoder": "lstm", "encoder_hidden": 32, "hidden_dims": [64, 64, 64], "critic_hidden_dims": [64, 64],
     "relative_velocity": True, "frame": "goal"},
    num_agents=3,
    max_entities=K,
)


def _stepped_env(scenario: str, num_envs: int, seed: int, steps: int, **overrides: object) -> FormationEnv:
    """An env a few random steps into its episodes (agents moving, some obstacles in range)."""
    env = make_env(scenario, num_envs=num_envs, seed=seed, **overrides)
    env.reset()
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        env.step(torch.randint(0, 40, (num_envs, env.num_agents), generator=gen))
    return env


def _world(env: FormationEnv, b: int) -> dict[str, torch.Tensor]:
    active = env.obs_active[b]
    return {"team_positions": env.agent_pos[b], "team_velocities": env.agent_vel[b], "goals": env.goal_pos[b],
            "obstacle_positions": env.obs_pos[b][active], "obstacle_velocities": env.obs_vel[b][active],
            "obstacle_static": env.obs_static[b][active]}


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, LearnedPolicy]:
    actor = random_actor(SPEC, seed=7)
    paths = export_actor(actor, tmp_path_factory.mktemp("runtime"), K, {"env": {"sensing_radius": 6.0}},
                         check=False)
    return paths.onnx, LearnedPolicy(actor)


@pytest.mark.parametrize("scenario,overrides", [("dense", {}), ("arena", {}), ("dense", {"max_entities": 4})])
@pytest.mark.filterwarnings("ignore:FormationRuntime. max_entities=.*trained on:UserWarning")  # the env's K here
def test_observation_equals_env(exported: tuple[Path, LearnedPolicy], scenario: str, overrides: dict) -> None:
    env = _stepped_env(scenario, num_envs=6, seed=11, steps=15, **overrides)
    obs = env._observe()
    cfg = env.cfg
    rt = FormationRuntime(exported[0], env.offsets[0], index=0, sensing_radius=cfg.sensing_radius,
                          max_entities=cfg.max_entities, bound=cfg.bound, consensus_gain=cfg.consensus_gain,
                          max_speed=cfg.max_speed)
    assert int(obs["entity_count"].max()) > 0 and (env.agent_vel.norm(dim=-1) > 0).any()
    for b in range(env.num_envs):
        rt.set_offsets(env.offsets[b])
        team = rt.observe_team(**_world(env, b))
        assert torch.equal(team.own, obs["own"][b])
        assert torch.equal(team.entity_count, obs["entity_count"][b])
        assert torch.equal(team.entities, obs["entities"][b])
        assert torch.equal(team.entity_kind, obs["entity_kind"][b])  # static obstacles marked as such
        blind = rt.observe_team(**{k: v for k, v in _world(env, b).items() if k != "obstacle_static"})
        kind = obs["entity_kind"][b].clone()
        kind[kind == 3] = 2  # without obstacle_static every obstacle counts as moving; nothing else changes
        assert torch.equal(blind.entity_kind, kind) and torch.equal(blind.entities, team.entities)
        # one robot's view from its own state, its partners (in formation order) and the obstacles
        for i in range(env.num_agents):
            rt.index = i
            w = _world(env, b)
            others = [j for j in range(env.num_agents) if j != i]
            one = rt.observe(w["team_positions"][i], w["team_velocities"][i], w["goals"][i],
                             w["team_positions"][others], w["team_velocities"][others],
                             w["obstacle_positions"], w["obstacle_velocities"], w["obstacle_static"])
            assert torch.equal(one.own[0], obs["own"][b, i])
            assert torch.equal(one.entity_kind[0], obs["entity_kind"][b, i])
            assert torch.equal(one.entities[0], obs["entities"][b, i])
            assert int(one.entity_count[0]) == int(obs["entity_count"][b, i])


def test_actions_equal_policy_in_env(exported: tuple[Path, LearnedPolicy]) -> None:
    model, policy = exported
    env = _stepped_env("dense", num_envs=6, seed=3, steps=20, max_entities=K)
    want = policy.act(env.observation)  # [B, N] world action indices
    rt = FormationRuntime(model, env.offsets[0], index=1)  # K, bound, ... from policy.json / env defaults
    assert rt.max_entities == K
    for b in range(env.num_envs):
        rt.set_offsets(env.offsets[b])
        w = _world(env, b)
        heading = 0.3 * b - 0.7
        cmds = rt.act_team(**w, headings=heading)
        assert [c.action for c in cmds] == want[b].tolist()
        i = 1
        others = [0, 2]
        one = rt.act(w["team_positions"][i], w["team_velocities"][i], w["goals"][i], w["team_positions"][others],
                     w["team_velocities"][others], w["obstacle_positions"], w["obstacle_velocities"], heading=heading)
        assert one.action == int(want[b, i])
        # velocity command is the env's, rotated into the robot frame for the wheels
        v = env.velocity_command(want)[b, i]
        assert one.velocity == pytest.approx((float(v[0]), float(v[1])), abs=1e-7)
        c, s = math.cos(heading), math.sin(heading)
        bx, by = c * float(v[0]) + s * float(v[1]), -s * float(v[0]) + c * float(v[1])
        assert one.body_velocity == pytest.approx((bx, by, 0.0), abs=1e-6)
        assert one.wheel_speeds == pytest.approx(wheel_speeds(bx, by, 0.0, 0.1, 0.1), abs=1e-6)
    # TorchScript backend gives the same decisions
    ts = FormationRuntime(model.with_suffix(".pt"), env.offsets[0], index=1)
    ts.set_offsets(env.offsets[2])
    assert [c.action for c in ts.act_team(**_world(env, 2))] == want[2].tolist()


def test_a_non_finite_input_fails_naming_it(exported: tuple[Path, LearnedPolicy]) -> None:
    """A tracker's dropout (NaN) made the robot stand still (NaN logits) or, in an obstacle, drop that obstacle
    from the observation and drive on; now it fails, naming the input."""
    rt = FormationRuntime(exported[0], [[1.0, 0.0], [-0.5, 0.87], [-0.5, -0.87]], index=0)
    nan, inf = float("nan"), float("inf")
    good = {"position": [0.0, 0.0], "velocity": [0.0, 0.0], "goal": [5.0, 0.0],
            "partner_positions": [[-1.5, 0.87], [-1.5, -0.87]], "partner_velocities": [[0, 0], [0, 0]],
            "obstacle_positions": [[2.0, 0.0]], "obstacle_velocities": [[0.0, 0.0]]}
    rt.observe(**good)
    for name, value in (("position", [nan, 0.0]), ("velocity", [inf, 0.0]), ("goal", [0.0, nan]),
                        ("partner_positions", [[nan, nan], [-1.5, -0.87]]), ("obstacle_positions", [[nan, nan]]),
                        ("obstacle_velocities", [[0.0, -inf]])):
        with pytest.raises(ValueError, match=f"^{name} holds NaN or inf"):
            rt.observe(**(good | {name: value}))


def test_wheel_speeds_follow_heading(exported: tuple[Path, LearnedPolicy]) -> None:
    """A robot turned by 90 degrees drives a world +x command as robot-frame -y (sideways)."""
    rt = FormationRuntime(exported[0], [[1.0, 0.0], [-0.5, 0.87], [-0.5, -0.87]], index=0)
    obs = rt.observe([0.0, 0.0], [0.0, 0.0], [5.0, 0.0], [[-1.5, 0.87], [-1.5, -0.87]], [[0, 0], [0, 0]])
    cmd = rt.decide(obs, math.pi / 2)[0]
    vx, vy = cmd.velocity
    assert cmd.body_velocity[0] == pytest.approx(vy, abs=1e-6)
    assert cmd.body_velocity[1] == pytest.approx(-vx, abs=1e-6)
    assert sum(cmd.wheel_speeds) / 4 == pytest.approx(cmd.body_velocity[0], abs=1e-6)


def test_heading_hold_and_chassis_size_reach_the_wheels(exported: tuple[Path, LearnedPolicy]) -> None:
    """yaw_gain turns the chassis back to yaw_ref along the shorter way round (omega = -gain * wrapped error), and
    the wheel speeds are SPEC 11's for this chassis' H and W."""
    from formation.robot import wheel_speeds

    offsets = [[1.0, 0.0], [-0.5, 0.87], [-0.5, -0.87]]
    rt = FormationRuntime(exported[0], offsets, index=0, yaw_gain=2.0, yaw_ref=0.0, half_length=0.3, half_width=0.1)
    obs = rt.observe([0.0, 0.0], [0.0, 0.0], [5.0, 0.0], [[-1.5, 0.87], [-1.5, -0.87]], [[0, 0], [0, 0]])
    for heading, omega in ((0.1, -0.2), (2 * math.pi - 0.1, 0.2), (-0.1, 0.2)):
        cmd = rt.decide(obs, heading)[0]
        assert cmd.body_velocity[2] == pytest.approx(omega, abs=1e-9), heading
        assert cmd.wheel_speeds == pytest.approx(wheel_speeds(*cmd.body_velocity, 0.3, 0.1), abs=1e-12)
    assert rt.decide(obs, 0.1)[0].wheel_speeds != pytest.approx(  # W matters (0.1 m here, not the default)
        wheel_speeds(*rt.decide(obs, 0.1)[0].body_velocity, 0.3, 0.3), abs=1e-6)


def test_edge_mask_runtime_equals_masked_policy(exported: tuple[Path, LearnedPolicy]) -> None:
    """An ours_edge export (policy.json says edge_mask) decides as LearnedPolicy with the mask, robot by robot,
    and never steps across the field edge; the same export without the mask sometimes would."""
    from formation.env.masks import EdgeMask

    model, policy = exported
    env = _stepped_env("dense", num_envs=24, seed=5, steps=10, max_entities=K)
    env.agent_pos[:, 0, 0] = 9.45  # agent 0 of every world 5 cm inside the east edge
    obs = env._observe()
    masked = LearnedPolicy(policy.actor, edge_mask=EdgeMask.for_env(env.cfg))
    want, plain = masked.act(obs), policy.act(obs)
    table = env.action_table
    assert (table[want[:, 0]][:, 0] <= 1e-6).all()  # 5 cm < the 0.2 m margin: nothing eastward is left
    assert (table[plain[:, 0]][:, 0] * env.cfg.dt > 0.05).any()  # the mask had something to do
    rt = FormationRuntime(model, env.offsets[0], index=0, edge_mask=True)
    off = FormationRuntime(model, env.offsets[0], index=0)
    assert rt.edge_mask and not off.edge_mask  # this export's policy.json does not ask for it
    for b in range(env.num_envs):
        rt.set_offsets(env.offsets[b])
        off.set_offsets(env.offsets[b])
        assert [c.action for c in rt.act_team(**_world(env, b))] == want[b].tolist()
        assert [c.action for c in off.act_team(**_world(env, b))] == plain[b].tolist()


def test_shield_runtime_equals_shielded_policy(exported: tuple[Path, LearnedPolicy]) -> None:
    """FormationRuntime with the edge mask and the collision shield (an ours_shield export) decides as
    LearnedPolicy with both, robot by robot, in dense worlds where the shield changes some decisions."""
    from formation.env.masks import CollisionShield, EdgeMask, unavailable_moves

    model, policy = exported
    env = _stepped_env("dense", num_envs=32, seed=9, steps=25, max_entities=K)
    obs = env._observe()
    edge = EdgeMask.for_env(env.cfg)
    shielded = LearnedPolicy(policy.actor, edge_mask=edge, shield=CollisionShield.for_env(env.cfg))
    want, edge_only = shielded.act(obs), LearnedPolicy(policy.actor, edge_mask=edge).act(obs)
    assert (want != edge_only).sum() >= 5  # the shield itself had something to do
    rt = FormationRuntime(model, env.offsets[0], index=0, edge_mask=True, shield=True)
    assert rt.shield and not FormationRuntime(model, env.offsets[0], index=0).shield
    blind = 0  # the same runtime without the obstacles' velocities (it warns, and treats them as standing)
    for b in range(env.num_envs):
        rt.set_offsets(env.offsets[b])
        assert [c.action for c in rt.act_team(**_world(env, b))] == want[b].tolist()
        with pytest.warns(UserWarning, match="obstacle_velocities") if b == 0 else contextlib.nullcontext():
            still = rt.act_team(**{k: v for k, v in _world(env, b).items() if k != "obstacle_velocities"})
        blind += [c.action for c in still] != want[b].tolist()
    assert blind >= 1
    # the moving-obstacle horizon (shield_moving_horizon) is applied by the runtime as by the policy; later in
    # the episodes, where obstacles have closed in
    env = _stepped_env("dense", num_envs=64, seed=9, steps=40, max_entities=K)
    obs = env._observe()
    far = LearnedPolicy(policy.actor, edge_mask=edge, shield=CollisionShield.for_env(env.cfg, moving_horizon=1.0))
    want_far = far.act(obs)
    assert (want_far != shielded.act(obs)).sum() >= 1
    rt_far = FormationRuntime(model, env.offsets[0], index=0, edge_mask=True, shield=True, shield_moving_horizon=1.0)
    for b in range(env.num_envs):
        rt_far.set_offsets(env.offsets[b])
        assert [c.action for c in rt_far.act_team(**_world(env, b))] == want_far[b].tolist()
        # the masks themselves, not only the decisions: the same moves removed as in the env
        team = rt_far.observe_team(**{k: v for k, v in _world(env, b).items()})
        assert torch.equal(unavailable_moves(team.entities, team.entity_kind, rt_far._edge, rt_far._shield),
                           unavailable_moves(obs["entities"][b], obs["entity_kind"][b], edge, far.shield))
    # and with its minimum speed (shield_moving_min_speed), which the runtime takes from the same velocities
    slow = LearnedPolicy(policy.actor, edge_mask=edge,
                         shield=CollisionShield.for_env(env.cfg, moving_horizon=2.0, moving_min_speed=0.25))
    want_slow = slow.act(obs)
    every = CollisionShield.for_env(env.cfg, moving_horizon=2.0)
    rt_slow = FormationRuntime(model, env.offsets[0], index=0, edge_mask=True, shield=True, shield_moving_horizon=2.0,
                               shield_moving_min_speed=0.25)
    differ = 0
    for b in range(env.num_envs):
        rt_slow.set_offsets(env.offsets[b])
        assert [c.action for c in rt_slow.act_team(**_world(env, b))] == want_slow[b].tolist()
        team = rt_slow.observe_team(**{k: v for k, v in _world(env, b).items()})
        got = unavailable_moves(team.entities, team.entity_kind, rt_slow._edge, rt_slow._shield)
        assert torch.equal(got, unavailable_moves(obs["entities"][b], obs["entity_kind"][b], edge, slow.shield))
        differ += not torch.equal(got, unavailable_moves(obs["entities"][b], obs["entity_kind"][b], edge, every))
    assert differ >= 1  # the minimum speed had something to do
    # without obstacle_static, every obstacle is looked at as moving: it warns once
    world = {k: v for k, v in _world(env, 0).items() if k != "obstacle_static"}
    with pytest.warns(UserWarning, match="obstacle_static"):
        rt_far.act_team(**world)


def test_terminal_approach_runtime_equals_the_policy_with_it(exported: tuple[Path, LearnedPolicy]) -> None:
    """FormationRuntime(terminal_radius=...) behind the masks decides as LearnedPolicy with the same rule, robot
    by robot, in worlds where every agent is near its slot and the rule changes decisions."""
    from formation.env.masks import CollisionShield, EdgeMask, TerminalApproach

    model, policy = exported
    env = _stepped_env("dense", num_envs=16, seed=4, steps=30, max_entities=K)
    gen = torch.Generator().manual_seed(4)
    env.agent_pos[:] = env.goal_pos + (torch.rand(env.agent_pos.shape, generator=gen) - 0.5)  # within 0.71 m
    obs = env._observe()
    masks = {"edge_mask": EdgeMask.for_env(env.cfg), "shield": CollisionShield.for_env(env.cfg)}
    want = LearnedPolicy(policy.actor, terminal=TerminalApproach.for_env(env.cfg, 0.5), **masks).act(obs)
    assert (want != LearnedPolicy(policy.actor, **masks).act(obs)).sum() >= 5
    rt = FormationRuntime(model, env.offsets[0], index=0, edge_mask=True, shield=True, terminal_radius=0.5)
    assert rt.terminal_radius == 0.5 and FormationRuntime(model, env.offsets[0]).terminal_radius is None
    for b in range(env.num_envs):
        rt.set_offsets(env.offsets[b])
        assert [c.action for c in rt.act_team(**_world(env, b))] == want[b].tolist()
    # waiting for the partners (terminal_consensus_max), as the policy does
    wait = LearnedPolicy(policy.actor, terminal=TerminalApproach.for_env(env.cfg, 0.5, 0.3), **masks).act(obs)
    assert (wait != want).sum() >= 1
    rt_wait = FormationRuntime(model, env.offsets[0], index=0, edge_mask=True, shield=True, terminal_radius=0.5,
                               terminal_consensus_max=0.3)
    for b in range(env.num_envs):
        rt_wait.set_offsets(env.offsets[b])
        assert [c.action for c in rt_wait.act_team(**_world(env, b))] == wait[b].tolist()
    # one robot at a time, as on the robot itself
    i = 1
    one = FormationRuntime(model, env.offsets[0], index=i, edge_mask=True, shield=True, terminal_radius=0.5)
    w = _world(env, 0)
    others = [j for j in range(env.num_agents) if j != i]
    cmd = one.act(w["team_positions"][i], w["team_velocities"][i], w["goals"][i], w["team_positions"][others],
                  w["team_velocities"][others], w["obstacle_positions"], w["obstacle_velocities"],
                  obstacle_static=w["obstacle_static"])
    assert cmd.action == int(want[0, i])


@pytest.mark.parametrize("radius", [True, "0.5", [0.5], -1.0, float("nan")])
def test_a_bad_terminal_radius_is_one_line(exported: tuple[Path, LearnedPolicy], radius: object) -> None:
    model, _ = exported
    with pytest.raises(ValueError, match="terminal_radius=.*must be a finite distance"):
        FormationRuntime(model, torch.zeros(3, 2), terminal_radius=radius)


def test_consensus_max_needs_the_rule_and_a_limit_below_max_speed(exported: tuple[Path, LearnedPolicy]) -> None:
    model, _ = exported
    with pytest.raises(ValueError, match="terminal_consensus_max=0.5: needs terminal_radius"):
        FormationRuntime(model, torch.zeros(3, 2), terminal_consensus_max=0.5)
    with pytest.raises(ValueError, match="terminal_consensus_max=1.0: must be below max_speed"):
        FormationRuntime(model, torch.zeros(3, 2), terminal_radius=0.5, terminal_consensus_max=1.0)
    rt = FormationRuntime(model, torch.zeros(3, 2), terminal_radius=False, terminal_consensus_max=False)
    assert rt._terminal is None and rt.terminal_consensus_max is None


def test_the_export_settings_are_required_and_kept(exported: tuple[Path, LearnedPolicy], tmp_path: Path) -> None:
    """A policy.onnx copied without its policy.json (or a mistyped meta_path) ran with the env's defaults (K = 16,
    no masks, the field's walls) without a word; the action table must be the one the 40 outputs mean; a caller's
    offsets array changing later moved the formation under the runtime."""
    model = exported[0]
    alone = tmp_path / "policy.onnx"
    shutil.copy(model, alone)
    offsets = np.array([[1.0, 0.0], [-0.5, 0.87], [-0.5, -0.87]], dtype=np.float32)
    with pytest.raises(FileNotFoundError, match=r"policy.json: not found; .* copy it with the model, or pass meta_"):
        FormationRuntime(alone, offsets)
    with pytest.raises(FileNotFoundError, match=r"nope.json: not found"):
        FormationRuntime(model, offsets, meta_path=tmp_path / "nope.json")
    (tmp_path / "policy.json").write_text("not json")
    with pytest.raises(ValueError, match="policy.json: not the export's JSON"):
        FormationRuntime(alone, offsets)
    with pytest.raises(ValueError, match=r"^speed_levels=\[0.0, 0.5, 1.0\]: the policy was exported with 5 speed"):
        FormationRuntime(model, offsets, speed_levels=[0.0, 0.5, 1.0])
    with pytest.raises(ValueError, match=r"^num_directions=4: the policy was exported with 8 directions"):
        FormationRuntime(model, offsets, num_directions=4)
    slower = FormationRuntime(model, offsets, speed_levels=[0.0, 0.1, 0.2, 0.3, 0.4])  # the same moves, scaled
    assert max(abs(v) for move in slower.action_table_list for v in move) == pytest.approx(0.4)
    rt = FormationRuntime(model, offsets)
    offsets[0] = 99.0
    assert rt.offsets[0].tolist() == [1.0, 0.0]
    rt.set_offsets(offsets)
    offsets[0] = -99.0
    assert rt.offsets[0].tolist() == [99.0, 99.0]


def test_a_bad_heading_or_another_field_is_named(exported: tuple[Path, LearnedPolicy]) -> None:
    """A NaN heading gave NaN wheel speeds; a bound that is not the exported field's keeps that field's weights
    and body radii, so it warns."""
    rt = FormationRuntime(exported[0], [[1.0, 0.0], [-0.5, 0.87], [-0.5, -0.87]], index=0)
    obs = rt.observe([0.0, 0.0], [0.0, 0.0], [5.0, 0.0], [[-1.5, 0.87], [-1.5, -0.87]], [[0, 0], [0, 0]])
    with pytest.raises(ValueError, match="^heading holds NaN or inf"):
        rt.decide(obs, float("nan"))
    with pytest.raises(ValueError, match="^headings: expected one yaw"):
        rt.decide(obs, [0.0, 1.0])
    assert rt.bound == 9.5  # the fixture's policy.json gives no bound: the env's default, and no warning
    model = exported[0]
    meta = json.loads(model.with_suffix(".json").read_text())
    field = model.parent / "field.json"
    field.write_text(json.dumps(meta | {"env": {**meta["env"], "bound": 9.5, "scenario": "dense"}}))
    team = [[1.0, 0.0], [-0.5, 0.87], [-0.5, -0.87]]
    with pytest.warns(UserWarning, match=r"bound=2.85 differs from the field .* \(9.5 m, scenario dense\)"):
        FormationRuntime(model, team, bound=2.85, meta_path=field)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the exported bound, given or not, is no reason to warn
        FormationRuntime(model, team, bound=9.5, meta_path=field)
        FormationRuntime(model, team, meta_path=field)


def test_separate_actors_run_on_the_robot_with_their_formation_index(tmp_path: Path) -> None:
    """An export of separate actors (network.shared_actor=false) takes each row's agent index: the runtime feeds
    its robot's index (act) or every robot's (act_team), and its decisions are the live policy's."""
    actor = random_actor({**SPEC, "shared_actor": False}, seed=11)
    paths = export_actor(actor, tmp_path, K, {"env": {"sensing_radius": 6.0}})  # checked against the live actor
    meta = json.loads(paths.meta.read_text())
    assert meta["shared_actor"] is False and meta["actor_agents"] == 3 and "agent" in meta["inputs"]
    policy = LearnedPolicy(actor)
    env = _stepped_env("dense", num_envs=4, seed=5, steps=20, max_entities=K)
    want = policy.act(env.observation)
    for model in (paths.onnx, paths.torchscript):
        rts = [FormationRuntime(model, env.offsets[0], index=i) for i in range(3)]
        for b in range(env.num_envs):
            w = _world(env, b)
            for i, rt in enumerate(rts):
                rt.set_offsets(env.offsets[b])
                others = [j for j in range(3) if j != i]
                one = rt.act(w["team_positions"][i], w["team_velocities"][i], w["goals"][i],
                             w["team_positions"][others], w["team_velocities"][others], w["obstacle_positions"],
                             w["obstacle_velocities"])
                assert one.action == int(want[b, i]), (model.suffix, b, i)
            assert [c.action for c in rts[0].act_team(**w)] == want[b].tolist()
    # the index matters: the same observation scored by another agent's network differs
    obs = rts[1].observe_team(**_world(env, 0))
    logits = rts[1].policy(obs.own, obs.entities, obs.entity_count, obs.agent)[0]
    other = rts[1].policy(obs.own, obs.entities, obs.entity_count, (obs.agent + 1) % 3)[0]
    assert not np.allclose(logits, other)
    with pytest.raises(ValueError, match="give each row's agent index"):
        rts[1].policy(obs.own, obs.entities, obs.entity_count)
    with pytest.raises(ValueError, match="offsets give 4 robots: .* separate actors for 3 agents"):
        FormationRuntime(paths.onnx, np.zeros((4, 2)), index=0)


def test_a_json_that_is_not_this_export_s_is_refused(exported: tuple[Path, LearnedPolicy], tmp_path: Path) -> None:
    """An empty or foreign policy.json ran on the env's defaults (K = 16, no masks, the field's walls), and another
    export's policy.json beside a model ran with that export's walls, radii and masks, without a word."""
    model = exported[0]
    offsets = [[1.0, 0.0], [-0.5, 0.87], [-0.5, -0.87]]
    alone = tmp_path / "policy.onnx"
    shutil.copy(model, alone)
    meta = json.loads(model.with_suffix(".json").read_text())
    for bad in ({}, {"format": "something-else", "max_entities": 8}, {**meta, "env": None}):
        (tmp_path / "policy.json").write_text(json.dumps(bad))
        with pytest.raises(ValueError, match=r"policy.json: not the export's JSON \(format"):
            FormationRuntime(alone, offsets)
    other = tmp_path / "other"
    other.mkdir()
    paths = export_actor(random_actor(SPEC, seed=8), other, K, {"env": {"sensing_radius": 6.0}}, check=False)
    written = json.loads(paths.meta.read_text())
    assert set(written["files"]) == {"onnx", "torchscript"}
    # a robot program outside Python reads the inputs' frame and units here: the entities' velocities are absolute
    assert "world frame" in written["inputs"]["own"] and "not the yaw" in written["inputs"]["own"]
    assert "world frame" in written["inputs"]["entities"] and "not relative" in written["inputs"]["entities"]
    shutil.copy(paths.meta, tmp_path / "policy.json")  # another export's JSON beside this model
    with pytest.raises(ValueError, match=r"policy.onnx: not the model policy.json was written for"):
        FormationRuntime(alone, offsets)
    FormationRuntime(paths.onnx, offsets)  # its own model is fine
    FormationRuntime(paths.torchscript, offsets)


def test_team_size_and_rows_are_checked(exported: tuple[Path, LearnedPolicy], tmp_path: Path) -> None:
    """One robot (no formation) was accepted, index=1.5 ran as robot 1, another team size than trained ran silently
    (mode=eval notes it), and rows=[-1] read the last robot but told a separate-actor graph agent -1."""
    model = exported[0]
    with pytest.raises(ValueError, match="a formation needs at least 2"):
        FormationRuntime(model, [[0.0, 0.0]])
    with pytest.raises(ValueError, match=r"index=1.5: give the robot's formation index"):
        FormationRuntime(model, [[1.0, 0.0], [-0.5, 0.87], [-0.5, -0.87]], index=1.5)
    meta = json.loads(model.with_suffix(".json").read_text())
    trained = tmp_path / "trained.json"
    trained.write_text(json.dumps(meta | {"network": {"num_agents": 3}}))
    with pytest.warns(UserWarning, match="offsets give 4 robots; the policy was trained with 3"):
        FormationRuntime(model, [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]], meta_path=trained)
    with pytest.warns(UserWarning, match="max_entities=16: the policy was trained on the 8 nearest"):
        FormationRuntime(model, [[1.0, 0.0], [-0.5, 0.87], [-0.5, -0.87]], max_entities=16)
    rt = FormationRuntime(model, [[1.0, 0.0], [-0.5, 0.87], [-0.5, -0.87]])
    w = {"team_positions": [[1.0, 0.0], [-0.5, 0.87], [-0.5, -0.87]], "team_velocities": np.zeros((3, 2)),
         "goals": np.full((3, 2), 5.0)}
    for rows in ([-1], [3], [0.5]):
        with pytest.raises(ValueError, match=r"rows=.*: expected robot indices in 0..2"):
            rt.observe_team(**w, rows=rows)
    assert rt.observe_team(**w, rows=np.array([2])).agent.tolist() == [2]


def test_the_runtime_reads_the_format_the_export_writes() -> None:
    from formation.export import FORMAT
    from formation.runtime import FORMATS

    assert FORMAT in FORMATS

