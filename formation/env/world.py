"""FormationEnv: B parallel worlds of N agents and up to M disc obstacles, all in torch (SPEC sections 1-6).

Read top to bottom: spawning (reset), motion (step), events, reward, metrics, observation. Worlds finished
in a step are reset in the same step (gymnasium's SAME_STEP autoreset); their last observation is in
info["final_obs"] and their episode metrics in info["episode"].
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv

from formation.env.config import ConfigError, EnvConfig
from formation.env.geometry import (
    clip_norm,
    consensus_velocity,
    distance_error,
    formation_error,
    normalized_laplacian,
    pair_penalty,
)
from formation.env.spawn import FAR, spawn

# Episode outcome codes, in the order used by info["episode"]["cause"].
CAUSES = ("success", "collision_agent", "collision_dynamic", "collision_static", "out_of_bounds", "timeout")
ENTITY_PAD, ENTITY_AGENT, ENTITY_DYNAMIC, ENTITY_STATIC, ENTITY_WALL = 0, 1, 2, 3, 4
OWN_DIM, ENTITY_DIM = 6, 4


class FormationEnv(VectorEnv):
    """Batched formation-keeping world. Tensors in, tensors out; see docs/CONTRACTS.md for shapes."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, cfg: EnvConfig, num_envs: int, seed: int = 0, device: str | torch.device = "cpu"):
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ConfigError(f"num_envs={num_envs!r}: must be an integer >= 1")
        self.cfg = cfg
        self.num_envs = num_envs
        self.num_agents = cfg.num_agents
        self.max_entities = cfg.max_entities
        self.device = torch.device(device)
        self.seed = int(seed)
        B, N, M, dev = num_envs, cfg.num_agents, cfg.max_obstacles, self.device
        f32 = torch.float32

        # Action table: index = speed_idx * num_directions + direction_idx.
        speeds = torch.tensor(cfg.speed_levels, dtype=torch.float64)
        ang = torch.arange(cfg.num_directions, dtype=torch.float64) * (2 * math.pi / cfg.num_directions)
        dirs = torch.stack([ang.cos(), ang.sin()], -1)
        self.action_table = (speeds[:, None, None] * dirs[None]).reshape(-1, 2).to(dev, f32)
        self.desired_laplacian = normalized_laplacian(cfg.offsets_tensor()).to(dev, f32)
        self.obs_static = torch.zeros(B, M, dtype=torch.bool, device=dev)
        self.obs_static[:, cfg.max_dynamic:] = True
        # Entity kinds in the order the observation concatenates them: agents, obstacles, walls.
        self._kinds = torch.cat([
            torch.full((N,), ENTITY_AGENT), torch.full((cfg.max_dynamic,), ENTITY_DYNAMIC),
            torch.full((cfg.max_static,), ENTITY_STATIC), torch.full((4 if cfg.sense_walls else 0,), ENTITY_WALL),
        ]).to(dev)
        self._not_self = ~torch.eye(N, dtype=torch.bool, device=dev)
        # Column masks of the [B, N, N + M] gap tensor: self, dynamic-obstacle and static-obstacle columns.
        self._self_col = torch.cat([~self._not_self, torch.zeros(N, M, dtype=torch.bool, device=dev)], -1)
        kinds = torch.cat([torch.zeros(N, dtype=torch.long), torch.ones(cfg.max_dynamic, dtype=torch.long),
                           torch.full((cfg.max_static,), 2, dtype=torch.long)]).to(dev)
        self._dyn_col, self._sta_col = kinds == 1, kinds == 2

        # World state.
        self.agent_pos = torch.zeros(B, N, 2, dtype=f32, device=dev)
        self.agent_vel = torch.zeros_like(self.agent_pos)
        self.goal_pos = torch.zeros_like(self.agent_pos)
        self.offsets = torch.zeros_like(self.agent_pos)
        self.obs_pos = torch.full((B, M, 2), FAR, dtype=f32, device=dev)
        self.obs_vel = torch.zeros(B, M, 2, dtype=f32, device=dev)
        self.obs_active = torch.zeros(B, M, dtype=torch.bool, device=dev)
        self.step_count = torch.zeros(B, dtype=torch.int64, device=dev)
        self.episode_id = torch.zeros(B, dtype=torch.int64, device=dev)
        self._next_episode = 0
        self._prev_goal_dist = torch.zeros(B, N, dtype=f32, device=dev)
        self._collided = torch.zeros(B, dtype=torch.bool, device=dev)
        self._acc_f = torch.zeros(B, dtype=f32, device=dev)
        self._acc_derr = torch.zeros(B, dtype=f32, device=dev)
        self._acc_path = torch.zeros(B, dtype=f32, device=dev)
        self._min_sep = torch.zeros(B, dtype=f32, device=dev)
        # Per-world obstacle counts used at each world's next reset (a curriculum changes them).
        self.num_dynamic = torch.full((B,), cfg.num_dynamic, dtype=torch.int64, device=dev)
        self.num_static = torch.full((B,), cfg.num_static, dtype=torch.int64, device=dev)
        # Optional robot model between command and motion: .reset(mask), .step(cmd_vel, dt) -> velocity.
        self.dynamics = None
        if cfg.dynamics == "mecanum":
            from formation.robot import MecanumDynamics

            self.dynamics = MecanumDynamics(cfg.robot, num_envs=B, num_agents=N, device=dev)
        # Decision delay: commands wait in a queue of length action_delay (zeros at episode start).
        self._cmd_queue = torch.zeros(cfg.action_delay, B, N, 2, dtype=f32, device=dev)

        K = cfg.max_entities
        box = lambda *shape: gym.spaces.Box(-np.inf, np.inf, shape=shape, dtype=np.float32)  # noqa: E731
        self.single_observation_space = gym.spaces.Dict({
            "own": box(N, OWN_DIM), "entities": box(N, K, ENTITY_DIM),
            "entity_count": gym.spaces.Box(0, K, shape=(N,), dtype=np.int64),
            "entity_kind": gym.spaces.Box(0, 4, shape=(N, K), dtype=np.int64),
            "state": box(N * (OWN_DIM + ENTITY_DIM * K)),
        })
        self.single_action_space = gym.spaces.MultiDiscrete([cfg.num_actions] * N)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, B)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, B)
        self._obs: dict[str, torch.Tensor] | None = None

    # ------------------------------------------------------------------ reset
    def set_obstacle_counts(self, num_dynamic: int | torch.Tensor, num_static: int | torch.Tensor) -> None:
        """Obstacle counts per world, applied at each world's next reset (capacity is fixed at build)."""
        nd = torch.as_tensor(num_dynamic, dtype=torch.int64, device=self.device).expand(self.num_envs).clone()
        ns = torch.as_tensor(num_static, dtype=torch.int64, device=self.device).expand(self.num_envs).clone()
        if (nd < 0).any() or (nd > self.cfg.max_dynamic).any() or (ns < 0).any() or (ns > self.cfg.max_static).any():
            raise ConfigError(f"obstacle counts must lie in 0..{self.cfg.max_dynamic} dynamic and "
                              f"0..{self.cfg.max_static} static (got up to {int(nd.max())} and {int(ns.max())})")
        self.num_dynamic, self.num_static = nd, ns

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Start episodes 0..B-1 of `seed` (or `options["episode_ids"]`, a [B] tensor) in every world."""
        if seed is not None:
            self.seed = int(seed)
        ids = (options or {}).get("episode_ids")
        ids = torch.arange(self.num_envs, device=self.device) if ids is None else torch.as_tensor(
            ids, dtype=torch.int64, device=self.device)
        self._next_episode = int(ids.max()) + 1
        self._reset_worlds(torch.arange(self.num_envs, device=self.device), ids)
        self._obs = self._observe()
        return self._obs, {}

    def _reset_worlds(self, idx: torch.Tensor, episode_ids: torch.Tensor) -> None:
        ep = spawn(self.cfg, self.seed, episode_ids, self.num_dynamic[idx], self.num_static[idx])
        f32 = torch.float32
        self.agent_pos[idx] = ep.start_pos.to(f32)
        self.agent_vel[idx] = 0.0
        self.goal_pos[idx] = ep.goal_pos.to(f32)
        self.offsets[idx] = ep.offsets.to(f32)
        self.obs_pos[idx] = ep.obs_pos.to(f32)
        self.obs_vel[idx] = ep.obs_vel.to(f32)
        self.obs_active[idx] = ep.obs_active
        self.step_count[idx] = 0
        self.episode_id[idx] = episode_ids
        self._prev_goal_dist[idx] = (self.goal_pos[idx] - self.agent_pos[idx]).norm(dim=-1)
        self._collided[idx] = False
        self._acc_f[idx] = 0.0
        self._acc_derr[idx] = 0.0
        self._acc_path[idx] = 0.0
        self._min_sep[idx] = math.inf
        self._cmd_queue[:, idx] = 0.0
        if self.dynamics is not None:
            mask = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
            mask[idx] = True
            self.dynamics.reset(mask)

    # ------------------------------------------------------------------ step
    def velocity_command(self, actions: torch.Tensor) -> torch.Tensor:
        """Discrete indices [B, N] or continuous velocities [B, N, 2] -> clipped velocities [B, N, 2]."""
        if actions.dtype in (torch.int64, torch.int32, torch.int16, torch.uint8):
            if actions.shape != (self.num_envs, self.num_agents):
                raise ValueError(f"discrete actions must have shape {(self.num_envs, self.num_agents)}, "
                                 f"got {tuple(actions.shape)}")
            if (actions < 0).any() or (actions >= self.cfg.num_actions).any():
                raise ValueError(f"action indices must lie in 0..{self.cfg.num_actions - 1}")
            return self.action_table[actions.long()]
        if actions.shape != (self.num_envs, self.num_agents, 2):
            raise ValueError(f"velocity actions must have shape {(self.num_envs, self.num_agents, 2)}, "
                             f"got {tuple(actions.shape)}")
        return clip_norm(actions.to(self.agent_pos.dtype), self.cfg.max_speed)

    def step(self, actions: torch.Tensor) -> tuple[dict, torch.Tensor, torch.Tensor, torch.Tensor, dict]:
        cfg, rw = self.cfg, self.cfg.reward
        N = self.num_agents
        cmd = self.velocity_command(actions)
        if cfg.action_delay:
            self._cmd_queue = torch.cat([self._cmd_queue, cmd.unsqueeze(0)])
            cmd, self._cmd_queue = self._cmd_queue[0], self._cmd_queue[1:]
        vel = cmd if self.dynamics is None else self.dynamics.step(cmd, cfg.dt)

        # Motion: agents integrate kinematically; obstacles move straight and reflect at +-bound.
        self.agent_vel = vel
        self.agent_pos = self.agent_pos + vel * cfg.dt
        p = self.obs_pos + self.obs_vel * cfg.dt
        over, under = p > cfg.bound, p < -cfg.bound
        moving = (self.obs_active & ~self.obs_static).unsqueeze(-1)
        p = torch.where(over & moving, 2 * cfg.bound - p, torch.where(under & moving, -2 * cfg.bound - p, p))
        self.obs_vel = torch.where((over | under) & moving, -self.obs_vel, self.obs_vel)
        self.obs_pos = p
        self.step_count += 1

        # Geometry shared by events, reward and observation. One gap tensor [B, N, N + M] holds body gaps to
        # the other agents and to every obstacle, so the penalty and the events are computed once.
        geo = self._geometry()
        gap = torch.cat([geo["dist_aa"] - 2 * cfg.agent_radius,
                         geo["dist_ao"] - (cfg.agent_radius + cfg.obstacle_radius)], -1)
        gap = gap.masked_fill(self._self_col, math.inf)

        # Events.
        hit = (gap < 0).any(1)  # [B, N + M]: some agent overlaps this column's body
        hit_agent = hit[:, :N].any(-1)
        hit_dyn = (hit & self._dyn_col).any(-1)
        hit_sta = (hit & self._sta_col).any(-1)
        oob = (self.agent_pos.abs() > cfg.bound).flatten(1).any(-1)
        goal_dist = (self.goal_pos - self.agent_pos).norm(dim=-1)
        all_at_goal = (goal_dist <= cfg.goal_tolerance).all(-1)
        failed = hit_agent | hit_dyn | hit_sta | oob
        success = all_at_goal & ~failed & ~self._collided
        self._collided |= failed

        # Reward (SPEC 6): one shared team reward per step; agent pairs count once per ordered pair.
        r_avoid = -pair_penalty(gap, rw.collision_penalty, rw.danger_distance, rw.danger_b, rw.danger_c).sum((1, 2))
        r_nav = (self._prev_goal_dist - goal_dist).sum(-1)
        r_goal = success.to(r_nav.dtype) * rw.goal_bonus
        f = formation_error(self.agent_pos, self.desired_laplacian)
        terms = {"avoid": rw.avoid_weight * r_avoid, "nav": rw.nav_weight * r_nav,
                 "goal": rw.nav_weight * r_goal, "formation": -rw.formation_weight * f}
        reward = terms["avoid"] + terms["nav"] + terms["goal"] + terms["formation"]
        self._prev_goal_dist = goal_dist

        # Per-episode accumulators.
        self._acc_f += f
        self._acc_derr += distance_error(self.agent_pos, self.offsets)
        self._acc_path += vel.norm(dim=-1).mean(-1) * cfg.dt
        min_gap = gap.flatten(1).min(-1).values
        self._min_sep = torch.minimum(self._min_sep, min_gap)

        timeout = self.step_count >= cfg.max_steps
        ended_by_failure = failed & cfg.terminate_on_collision
        terminated = success | ended_by_failure
        truncated = timeout & ~terminated
        done = terminated | truncated

        obs = self._observe(geo)
        info: dict[str, Any] = {"reward_terms": terms, "done": done}
        if done.any():
            idx = done.nonzero().squeeze(-1)
            steps = self.step_count.to(torch.float32)
            cause = torch.full_like(self.step_count, CAUSES.index("timeout"))
            # A world that collided earlier (continue mode) keeps the first failure's kind of cause only
            # approximately; the terminating default records the exact cause of the ending step.
            for name, flag in (("out_of_bounds", oob), ("collision_static", hit_sta),
                               ("collision_dynamic", hit_dyn), ("collision_agent", hit_agent)):
                cause = torch.where(flag, CAUSES.index(name), cause)
            cause = torch.where(success, CAUSES.index("success"), cause)
            info["episode"] = {
                "episode_id": self.episode_id.clone(),
                "success": success.clone(),
                "collision": hit_agent | hit_dyn | hit_sta,
                "out_of_bounds": oob,
                "timeout": truncated,
                "cause": cause,
                "time_s": steps * cfg.dt,
                "formation_error": self._acc_f / steps,
                "distance_error_m": self._acc_derr / steps,
                "path_length_m": self._acc_path.clone(),
                "min_separation_m": self._min_sep.clone(),
            }
            info["final_obs"] = {k: v[idx] for k, v in obs.items()}
            info["final_state"] = {"index": idx, "agent_pos": self.agent_pos[idx], "agent_vel": self.agent_vel[idx],
                                   "obs_pos": self.obs_pos[idx], "obs_vel": self.obs_vel[idx]}
            n = idx.numel()
            ids = torch.arange(self._next_episode, self._next_episode + n, device=self.device)
            self._next_episode += n
            self._reset_worlds(idx, ids)
            fresh = self._observe(self._geometry(idx), idx)
            for k in obs:
                obs[k][idx] = fresh[k]
        self._obs = obs
        return obs, reward, terminated, truncated, info

    # ------------------------------------------------------------------ observation
    def _geometry(self, idx: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        ap = self.agent_pos if idx is None else self.agent_pos[idx]
        op = self.obs_pos if idx is None else self.obs_pos[idx]
        rel_aa = ap.unsqueeze(1) - ap.unsqueeze(2)  # [b, i, j, 2] = p_j - p_i
        rel_ao = op.unsqueeze(1) - ap.unsqueeze(2)  # [b, i, m, 2] = o_m - p_i
        return {"rel_aa": rel_aa, "rel_ao": rel_ao, "dist_aa": rel_aa.norm(dim=-1), "dist_ao": rel_ao.norm(dim=-1)}

    def _observe(self, geo: dict[str, torch.Tensor] | None = None, idx: torch.Tensor | None = None
                 ) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        if geo is None:
            geo = self._geometry(idx)
        sel = (lambda t: t) if idx is None else (lambda t: t[idx])
        ap, av, gp = sel(self.agent_pos), sel(self.agent_vel), sel(self.goal_pos)
        b, N = ap.shape[:2]
        K = cfg.max_entities

        noisy = cfg.obs_noise_pos > 0 or cfg.obs_noise_vel > 0
        if noisy:
            noise = self._noise(b, N, idx)
            av = av + noise[..., 2:4] * cfg.obs_noise_vel
            gp = gp + noise[..., 0:2] * cfg.obs_noise_pos
        speed = av.norm(dim=-1)
        heading = torch.atan2(av[..., 1], av[..., 0])
        vf = consensus_velocity(ap, sel(self.offsets), cfg.consensus_gain, cfg.max_speed)
        own = torch.cat([gp - ap, speed.unsqueeze(-1), heading.unsqueeze(-1), vf], -1)

        # Candidate entities: other agents, obstacles, nearest points of the four out-of-bounds lines.
        rel = [geo["rel_aa"], geo["rel_ao"]]
        vel = [av.unsqueeze(1).expand(b, N, N, 2), sel(self.obs_vel).unsqueeze(1).expand(b, N, -1, 2)]
        dist = [geo["dist_aa"].masked_fill(~self._not_self, math.inf), geo["dist_ao"]]
        if cfg.sense_walls:
            zero = torch.zeros_like(ap[..., 0])
            bx, by = cfg.bound - ap[..., 0], cfg.bound - ap[..., 1]
            nx, ny = -cfg.bound - ap[..., 0], -cfg.bound - ap[..., 1]
            wall = torch.stack([torch.stack([bx, zero], -1), torch.stack([nx, zero], -1),
                                torch.stack([zero, by], -1), torch.stack([zero, ny], -1)], 2)  # [b, N, 4, 2]
            rel.append(wall)
            vel.append(torch.zeros_like(wall))
            dist.append(torch.stack([bx.abs(), nx.abs(), by.abs(), ny.abs()], -1))
        rel_all = torch.cat(rel, 2)
        feat = torch.cat([rel_all, torch.cat(vel, 2)], -1)  # [b, N, E, 4]
        d = torch.cat(dist, 2)
        d = d.masked_fill(d > cfg.sensing_radius, math.inf)
        E = d.shape[-1]
        k = min(K, E)
        near_d, near_i = d.topk(k, dim=-1, largest=False, sorted=True)  # ascending distance
        count = torch.isfinite(near_d).sum(-1)
        # Far to near, valid entries first: slot j holds the (count-1-j)-th nearest.
        j = torch.arange(k, device=self.device)
        src = (count.unsqueeze(-1) - 1 - j).clamp_min(0)
        order = near_i.gather(-1, src)
        valid = j < count.unsqueeze(-1)
        ent = feat.gather(2, order.unsqueeze(-1).expand(b, N, k, 4)) * valid.unsqueeze(-1)
        kind = self._kinds[order] * valid
        if noisy:
            ent_noise = self._noise(b, N * k, idx, stream=2).view(b, N, k, 4)
            scale = torch.tensor([cfg.obs_noise_pos] * 2 + [cfg.obs_noise_vel] * 2, device=self.device)
            ent = ent + ent_noise * scale * valid.unsqueeze(-1)
        if k < K:
            ent = torch.cat([ent, ent.new_zeros(b, N, K - k, 4)], 2)
            kind = torch.cat([kind, kind.new_zeros(b, N, K - k)], 2)
        state = torch.cat([own, ent.flatten(2)], -1).flatten(1)
        return {"own": own, "entities": ent, "entity_count": count, "entity_kind": kind, "state": state}

    def _noise(self, b: int, rows: int, idx: torch.Tensor | None, stream: int = 1) -> torch.Tensor:
        """Standard normal noise [b, rows, 4], a pure function of (seed, episode, step), like the episodes."""
        from formation.env.rng import uniform

        ep = self.episode_id if idx is None else self.episode_id[idx]
        st = self.step_count if idx is None else self.step_count[idx]
        u = uniform(self.seed + 7919 * stream, ep * 4096 + st, 1 << 21, rows * 4).view(b, rows, 2, 2)
        z = (-2 * u[..., 0].log()).sqrt().unsqueeze(-1) * torch.stack([torch.cos(2 * math.pi * u[..., 1]),
                                                          torch.sin(2 * math.pi * u[..., 1])], -1)  # Box-Muller
        return z.reshape(b, rows, 4).to(torch.float32)

    @property
    def observation(self) -> dict[str, torch.Tensor]:
        """The latest observation (what reset or step last returned)."""
        if self._obs is None:
            raise RuntimeError("call reset() before reading the observation")
        return self._obs

    def close_extras(self, **kwargs: Any) -> None:
        pass
