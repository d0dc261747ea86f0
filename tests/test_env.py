"""The batched environment on constructed cases: motion, events, reward, observation, spawning, determinism."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from formation import ConfigError, load_env_config, make_env
from formation.env import CAUSES, ENTITY_AGENT, ENTITY_DYNAMIC, ENTITY_STATIC, ENTITY_WALL, FormationEnv
from formation.env.spawn import FAR, fold


def blank(num_envs=1, **kw) -> FormationEnv:
    env = make_env("empty", num_envs=num_envs, seed=0, **kw)
    env.reset()
    return env


def place(env, agents, goals=None, obstacles=(), static=()):
    """Put agents/obstacles at given places in world 0 (all others parked)."""
    env.agent_pos[0] = torch.tensor(agents, dtype=torch.float32)
    env.agent_vel[0] = 0
    if goals is not None:
        env.goal_pos[0] = torch.tensor(goals, dtype=torch.float32)
    env._prev_goal_dist = (env.goal_pos - env.agent_pos).norm(dim=-1)
    env.obs_pos[0] = FAR
    env.obs_vel[0] = 0
    env.obs_active[0] = False
    for j, (p, v) in enumerate(obstacles):
        env.obs_pos[0, j] = torch.tensor(p)
        env.obs_vel[0, j] = torch.tensor(v)
        env.obs_active[0, j] = True
    for j, p in enumerate(static):
        s = env.cfg.max_dynamic + j
        env.obs_pos[0, s] = torch.tensor(p)
        env.obs_active[0, s] = True


def still(env):
    return torch.zeros(env.num_envs, env.num_agents, 2)


TRI = [[-5.0, 0.0], [-6.0, 1.0], [-6.0, -1.0]]


def test_kinematic_integration_and_speed_clip():
    env = blank()
    place(env, TRI)
    cmd = torch.tensor([[[0.6, 0.8], [3.0, 4.0], [0.0, 0.0]]])
    env.step(cmd)
    assert torch.allclose(env.agent_pos[0, 0], torch.tensor([-5.0 + 0.06, 0.08]), atol=1e-6)
    assert torch.allclose(env.agent_pos[0, 1], torch.tensor([-6.0 + 0.06, 1.08]), atol=1e-6)  # clipped to 1 m/s
    assert torch.allclose(env.agent_vel[0, 1], torch.tensor([0.6, 0.8]), atol=1e-6)


def test_discrete_action_table():
    env = blank()
    t = env.action_table
    assert t.shape == (40, 2)
    assert torch.allclose(t[0:8], torch.zeros(8, 2))  # speed level 0
    assert torch.allclose(t[4 * 8 + 0], torch.tensor([1.0, 0.0]))  # 1 m/s at 0 deg
    assert torch.allclose(t[2 * 8 + 2], torch.tensor([0.0, 0.5]), atol=1e-6)  # 0.5 m/s at 90 deg
    assert torch.allclose(t[3 * 8 + 5], 0.75 * torch.tensor([-math.sqrt(0.5), -math.sqrt(0.5)]), atol=1e-6)
    place(env, TRI)
    env.step(torch.tensor([[32, 0, 0]]))
    assert torch.allclose(env.agent_pos[0, 0], torch.tensor([-4.9, 0.0]), atol=1e-6)
    with pytest.raises(ValueError, match="0..39"):
        env.step(torch.tensor([[40, 0, 0]]))


def test_obstacle_reflection_at_bound():
    env = make_env("sparse", num_envs=1, seed=0)
    env.reset()
    place(env, TRI, obstacles=[((9.45, 0.0), (1.0, 0.0))])
    env.step(still(env))
    assert env.obs_pos[0, 0, 0].item() == pytest.approx(9.45)  # 9.55 folded back to 9.45
    assert env.obs_vel[0, 0, 0].item() == pytest.approx(-1.0)
    env.step(still(env))
    assert env.obs_pos[0, 0, 0].item() == pytest.approx(9.35)


def test_fold_matches_stepwise_reflection():
    x0 = torch.tensor([0.0, 5.0, -9.0], dtype=torch.float64)
    v = torch.tensor([1.0, -0.7, 0.9], dtype=torch.float64)
    p, vv = x0.clone(), v.clone()
    for _ in range(500):
        p = p + vv * 0.1
        over, under = p > 9.5, p < -9.5
        p = torch.where(over, 19 - p, torch.where(under, -19 - p, p))
        vv = torch.where(over | under, -vv, vv)
    folded, sign = fold(x0 + v * 50.0, 9.5)
    assert torch.allclose(folded, p, atol=1e-9) and torch.equal(sign * v, vv)


def test_collision_with_agent_obstacle_and_static_cause():
    for obstacles, static, cause in [
        ([], [], "collision_agent"),
        ([((-3.95, 0.0), (0.0, 0.0))], [], "collision_dynamic"),
        ([], [(-3.95, 0.0)], "collision_static"),
    ]:
        env = make_env("dense", num_envs=1, seed=0)
        env.reset()
        agents = [[-5.0, 0.0], [-6.0, 1.0], [-6.0, -1.0]] if cause != "collision_agent" else \
            [[-5.0, 0.0], [-5.0, 1.02], [-6.0, -1.0]]
        place(env, agents, obstacles=obstacles, static=static)
        cmd = still(env)
        if cause == "collision_agent":
            cmd[0, 1] = torch.tensor([0.0, -1.0])  # gap 0.02 closes by 0.1
        else:
            cmd[0, 0] = torch.tensor([1.0, 0.0])  # gap 0.05 closes by 0.1
        _, reward, term, trunc, info = env.step(cmd)
        assert bool(term[0]) and not bool(trunc[0])
        assert CAUSES[int(info["episode"]["cause"][0])] == cause
        assert not bool(info["episode"]["success"][0])
        penalty = 50.0 * 5.0 * (2 if cause == "collision_agent" else 1)
        assert info["reward_terms"]["avoid"][0].item() <= -penalty + 1e-3


def test_no_collision_at_exact_contact_distance_plus_epsilon():
    env = blank()
    place(env, [[-5.0, 0.0], [-5.0, 1.001], [-6.5, -1.0]])
    _, _, term, _, info = env.step(still(env))
    assert not bool(term[0])
    # Both ordered pairs (0,1) and (1,0) sit inside the danger zone near contact: capped at 2.5 each.
    assert info["reward_terms"]["avoid"][0].item() == pytest.approx(-50 * 2 * 2.5, rel=1e-3)


def test_contact_uses_each_body_radius_and_touching_is_not_overlap():
    """The collision distance is agent radius + obstacle radius (0.5 + 0.3 here); bodies that only touch
    (gap exactly 0) do not collide, they pay the capped danger term."""
    for centre, collides in ((0.79, True), (0.81, False)):
        env = make_env("dense", num_envs=1, seed=0, obstacle_radius=0.3)
        env.reset()
        place(env, [[-5.0, 0.0], [-6.0, 1.0], [-6.0, -1.0]], static=[(-5.0 + centre, 0.0)])
        _, _, term, _, info = env.step(still(env))
        assert bool(term[0]) is collides, centre
        if collides:
            assert CAUSES[int(info["episode"]["cause"][0])] == "collision_static"
    env = blank()
    place(env, [[-5.0, 0.0], [-5.0, 1.0], [-6.5, -1.0]])  # centres exactly 1.0 m apart: gap 0
    _, _, term, _, info = env.step(still(env))
    assert not bool(term[0]) and info["reward_terms"]["avoid"][0].item() == pytest.approx(-50 * 2 * 2.5)


def test_out_of_bounds():
    env = blank()
    place(env, [[9.45, 0.0], [8.0, 1.0], [8.0, -1.0]])
    cmd = still(env)
    cmd[0, 0] = torch.tensor([1.0, 0.0])
    _, _, term, _, info = env.step(cmd)
    assert bool(term[0]) and CAUSES[int(info["episode"]["cause"][0])] == "out_of_bounds"


@pytest.mark.parametrize("penalty", [0.0, 5.0])
def test_out_of_bounds_penalty_per_agent_out(penalty):
    """The paper gives no reward for leaving the field (0); the option charges each agent that left."""
    env = blank(out_of_bounds_penalty=penalty)
    place(env, [[9.45, 4.0], [9.45, 0.0], [8.0, -4.0]])  # far apart: no danger terms
    cmd = still(env)
    cmd[0, :2] = torch.tensor([1.0, 0.0])
    _, _, _, _, info = env.step(cmd)
    assert float(info["reward_terms"]["avoid"][0]) == pytest.approx(-env.cfg.reward.avoid_weight * 2 * penalty)


def test_failure_penalty_once_per_episode():
    """The option charges the episode's first failure once, however many agents left; not a later one."""
    plain, charged = blank(), blank(failure_penalty=10.0, terminate_on_collision=False)
    for env in (plain, charged):
        place(env, [[9.45, 4.0], [9.45, 0.0], [8.0, -4.0]])  # far apart: no danger terms
    cmd = still(plain)
    cmd[0, :2] = torch.tensor([1.0, 0.0])
    avoid = [float(env.step(cmd)[4]["reward_terms"]["avoid"][0]) for env in (plain, charged)]
    assert avoid[0] == 0.0 and avoid[1] == pytest.approx(-50.0 * 10.0)
    _, _, term, _, info = charged.step(cmd)  # still out, episode goes on: no second charge
    assert not bool(term[0]) and float(info["reward_terms"]["avoid"][0]) == 0.0


def test_time_penalty_every_step_of_a_running_episode():
    """The option costs time_penalty (r_avoid's units) per step, whatever the agents do; 0 is the paper."""
    plain, timed = blank(), blank(time_penalty=0.08)
    for env in (plain, timed):
        place(env, [[0.0, 4.0], [0.0, 0.0], [0.0, -4.0]])  # far apart and from the edges: no danger terms
    for _ in range(3):
        avoid = [float(env.step(still(env))[4]["reward_terms"]["avoid"][0]) for env in (plain, timed)]
        assert avoid[0] == 0.0 and avoid[1] == pytest.approx(-50.0 * 0.08)
    for bad in (-1.0, math.nan):
        with pytest.raises(ConfigError, match=rf"reward.time_penalty={bad}: must be a finite number"):
            blank(time_penalty=bad)
    # a run folder's config from before the option (no time_penalty key) still builds, as the paper's reward
    from omegaconf import OmegaConf

    from formation import build_env_config, group_file
    old = OmegaConf.load(group_file("reward", "paper"))
    del old["time_penalty"]
    args = [OmegaConf.load(group_file(g, n)) for g, n in (("env", "default"), ("scenario", "empty"))]
    assert build_env_config(*args, old).reward.time_penalty == 0.0
    assert build_env_config(*args, old, time_penalty=0.1).reward.time_penalty == 0.1  # an override still applies
    del old["goal_bonus"]
    with pytest.raises(ConfigError, match=r"reward: missing key\(s\) \['goal_bonus'\]"):
        build_env_config(*args, old)


def test_wall_danger_treats_the_edge_as_a_body():
    """0.3 m from the x edge (danger zone 0.5 m) the term is r_danger(0.3); in a corner both edges count."""
    from formation.env.geometry import danger_penalty

    def avoid(env):
        place(env, [[9.2, 0.0], [9.2, 9.2], [0.0, -4.0]])  # agent 0 by one edge, agent 1 in a corner, 2 clear
        return float(env.step(still(env))[4]["reward_terms"]["avoid"][0])

    r = float(danger_penalty(torch.tensor(0.3), 0.5, 0.5, 0.5, 2.5))
    assert r == pytest.approx(0.5 * (1 / math.expm1(0.6) - 1 / math.expm1(1.0)), rel=1e-5)
    assert avoid(blank()) == 0.0
    assert avoid(blank(wall_danger=2.0)) == pytest.approx(-50.0 * 2.0 * 3 * r, rel=1e-4)


def test_goal_reaching_success_time_and_bonus_once():
    env = blank()
    goals = [[-4.5, 0.0], [-5.5, 1.0], [-5.5, -1.0]]
    place(env, TRI, goals=goals)
    cmd = still(env)
    cmd[0, :] = torch.tensor([1.0, 0.0])
    rewards, bonus = [], []
    for _ in range(3):
        _, r, term, _, info = env.step(cmd)
        rewards.append(r[0].item())
        bonus.append(info["reward_terms"]["goal"][0].item())
        if term[0]:
            break
    # 0.5 m at 1 m/s: within 0.25 m after 3 steps (0.2 m left).
    assert len(rewards) == 3 and bool(info["episode"]["success"][0])
    assert info["episode"]["time_s"][0].item() == pytest.approx(0.3)
    assert bonus == [0.0, 0.0, 80.0 * 5.0]
    # Progress reward: three agents each 0.1 m closer per step, weight 80.
    assert info["reward_terms"]["nav"][0].item() == pytest.approx(80 * 0.3, rel=1e-4)


def test_progress_reward_sign():
    env = blank()
    place(env, TRI, goals=[[0.0, 0.0], [-1.0, 1.0], [-1.0, -1.0]])
    away = still(env)
    away[0, :] = torch.tensor([-1.0, 0.0])
    _, _, _, _, info = env.step(away)
    assert info["reward_terms"]["nav"][0].item() == pytest.approx(-80 * 0.3, rel=1e-4)


def test_timeout_truncates():
    env = make_env("empty", num_envs=2, seed=0, max_steps=5)
    env.reset()
    for _ in range(5):
        _, _, term, trunc, info = env.step(torch.zeros(2, 3, 2))
    assert trunc.all() and not term.any()
    assert [CAUSES[int(c)] for c in info["episode"]["cause"]] == ["timeout", "timeout"]
    assert env.step_count.tolist() == [0, 0]  # auto-reset in the same step


def test_continue_after_collision_mode():
    env = make_env("empty", num_envs=1, seed=0, terminate_on_collision=False)
    env.reset()
    place(env, [[-5.0, 0.0], [-5.0, 0.9], [-6.5, -1.0]])  # overlapping from the start
    _, _, term, _, info = env.step(still(env))
    assert not bool(term[0]) and "episode" not in info


def test_observation_frame_order_padding_and_kinds():
    env = make_env("sparse", num_envs=1, seed=0)
    env.reset()
    place(env, [[0.0, 0.0], [-1.0, 1.0], [-1.0, -1.0]],
          obstacles=[((3.0, 0.0), (0.5, -0.5)), ((0.0, 2.5), (0.0, 0.0)), ((5.9, 0.0), (0.0, 0.0)),
                     ((7.0, 0.0), (0.0, 0.0))],
          static=[(0.0, -4.0)])
    env.agent_vel[0, 0] = torch.tensor([0.0, 1.0])
    obs = env._observe()
    ent, cnt, kind = obs["entities"][0, 0], obs["entity_count"][0, 0].item(), obs["entity_kind"][0, 0]
    # Agent 0 at the origin senses: 2 agents (1.41 m), obstacles at 3.0, 2.5, 5.9 (7.0 is beyond 6 m),
    # the static one at 4.0; walls are 9.5 m away (out of range).
    assert cnt == 6
    d = ent[:cnt, :2].norm(dim=-1)
    assert (d[1:] <= d[:-1] + 1e-6).all()  # far to near
    assert torch.allclose(ent[0, :2], torch.tensor([5.9, 0.0]))  # farthest first
    assert torch.allclose(ent[cnt:], torch.zeros(16 - cnt, 4))  # right-padded with zeros
    assert (kind[cnt:] == 0).all()
    i_obs = ((ent[:cnt, :2] - torch.tensor([3.0, 0.0])).norm(dim=-1) < 1e-6).nonzero().item()
    assert torch.allclose(ent[i_obs, 2:], torch.tensor([0.5, -0.5]))  # obstacle velocity in world frame
    assert kind[i_obs] == ENTITY_DYNAMIC
    assert sorted(kind[:cnt].tolist()) == sorted([ENTITY_AGENT] * 2 + [ENTITY_DYNAMIC] * 3 + [ENTITY_STATIC])
    # Own part: goal relative, speed, heading of the velocity, consensus velocity.
    own = obs["own"][0, 0]
    assert torch.allclose(own[:2], env.goal_pos[0, 0] - env.agent_pos[0, 0])
    assert own[2].item() == pytest.approx(1.0) and own[3].item() == pytest.approx(math.pi / 2)


def test_wall_points_and_entity_cap():
    env = make_env("extreme", num_envs=1, seed=0)
    env.reset()
    place(env, [[8.0, 8.5], [6.0, 8.5], [7.0, 7.0]])
    obs = env._observe()
    kinds, ent, cnt = obs["entity_kind"][0, 0], obs["entities"][0, 0], obs["entity_count"][0, 0].item()
    walls = ent[:cnt][kinds[:cnt] == ENTITY_WALL]
    assert {tuple(w[:2].tolist()) for w in walls} == {(1.5, 0.0), (0.0, 1.0)}  # right wall and top wall
    env.obs_active[0] = True
    env.obs_pos[0] = torch.tensor([8.0, 8.5]) + torch.randn(env.cfg.max_obstacles, 2) * 1.5
    obs = env._observe()
    assert obs["entity_count"].max().item() <= 16


def test_spawn_rules_hold():
    cfg = load_env_config("dense")
    env = FormationEnv(cfg, num_envs=200, seed=3)
    env.reset()
    slots_s = env.agent_pos
    goals = env.goal_pos
    cen_s, cen_g = slots_s.mean(1), goals.mean(1)
    assert torch.allclose((cen_g - cen_s).norm(dim=-1), torch.full((200,), 12.0), atol=1e-4)
    assert (cen_s.abs() <= 7.5 + 1e-5).all() and (cen_g.abs() <= 7.5 + 1e-5).all()
    # Agent 0's vertex points at the goal.
    u = (cen_g - cen_s) / 12
    d0 = slots_s[:, 0] - cen_s
    assert torch.allclose((d0 * u).sum(-1), d0.norm(dim=-1), atol=1e-4)
    dyn = slice(0, cfg.max_dynamic)
    sta = slice(cfg.max_dynamic, cfg.max_obstacles)
    assert env.obs_active[:, dyn].sum(1).eq(15).all() and env.obs_active[:, sta].sum(1).eq(4).all()
    op = env.obs_pos
    d_start = (op[:, :, None] - slots_s[:, None]).norm(dim=-1).min(-1).values
    d_goal = (op[:, :, None] - goals[:, None]).norm(dim=-1).min(-1).values
    assert (d_start[:, dyn] >= 2.0 - 1e-4).all() and (d_goal[:, dyn] >= 1.5 - 1e-4).all()
    assert (d_start[:, sta] >= 2.0 - 1e-4).all() and (d_goal[:, sta] >= 2.0 - 1e-4).all()
    dd = (op[:, :, None] - op[:, None]).norm(dim=-1) + torch.eye(19) * 100
    assert dd.min() >= 1.0 - 1e-4
    assert dd[:, sta, sta].min() >= 2.5 - 1e-4
    speed = env.obs_vel[:, dyn].norm(dim=-1)
    assert speed.max() <= 1.0 + 1e-5 and (env.obs_vel[:, sta] == 0).all()
    assert (op[:, dyn].abs() <= 9.5 + 1e-5).all()


def test_dynamic_obstacles_cross_the_corridor():
    """Run the obstacles forward: each passes within lateral 1 m of the nominal path near its crossing time."""
    env = make_env("sparse", num_envs=64, seed=5)
    env.reset()
    cen_s = env.agent_pos.mean(1)
    u = (env.goal_pos.mean(1) - cen_s) / 12
    n = torch.stack([-u[:, 1], u[:, 0]], -1)
    best = torch.full((64, env.cfg.max_dynamic), math.inf)
    p, v = env.obs_pos[:, :5].clone(), env.obs_vel[:, :5].clone()
    for t in range(1, 141):  # up to 14 s: crossing times lie in 12*[0.1, 0.9] +- 2 s
        p = p + v * 0.1
        over, under = p > 9.5, p < -9.5
        p = torch.where(over, 19 - p, torch.where(under, -19 - p, p))
        v = torch.where(over | under, -v, v)
        rel = p - cen_s[:, None]
        along, lat = (rel * u[:, None]).sum(-1), (rel * n[:, None]).sum(-1)
        nominal = min(t * 0.1, 12.0)
        close = (lat.abs() <= 1.0 + 1e-3) & ((along - nominal).abs() <= 2.0 + 0.05 * 12)
        best = torch.where(close, torch.zeros_like(best[:, :5]), best[:, :5]) if best.shape[1] == 5 else best
        best = best[:, :5]
    assert (best == 0).float().mean() > 0.95


def test_same_seed_same_episodes_on_any_batch_size():
    a = make_env("dense", num_envs=4, seed=11)
    b = make_env("dense", num_envs=16, seed=11)
    a.reset()
    b.reset()
    for name in ("agent_pos", "goal_pos", "obs_pos", "obs_vel", "obs_active"):
        assert torch.equal(getattr(a, name), getattr(b, name)[:4]), name
    c = make_env("dense", num_envs=4, seed=12)
    c.reset()
    assert not torch.equal(a.agent_pos, c.agent_pos)
    # Episode ids given explicitly reproduce the same worlds.
    a.reset(options={"episode_ids": torch.tensor([9, 10, 11, 12])})
    assert torch.equal(a.agent_pos, b.agent_pos[9:13])
    # Rollouts are deterministic too.
    torch.manual_seed(0)
    acts = torch.randint(0, 40, (50, 16, 3))
    outs = []
    for _ in range(2):
        b.reset(seed=11)
        rs = torch.stack([b.step(acts[t])[1] for t in range(50)])
        outs.append(rs)
    assert torch.equal(outs[0], outs[1])


def test_auto_reset_assigns_fresh_episode_ids_and_final_obs():
    env = make_env("dense", num_envs=8, seed=0)
    env.reset()
    seen = set(range(8))
    for _ in range(100):
        _, _, _, _, info = env.step(torch.randint(0, 40, (8, 3)))
        if info["done"].any():
            new = env.episode_id[info["done"]].tolist()
            assert not (set(new) & seen)
            seen |= set(new)
            assert info["final_obs"]["own"].shape[0] == int(info["done"].sum())
    assert len(seen) > 8


def test_final_obs_is_the_observation_of_the_final_state():
    env = make_env("dense", num_envs=16, seed=0, obs_noise_pos=0.05, obs_noise_vel=0.05)
    env.reset()
    checked = 0
    for _ in range(150):
        before = {name: getattr(env, name).clone() for name in env._STATE}
        obs, _, _, _, info = env.step(torch.randint(0, 40, (16, 3)))
        if not info["done"].any():
            continue
        idx = info["final_state"]["index"]
        state = {name: getattr(env, name) for name in env._STATE}
        # the last state of a finished world: one step on from `before`, with the old episode id and count
        final = {"agent_pos": info["final_state"]["agent_pos"], "agent_vel": info["final_state"]["agent_vel"],
                 "obs_pos": info["final_state"]["obs_pos"], "obs_vel": info["final_state"]["obs_vel"],
                 "goal_pos": before["goal_pos"][idx], "offsets": before["offsets"][idx],
                 "episode_id": before["episode_id"][idx], "step_count": before["step_count"][idx] + 1}
        expect = env._observe(**final)
        for k in expect:
            assert torch.equal(info["final_obs"][k], expect[k]), k
        fresh = env._observe(**{name: state[name][idx] for name in env._STATE})
        assert torch.equal(obs["entities"][idx], fresh["entities"]) and (state["step_count"][idx] == 0).all()
        checked += 1
    assert checked > 3


def test_spawn_pool_and_candidate_chunks_do_not_change_episodes(monkeypatch):
    """The pool (episodes spawned ahead) and testing the first candidates first only change the cost."""
    import formation.env.spawn as spawn_module

    def run(**kw):
        env = make_env("dense", num_envs=7, seed=5, **kw)
        obs, _ = env.reset()
        g = torch.Generator().manual_seed(1)
        out, ids = [obs["entities"]], []
        for _ in range(150):
            obs, r, _, _, info = env.step(torch.randint(0, 40, (7, 3), generator=g))
            out += [obs["entities"], r]
            if "episode" in info:
                ids.append(info["episode"]["episode_id"][info["done"]])
        return out, torch.cat(ids)

    pooled, pooled_ids = run()
    direct, direct_ids = run(spawn_pool=0)
    monkeypatch.setattr(spawn_module, "FIRST_CHUNK", 10**6)  # test all candidates of a round at once
    whole, whole_ids = run(spawn_pool=0)
    assert pooled_ids.numel() > 7
    assert torch.equal(pooled_ids, direct_ids) and torch.equal(pooled_ids, whole_ids)
    assert all(torch.equal(a, b) and torch.equal(a, c) for a, b, c in zip(pooled, direct, whole, strict=True))


def test_uniform_at_is_uniform_at_those_positions():
    from formation.env.rng import uniform, uniform_at

    ep = torch.tensor([0, 3, 2**40 + 1])
    full = uniform(9, ep, 17, 50)
    index = torch.tensor([49, 0, 7, 7])
    assert torch.equal(uniform_at(9, ep, 17, index), full[:, index])
    assert 0 < full.min() and full.max() < 1


def test_formation_term_in_the_env_is_the_hand_computed_error_and_invariant():
    """The env's formation term is -a3 times the Laplacian error of the agents' positions: the right triangle of
    test_geometry (error 0.08923), scaled up 3 times, then rotated and scaled again (the same error)."""
    base = torch.tensor([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]])
    expected = 4 * (0.5 - 1 / math.sqrt(6)) ** 2 + 2 * (2 / 3 - 0.5) ** 2
    c, s = math.cos(1.1), math.sin(1.1)
    turned = 0.8 * base @ torch.tensor([[c, -s], [s, c]]).T
    for points in (base + torch.tensor([-5.0, -1.0]), turned + torch.tensor([-3.0, -2.0])):
        env = blank()
        place(env, points.tolist())
        _, _, term, _, info = env.step(still(env))
        assert not bool(term[0])
        assert info["reward_terms"]["formation"][0].item() == pytest.approx(-30.0 * expected, rel=1e-5)
        assert info["reward_terms"]["avoid"][0].item() == 0.0  # gaps of 1.4 m and more: no danger term


def test_danger_term_uses_its_own_settings():
    """reward.danger_distance / danger_b / danger_c each enter the danger term where SPEC 6 puts them: a pair at
    a 0.3 m gap with delta = 0.8, b = 1, c = 0.25 costs b (1/(e^(g/c) - 1) - 1/(e^(delta/c) - 1)) per ordered pair."""
    env = blank(danger_distance=0.8, danger_b=1.0, danger_c=0.25)
    place(env, [[-5.0, 0.0], [-5.0, 1.3], [-7.0, -1.0]])  # 0.5 m bodies 1.3 m apart: gap 0.3; the third 2+ m away
    _, _, _, _, info = env.step(still(env))
    per_pair = 1.0 * (1 / math.expm1(0.3 / 0.25) - 1 / math.expm1(0.8 / 0.25))
    assert per_pair == pytest.approx(0.38852, abs=1e-5)
    assert info["reward_terms"]["avoid"][0].item() == pytest.approx(-50.0 * 2 * per_pair, rel=1e-5)


def test_a_collision_on_the_step_that_reaches_the_goal_is_a_collision():
    """All agents within the goal tolerance while one overlaps a static obstacle: the episode fails by the
    collision; no success and no goal bonus."""
    env = make_env("dense", num_envs=1, seed=0)
    env.reset()
    goals = [[-5.0, 0.0], [-6.0, 1.0], [-6.0, -1.0]]
    place(env, [[-5.05, 0.0], [-6.0, 1.05], [-6.0, -1.0]], goals=goals, static=[(-4.6, 0.0)])  # 0.45 m: overlap
    _, _, term, _, info = env.step(still(env))
    assert bool(term[0]) and CAUSES[int(info["episode"]["cause"][0])] == "collision_static"
    assert not bool(info["episode"]["success"][0]) and info["reward_terms"]["goal"][0].item() == 0.0


def test_reward_terms_sum_to_reward():
    env = make_env("dense", num_envs=32, seed=0)
    env.reset()
    for _ in range(20):
        _, r, _, _, info = env.step(torch.randint(0, 40, (32, 3)))
        total = sum(info["reward_terms"].values())
        assert torch.allclose(total, r, atol=1e-3)


def test_per_world_obstacle_counts_curriculum():
    env = make_env("dense", num_envs=4, seed=0)
    env.set_obstacle_counts(torch.tensor([0, 2, 7, 15]), torch.tensor([0, 1, 2, 4]))
    env.reset()
    assert env.obs_active[:, :15].sum(1).tolist() == [0, 2, 7, 15]
    assert env.obs_active[:, 15:].sum(1).tolist() == [0, 1, 2, 4]
    with pytest.raises(ConfigError, match="obstacle counts"):
        env.set_obstacle_counts(16, 0)


def test_pentagon_five_agents():
    env = make_env("sparse", num_envs=3, seed=0, num_agents=5)
    obs, _ = env.reset()
    assert obs["own"].shape == (3, 5, 6) and obs["state"].shape == (3, 5 * (6 + 64))
    side = (env.offsets[:, 0] - env.offsets[:, 1]).norm(dim=-1)
    assert torch.allclose(side, torch.full((3,), 2.0), atol=1e-5)
    for _ in range(10):
        env.step(torch.randint(0, 40, (3, 5)))


def test_custom_offsets_must_match_agents():
    with pytest.raises(ConfigError, match="offsets has 2 entries but env.num_agents=3"):
        make_env("sparse", num_envs=1, formation={"shape": "offsets", "offsets": [[0, 0], [2, 0]]})


@pytest.mark.parametrize("kw, msg", [
    ({"num_dynamic": -1}, "num_dynamic=-1"),
    ({"num_agents": 1}, "num_agents=1"),
    ({"sensing_radius": 0.0}, "sensing_radius"),
    ({"nonsense": 3}, "unknown override 'nonsense'"),
    ({"num_dynamic": 20, "max_dynamic": 15}, "exceed capacity"),
    ({"formation": {"shape": "regular_polygon", "side": 4.0}}, "a start or goal slot can lie outside env.bound"),
])
def test_bad_config_fails_with_one_line(kw, msg):
    with pytest.raises(ConfigError, match=msg) as err:
        make_env("dense", num_envs=1, **kw)
    assert "\n" not in str(err.value)


def test_crowded_scenario_cannot_be_placed():
    # more than the corridor's area holds: refused before any spawning (test_env_config)
    with pytest.raises(ConfigError, match="scenario.num_static=40: at most 14 static obstacles"):
        make_env("dense", num_envs=4, num_static=40, max_static=40).reset()
    # within that bound, but no place is clear of the formation's slots: the spawner gives up, naming the count
    with pytest.raises(ConfigError, match="cannot place 4 static obstacles without overlap"):
        make_env("dense", num_envs=4, static_clear_slot=30.0).reset()


def test_unknown_scenario():
    with pytest.raises(ConfigError, match="unknown scenario 'nope'"):
        make_env("nope")


def test_gymnasium_vector_conventions():
    env = make_env("sparse", num_envs=3, seed=0)
    assert isinstance(env, gym.vector.VectorEnv)
    obs, info = env.reset(seed=1)
    assert isinstance(info, dict) and set(obs) == set(env.single_observation_space.spaces)
    for key, space in env.observation_space.spaces.items():
        assert tuple(obs[key].shape) == space.shape, key
    out = env.step(torch.as_tensor(env.action_space.sample()))
    assert len(out) == 5 and out[1].shape == (3,)


def test_pettingzoo_parallel_api():
    from pettingzoo.test import parallel_api_test

    from formation.env.pettingzoo_env import FormationParallelEnv

    parallel_api_test(FormationParallelEnv(load_env_config("sparse")), num_cycles=200)
    env = FormationParallelEnv(load_env_config("sparse"))
    with pytest.raises(RuntimeError, match=r"call reset\(\) first"):  # a bare KeyError before
        env.step({})
    env.reset(seed=0)
    agents = list(env.agents)
    for bad, message in (({a: 3 for a in agents[:-1]}, "missing"),  # it moved the forgotten agent by action 0
                         ({**{a: 3 for a in agents}, "robot_9": 1}, "unknown"),
                         ({**{a: 3 for a in agents}, agents[0]: 2.7}, "one whole action index")):  # it took 2
        with pytest.raises(ValueError, match=message):
            env.step(bad)
    env.step({a: np.int64(3) for a in agents})  # numpy integers, as action_space(a).sample() gives


def test_action_delay_executes_commands_k_steps_late():
    env = make_env("empty", num_envs=1, seed=0, action_delay=2)
    env.reset()
    p0 = env.agent_pos.clone()
    moved = []
    for _ in range(3):
        env.step(torch.full((1, 3), 32))  # 1 m/s along +x
        moved.append(round((env.agent_pos - p0)[0, 0, 0].item(), 4))
    assert moved == [0.0, 0.0, 0.1]


def test_observation_noise_is_seeded_per_episode_and_off_by_default():
    a = make_env("dense", num_envs=16, seed=0, obs_noise_pos=0.1, obs_noise_vel=0.1)
    b = make_env("dense", num_envs=8, seed=0, obs_noise_pos=0.1, obs_noise_vel=0.1)
    clean = make_env("dense", num_envs=16, seed=0)
    oa, ob, oc = a.reset()[0], b.reset()[0], clean.reset()[0]
    assert torch.equal(oa["entities"][:8], ob["entities"])  # noise does not depend on the batch size
    diff = oa["entities"] - oc["entities"]
    valid = torch.arange(16) < oc["entity_count"].unsqueeze(-1)
    assert diff[~valid].abs().max() == 0  # padding stays zero
    # the noise's scale, on positions and on velocities (a few thousand draws each: the window is about +-5 sigma)
    assert 0.09 < diff[valid][:, :2].std().item() < 0.11 and 0.09 < diff[valid][:, 2:].std().item() < 0.11
    goal_noise = (oa["own"] - oc["own"])[..., :2]  # the own goal vector takes position noise too
    assert 0.08 < goal_noise.std().item() < 0.12
    # off by default: the clean observation is the geometry itself
    assert clean.cfg.obs_noise_pos == 0 and clean.cfg.obs_noise_vel == 0
    assert torch.equal(oc["own"][..., :2], clean.goal_pos - clean.agent_pos)


def test_mecanum_dynamics_tracks_commands():
    env = make_env("empty", num_envs=2, seed=0, dynamics="mecanum")
    env.reset()
    cmd = torch.zeros(2, 3, 2)
    cmd[..., 0] = 0.5
    for _ in range(10):
        env.step(cmd)
    assert torch.allclose(env.agent_vel[..., 0], torch.full((2, 3), 0.5), atol=0.02)


def test_episodes_that_go_on_after_a_failure_are_booked_by_their_first_one() -> None:
    """terminate_on_collision=false: the outcome is the first failure, as the terminating default books it (the
    same trajectory up to it), not the timeout the episode ends with (it reported 0 % collisions, 100 % timeouts)."""
    from formation.baselines.straight import StraightPolicy
    from formation.evaluate import evaluate

    booked = {}
    for stop in (True, False):
        cfg = load_env_config("sparse", terminate_on_collision=stop)
        policy = StraightPolicy(cfg.max_speed, 1.0, 1.0)
        booked[stop] = evaluate(policy, cfg, episodes=6, seed=0, num_envs=6, progress=False).episodes
    cols = ["cause", "collision", "out_of_bounds", "timeout", "success"]
    assert booked[True][cols].equals(booked[False][cols])
    assert booked[False]["collision"].all() and not booked[False]["timeout"].any()


def test_bad_actions_and_ids_fail_clearly() -> None:
    env = make_env("sparse", num_envs=2, seed=0)
    with pytest.raises(RuntimeError, match=r"call reset\(\) before step"):  # it stepped all agents at the origin
        env.step(torch.zeros(2, 3, dtype=torch.long))
    env.reset()
    for bad in (float("nan"), float("inf")):  # NaN made every later position NaN, booked as a timeout
        with pytest.raises(ValueError, match="velocity actions must be finite"):
            env.step(torch.full((2, 3, 2), bad))
    with pytest.raises(ValueError, match="got bool"):
        env.step(torch.zeros(2, 3, dtype=torch.bool))
    for ids in ([7], [0.5, 1.0], [-1, 0]):  # broadcast, truncated, or accepted before
        with pytest.raises(ValueError, match=r"episode_ids'\] must be 2 whole numbers >= 0"):
            env.reset(options={"episode_ids": ids})
    # gymnasium-style actions (numpy, any integer type) step as the same tensor would
    sample = env.action_space.sample()
    twin = make_env("sparse", num_envs=2, seed=0)
    env.reset(), twin.reset()
    a, b = env.step(sample)[0], twin.step(torch.as_tensor(sample, dtype=torch.int64))[0]
    assert all(torch.equal(a[k], b[k]) for k in a)
    env.step(torch.zeros(2, 3, dtype=torch.int8))
    env.step(np.full((2, 3), 3, dtype=np.uint32))  # aminmax has no uint32 kernel: converted first
