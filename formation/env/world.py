"""FormationEnv: B parallel worlds of N agents and up to M disc obstacles, all in torch (SPEC sections 1-6).

Read top to bottom: spawning (reset), motion (step), events, reward, metrics, observation. Worlds finished
in a step are reset in the same step (gymnasium's SAME_STEP autoreset); their last observation is in
info["final_obs"] and their episode metrics in info["episode"].
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv

from formation.env.config import ConfigError, EnvConfig
from formation.env.geometry import (
    clip_norm,
    danger_penalty,
    distance,
    distance_error_from,
    formation_error,
    normalized_laplacian,
    pair_penalty,
    pairwise_distances,
)
from formation.env.observation import ENTITY_DIM, OWN_DIM, Sensing, observe
from formation.env.rng import check_seed
from formation.env.spawn import FAR, Episode, spawn

# Episode outcome codes, in the order used by info["episode"]["cause"].
CAUSES = ("success", "collision_agent", "collision_dynamic", "collision_static", "out_of_bounds", "timeout")
ENTITY_PAD, ENTITY_AGENT, ENTITY_DYNAMIC, ENTITY_STATIC, ENTITY_WALL = 0, 1, 2, 3, 4
__all__ = ["CAUSES", "ENTITY_DIM", "OWN_DIM", "FormationEnv"]


def _cxx_compiler() -> str | None:
    import shutil

    return next((path for cxx in (os.environ.get("CXX"), "g++", "clang++") if cxx and (path := shutil.which(cxx))),
                None)


def _step_cause(events: dict[str, torch.Tensor]) -> torch.Tensor:
    """The cause code of each world's event this step (timeout where none): several in one step are named by
    priority, success, then the agent, dynamic and static collisions, then out of bounds."""
    cause = torch.full_like(events["success"], CAUSES.index("timeout"), dtype=torch.int64)
    for name in ("out_of_bounds", "collision_static", "collision_dynamic", "collision_agent", "success"):
        cause = torch.where(events[name], CAUSES.index(name), cause)
    return cause


def _shared_count(num_dynamic: torch.Tensor, num_static: torch.Tensor) -> tuple[int, int] | None:
    nd, ns = int(num_dynamic[0]), int(num_static[0])
    return (nd, ns) if bool(((num_dynamic == nd) & (num_static == ns)).all()) else None


class _FinalObs(Mapping):
    """info["final_obs"] of the compiled step: a read-only dict of the finished worlds' last observation,
    computed on first access from their final state."""

    def __init__(self, observe: Callable[..., dict[str, torch.Tensor]], state: dict[str, torch.Tensor]):
        self._observe, self._state, self._obs = observe, state, None

    def _get(self) -> dict[str, torch.Tensor]:
        if self._obs is None:
            n = self._state["agent_pos"].shape[0]
            # Rows are padded to 2 so one compiled graph serves every count (size 1 would get its own).
            state = self._state if n > 1 else {k: v.repeat(2, *[1] * (v.dim() - 1)) for k, v in self._state.items()}
            self._obs = {k: v[:n] for k, v in self._observe(**state).items()}
        return self._obs

    def __getitem__(self, key: str) -> torch.Tensor:
        return self._get()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._get())

    def __len__(self) -> int:
        return len(self._get())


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
        self.seed = check_seed(seed)
        B, N, M, dev = num_envs, cfg.num_agents, cfg.max_obstacles, self.device
        f32 = torch.float32

        # Action table: index = speed_idx * num_directions + direction_idx.
        self.action_table = cfg.action_table().to(dev, f32)
        self.desired_laplacian = normalized_laplacian(cfg.offsets_tensor()).to(dev, f32)
        self.obs_static = torch.zeros(B, M, dtype=torch.bool, device=dev)
        self.obs_static[:, cfg.max_dynamic:] = True
        # Entity kinds in the order the observation concatenates them: agents, obstacles, walls.
        self._kinds = torch.cat([
            torch.full((N,), ENTITY_AGENT), torch.full((cfg.max_dynamic,), ENTITY_DYNAMIC),
            torch.full((cfg.max_static,), ENTITY_STATIC), torch.full((4 if cfg.sense_walls else 0,), ENTITY_WALL),
        ]).to(dev)
        # Columns of the [B, N, N + M] distance tensor: the other agents, then the obstacles. A body gap is the
        # distance minus the two radii; an agent's own column never counts.
        self._self_col = torch.cat([torch.eye(N, dtype=torch.bool), torch.zeros(N, M, dtype=torch.bool)], -1).to(dev)
        self._radii = torch.tensor([2 * cfg.agent_radius] * N + [cfg.agent_radius + cfg.obstacle_radius] * M,
                                   dtype=f32, device=dev)
        kinds = torch.cat([torch.zeros(N, dtype=torch.long), torch.ones(cfg.max_dynamic, dtype=torch.long),
                           torch.full((cfg.max_static,), 2, dtype=torch.long)]).to(dev)
        self._dyn_col, self._sta_col = kinds == 1, kinds == 2
        self.sensing = Sensing(cfg.sensing_radius, cfg.max_entities, cfg.sense_walls, cfg.bound, cfg.consensus_gain,
                               cfg.max_speed)
        self._noise_scale = torch.tensor([cfg.obs_noise_pos] * 2 + [cfg.obs_noise_vel] * 2, dtype=f32, device=dev)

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
        # the first failure's cause code per world (-1: none yet), kept where episodes go on after one
        self._first_cause = torch.full((B,), -1, dtype=torch.int64, device=dev)
        self._acc_f = torch.zeros(B, dtype=f32, device=dev)
        self._acc_derr = torch.zeros(B, dtype=f32, device=dev)
        self._acc_path = torch.zeros(B, dtype=f32, device=dev)
        self._min_sep = torch.zeros(B, dtype=f32, device=dev)
        # Per-world obstacle counts used at each world's next reset (a curriculum changes them).
        self.num_dynamic = torch.full((B,), cfg.num_dynamic, dtype=torch.int64, device=dev)
        self.num_static = torch.full((B,), cfg.num_static, dtype=torch.int64, device=dev)
        self._one_count = _shared_count(self.num_dynamic, self.num_static)  # (dynamic, static) if all alike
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
        # Auto-resets take episodes from a batch spawned ahead (see _episodes); spawning is a pure function of
        # (seed, episode id, counts), so the pool changes the cost, never the episodes.
        self._pool_size = min(cfg.spawn_pool, max(64, 4 * B))
        if cfg.compile and cfg.spawn_pool:
            self._pool_size = max(self._pool_size, 4 * B)  # the fused step needs room for all B to finish at once
        self._pool: tuple[tuple[int, int, int], int, Episode] | None = None
        # The step and the observation of reset rows, compiled when cfg.compile (the step's shapes never change;
        # the reset rows' count does, hence dynamic there). Eager and compiled give the same episodes (tested).
        self._advance = self._step_worlds
        self._observe_state = self._observe
        self._fused = None
        self._pool_f32: tuple[torch.Tensor, ...] | None = None
        if cfg.compile:
            if not _cxx_compiler():
                raise ConfigError("env.compile=true: torch.compile needs a C++ compiler on this machine "
                                  "(g++, clang++ or $CXX) and none was found")

            # Dynamo traces the lru_cache'd constant builders instead of caching them: right here (pure
            # functions of shapes), so its warning about them is noise.
            warnings.filterwarnings("ignore", message="Dynamo detected a call to a `functools.lru_cache`")
            self._advance = torch.compile(self._step_worlds, dynamic=False)
            self._observe_state = torch.compile(self._observe, dynamic=True)
            self._fused = torch.compile(self._step_and_restart, dynamic=False)

    # ------------------------------------------------------------------ reset
    def set_obstacle_counts(self, num_dynamic: int | torch.Tensor, num_static: int | torch.Tensor) -> None:
        """Obstacle counts per world, applied at each world's next reset (capacity is fixed at build)."""
        nd = torch.as_tensor(num_dynamic, dtype=torch.int64, device=self.device).expand(self.num_envs).clone()
        ns = torch.as_tensor(num_static, dtype=torch.int64, device=self.device).expand(self.num_envs).clone()
        if (nd < 0).any() or (nd > self.cfg.max_dynamic).any() or (ns < 0).any() or (ns > self.cfg.max_static).any():
            raise ConfigError(f"obstacle counts must lie in 0..{self.cfg.max_dynamic} dynamic and "
                              f"0..{self.cfg.max_static} static (got up to {int(nd.max())} and {int(ns.max())})")
        self.num_dynamic, self.num_static = nd, ns
        self._one_count = _shared_count(nd, ns)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Start episodes 0..B-1 of `seed` (or `options["episode_ids"]`, a [B] tensor) in every world.

        Without a seed the current one is kept, so reset() replays the same episodes 0..B-1 (the evaluation
        protocol); auto-resets go on to new ids, and `seed=` or `episode_ids` start others. A seed must be a
        whole number in [0, 2**32) (ValueError otherwise); it also seeds gymnasium's `env.np_random`, which
        the episodes themselves never draw from (they are a pure function of seed and episode id)."""
        if seed is not None:
            self.seed = check_seed(seed)
            super().reset(seed=self.seed)  # env.np_random, env.np_random_seed: gymnasium's seeding contract
        ids = (options or {}).get("episode_ids")
        if ids is None:
            ids = torch.arange(self.num_envs, device=self.device)
        else:
            given = torch.as_tensor(ids, device=self.device)
            if given.is_floating_point() or given.dtype == torch.bool or given.shape != (self.num_envs,) \
                    or bool((given < 0).any()):
                raise ValueError(f"options['episode_ids'] must be {self.num_envs} whole numbers >= 0, one per world "
                                 f"(got {given.dtype} of shape {tuple(given.shape)})")
            ids = given.to(torch.int64)
        self._next_episode = int(ids.max()) + 1
        self._reset_worlds(torch.arange(self.num_envs, device=self.device), ids)
        self._obs = self._observe_state()
        return self._obs, {}

    def _episodes(self, episode_ids: torch.Tensor, num_dynamic: torch.Tensor, num_static: torch.Tensor) -> Episode:
        """The episodes `episode_ids` with these counts; from the pool when it can serve them.

        A spawn call costs milliseconds of fixed overhead however few worlds it serves, and auto-resets come a
        few worlds per step, so consecutive episode ids are spawned ahead, `_pool_size` at a time. Only resets
        whose worlds share one obstacle count use the pool (evaluation, benchmarks, a fixed scenario); a
        curriculum's mixed counts spawn directly."""
        n, P = episode_ids.numel(), self._pool_size
        if P == 0 or n == 0 or n >= P:
            return spawn(self.cfg, self.seed, episode_ids, num_dynamic, num_static)
        nd, ns = num_dynamic[0], num_static[0]
        if not bool(((num_dynamic == nd) & (num_static == ns)).all()):
            return spawn(self.cfg, self.seed, episode_ids, num_dynamic, num_static)
        key = (self.seed, int(nd), int(ns))
        lo, hi = int(episode_ids.min()), int(episode_ids.max())
        if hi - lo >= P:
            return spawn(self.cfg, self.seed, episode_ids, num_dynamic, num_static)
        start, pool = self._pool_covering(key, lo, hi)
        rows = episode_ids - start
        return Episode(*(getattr(pool, f.name)[rows] for f in dataclasses.fields(Episode)))

    def _pool_covering(self, key: tuple[int, int, int], lo: int, hi: int) -> tuple[int, Episode]:
        """The pool (its first episode id and its episodes) holding ids lo..hi of `key`, respawned if needed."""
        P = self._pool_size
        if self._pool is None or self._pool[0] != key or lo < self._pool[1] or hi >= self._pool[1] + P:
            ids = torch.arange(lo, lo + P, device=self.device)
            counts = [torch.full((P,), c, dtype=torch.int64, device=self.device) for c in key[1:]]
            self._pool = (key, lo, spawn(self.cfg, self.seed, ids, *counts))
            self._pool_f32 = None
        return self._pool[1], self._pool[2]

    def _reset_worlds(self, idx: torch.Tensor, episode_ids: torch.Tensor) -> None:
        ep = self._episodes(episode_ids, self.num_dynamic[idx], self.num_static[idx])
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
        self._first_cause[idx] = -1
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
        if not isinstance(actions, torch.Tensor):  # e.g. action_space.sample(), a numpy array
            try:
                actions = torch.as_tensor(np.asarray(actions), device=self.device)
            except (TypeError, ValueError, RuntimeError):
                raise ValueError(f"actions must be a tensor or array, got {type(actions).__name__}") from None
        if actions.dtype == torch.bool:
            raise ValueError("actions must be integer indices [B, N] or float velocities [B, N, 2], got bool")
        if not actions.is_floating_point():
            actions = actions.long()  # (a no-op for int64; aminmax has no unsigned kernels beyond uint8)
            if actions.shape != (self.num_envs, self.num_agents):
                raise ValueError(f"discrete actions must have shape {(self.num_envs, self.num_agents)}, "
                                 f"got {tuple(actions.shape)}")
            lo, hi = torch.aminmax(actions)
            if lo < 0 or hi >= self.cfg.num_actions:
                raise ValueError(f"action indices must lie in 0..{self.cfg.num_actions - 1}")
            return self.action_table[actions]
        if actions.shape != (self.num_envs, self.num_agents, 2):
            raise ValueError(f"velocity actions must have shape {(self.num_envs, self.num_agents, 2)}, "
                             f"got {tuple(actions.shape)}")
        if not bool(torch.isfinite(actions).all()):  # a NaN would make every later state NaN, silently
            raise ValueError("velocity actions must be finite (got NaN or inf)")
        return clip_norm(actions.to(self.agent_pos.dtype), self.cfg.max_speed)

    def step(self, actions: torch.Tensor) -> tuple[dict, torch.Tensor, torch.Tensor, torch.Tensor, dict]:
        cfg = self.cfg
        if self._obs is None:
            raise RuntimeError("call reset() before step(): the worlds hold no episode yet")
        cmd = self.velocity_command(actions)
        if cfg.action_delay:
            self._cmd_queue = torch.cat([self._cmd_queue, cmd.unsqueeze(0)])
            cmd, self._cmd_queue = self._cmd_queue[0], self._cmd_queue[1:]
        # velocity_command has refused non-finite commands: the wheel model need not check them again
        vel = cmd if self.dynamics is None else self.dynamics.step(cmd, cfg.dt, check_finite=False)
        state = [getattr(self, name) for name in self._STEP_STATE]
        restart = self._restart_args() if self._fused is not None else None
        if restart is None:
            post, terms, reward, events, obs = self._advance(vel, *state)
            fresh = None
        else:
            post, terms, reward, events, obs, fresh = self._fused(vel, *restart, *state)
        for name, value in zip(self._STEP_STATE, post, strict=True):
            setattr(self, name, value)
        self.agent_vel = vel
        terminated, truncated, done = events["terminated"], events["truncated"], events["done"]

        info: dict[str, Any] = {"reward_terms": terms, "done": done}
        go_on = not cfg.terminate_on_collision
        if go_on:  # episodes go on after a failure: each world keeps its first one's cause
            failed = events["collision_agent"] | events["collision_dynamic"] | events["collision_static"] \
                | events["out_of_bounds"]
            self._first_cause = torch.where(failed & (self._first_cause < 0), _step_cause(events),
                                            self._first_cause)
        if done.any():
            idx = done.nonzero().squeeze(-1)
            steps = self.step_count.to(torch.float32)
            collision = events["collision_agent"] | events["collision_dynamic"] | events["collision_static"]
            out_of_bounds, timeout = events["out_of_bounds"], truncated
            cause = _step_cause(events)
            if go_on:  # the outcome is the first failure (its step ended nothing), not the timeout that ends it
                first = self._first_cause
                cause = torch.where(first >= 0, first, cause)
                collision = (first == CAUSES.index("collision_agent")) | (first == CAUSES.index("collision_dynamic")) \
                    | (first == CAUSES.index("collision_static"))
                out_of_bounds = first == CAUSES.index("out_of_bounds")
                timeout = truncated & (first < 0)
            info["episode"] = {
                "episode_id": self.episode_id.clone(),
                "success": events["success"],
                "collision": collision,
                "out_of_bounds": out_of_bounds,
                "timeout": timeout,
                "cause": cause,
                "time_s": steps * cfg.dt,
                "formation_error": self._acc_f / steps,
                "distance_error_m": self._acc_derr / steps,
                "path_length_m": self._acc_path.clone(),
                "min_separation_m": self._min_sep.clone(),
            }
            info["final_state"] = {"index": idx, **{name: getattr(self, name)[idx] for name in
                                                    ("agent_pos", "agent_vel", "obs_pos", "obs_vel")}}
            n = idx.numel()
            if fresh is None:
                # The step's observation is the finished worlds' last one; their rows are redone after reset.
                info["final_obs"] = {k: v[idx] for k, v in obs.items()}
                ids = torch.arange(self._next_episode, self._next_episode + n, device=self.device)
                self._reset_worlds(idx, ids)
                redo = self._observe_state(**{name: getattr(self, name)[idx] for name in self._STATE})
                for k, v in redo.items():
                    obs[k][idx] = v
            else:
                # The compiled step already reset them (fresh) and observed the new episodes; the finished
                # worlds' last observation is computed from their final state when first read (training never
                # reads it).
                final = _FinalObs(self._observe_state, {name: getattr(self, name)[idx] for name in self._STATE})
                if cfg.obs_noise_pos > 0 or cfg.obs_noise_vel > 0:
                    final = dict(final)  # its noise is drawn from self.seed, which a later reset(seed) changes
                info["final_obs"] = final
                self._first_cause[idx] = -1  # what _reset_worlds does for the eager path
            self._next_episode += n
        for name, value in (fresh or {}).items():
            setattr(self, name, value)
        self._obs = obs
        return obs, reward, terminated, truncated, info

    # The per-world state a step reads and writes (agent_vel is the command itself).
    _STEP_STATE = ("agent_pos", "obs_pos", "obs_vel", "step_count", "_prev_goal_dist", "_collided", "_acc_f",
                   "_acc_derr", "_acc_path", "_min_sep", "goal_pos", "offsets", "episode_id", "obs_active")

    def _step_worlds(self, vel: torch.Tensor, agent_pos: torch.Tensor, obs_pos: torch.Tensor, obs_vel: torch.Tensor,
                     step_count: torch.Tensor, prev_goal_dist: torch.Tensor, collided: torch.Tensor,
                     acc_f: torch.Tensor, acc_derr: torch.Tensor, acc_path: torch.Tensor, min_sep: torch.Tensor,
                     goal_pos: torch.Tensor, offsets: torch.Tensor, episode_id: torch.Tensor, obs_active: torch.Tensor,
                     with_obs: bool = True) -> tuple:
        """One step of every world as a pure function of its state (fixed shapes, so torch.compile can take
        it whole): motion, events, reward, episode accumulators and the observation of the new state."""
        cfg, rw = self.cfg, self.cfg.reward
        N = self.num_agents

        # Motion: agents integrate kinematically; obstacles move straight and reflect at +-bound.
        agent_pos = agent_pos + vel * cfg.dt
        p = obs_pos + obs_vel * cfg.dt
        wall = p.clamp(-cfg.bound, cfg.bound)  # p past a wall is mirrored at it: 2 * wall - p
        out = (p != wall) & (obs_active & ~self.obs_static).unsqueeze(-1)
        obs_pos = torch.where(out, 2 * wall - p, p)
        obs_vel = torch.where(out, -obs_vel, obs_vel)
        step_count = step_count + 1

        # Geometry shared by events, reward and observation: every agent's vector to and distance from the
        # other agents and every obstacle, [B, N, N + M]; the body gaps give the penalty and the events at once.
        rel = torch.cat([agent_pos, obs_pos], 1).unsqueeze(1) - agent_pos.unsqueeze(2)
        dist = distance(rel)
        gap = (dist - self._radii).masked_fill(self._self_col, math.inf)

        # Events.
        hit = (gap < 0).any(1)  # [B, N + M]: some agent overlaps this column's body
        hit_agent = hit[:, :N].any(-1)
        hit_dyn = (hit & self._dyn_col).any(-1)
        hit_sta = (hit & self._sta_col).any(-1)
        out_agent = (agent_pos.abs() > cfg.bound).any(-1)  # [B, N]
        oob = out_agent.any(-1)
        goal_dist = (goal_pos - agent_pos).norm(dim=-1)
        all_at_goal = (goal_dist <= cfg.goal_tolerance).all(-1)
        failed = hit_agent | hit_dyn | hit_sta | oob
        success = all_at_goal & ~failed & ~collided
        first_failure = failed & ~collided  # when training continues after a collision, charged once
        collided = collided | failed

        # Reward (SPEC 6): one shared team reward per step; agent pairs count once per ordered pair.
        r_avoid = -pair_penalty(gap, rw.collision_penalty, rw.danger_distance, rw.danger_b, rw.danger_c).sum((1, 2))
        if rw.out_of_bounds_penalty:
            r_avoid = r_avoid - rw.out_of_bounds_penalty * out_agent.sum(-1)
        if rw.wall_danger:
            # the edge as a body for the danger term: the gap is the centre's distance to each nearer edge line
            # (an exit itself is the out-of-bounds event); without it, open ground by the edge costs nothing
            edge_gap = cfg.bound - agent_pos.abs()  # < 0 past the edge: danger_penalty gives 0 there
            edge_danger = danger_penalty(edge_gap, rw.danger_distance, rw.danger_b, rw.danger_c,
                                         rw.collision_penalty / 2)
            r_avoid = r_avoid - rw.wall_danger * edge_danger.sum((1, 2))
        if rw.failure_penalty:
            r_avoid = r_avoid - rw.failure_penalty * first_failure
        if rw.time_penalty:
            # the paper's progress reward is the same total however long the way takes, so beyond the per-step
            # penalties only the discount pays for arriving early; late formations find their slots taken
            # (benchmarks/goal_blocking.py)
            r_avoid = r_avoid - rw.time_penalty
        r_nav = (prev_goal_dist - goal_dist).sum(-1)
        r_goal = success.to(r_nav.dtype) * rw.goal_bonus
        f = formation_error(agent_pos, self.desired_laplacian)
        terms = {"avoid": rw.avoid_weight * r_avoid, "nav": rw.nav_weight * r_nav,
                 "goal": rw.nav_weight * r_goal, "formation": -rw.formation_weight * f}
        reward = terms["avoid"] + terms["nav"] + terms["goal"] + terms["formation"]

        # Per-episode accumulators.
        acc_f = acc_f + f
        acc_derr = acc_derr + distance_error_from(dist[..., :N], pairwise_distances(offsets))
        acc_path = acc_path + vel.norm(dim=-1).mean(-1) * cfg.dt
        min_sep = torch.minimum(min_sep, gap.flatten(1).min(-1).values)

        timeout = step_count >= cfg.max_steps
        terminated = success | (failed & cfg.terminate_on_collision)
        truncated = timeout & ~terminated
        events = {"success": success, "collision_agent": hit_agent, "collision_dynamic": hit_dyn,
                  "collision_static": hit_sta, "out_of_bounds": oob, "terminated": terminated,
                  "truncated": truncated, "done": terminated | truncated}
        post = (agent_pos, obs_pos, obs_vel, step_count, goal_dist, collided, acc_f, acc_derr, acc_path, min_sep,
                goal_pos, offsets, episode_id, obs_active)
        obs = None
        if with_obs:
            obs = self._observe(agent_pos=agent_pos, agent_vel=vel, goal_pos=goal_pos, offsets=offsets,
                                obs_pos=obs_pos, obs_vel=obs_vel, episode_id=episode_id, step_count=step_count,
                                rel=rel, dist=dist)
        return post, terms, reward, events, obs

    # ------------------------------------------------------------------ compiled step with its resets
    # With cfg.compile the auto-reset joins the step in one fixed-shape graph: every world reads its would-be
    # next episode from the pool and `where(done, ...)` keeps it only where the world finished, so a step costs
    # one observation of the B worlds instead of ~50 small indexing ops and a second observation. It serves the
    # common case (one obstacle count for all worlds, ideal dynamics, no delay); anything else, and eager
    # mode, reset through _reset_worlds.
    def _restart_args(self) -> tuple[torch.Tensor, ...] | None:
        """The pool rows a fused step may hand out (enough for every world to finish), or None if it can't."""
        if self.dynamics is not None or self.cfg.action_delay or self._pool_size < 2 * self.num_envs:
            return None
        if self._one_count is None:
            return None
        lo = self._next_episode
        start, pool = self._pool_covering((self.seed, *self._one_count), lo, lo + self.num_envs - 1)
        if self._pool_f32 is None:
            self._pool_f32 = (*(getattr(pool, f).to(torch.float32) for f in ("start_pos", "goal_pos", "offsets",
                                                                            "obs_pos", "obs_vel")), pool.obs_active)
        return torch.tensor([self._next_episode, start], device=self.device), *self._pool_f32

    def _step_and_restart(self, vel: torch.Tensor, ids: torch.Tensor, start_pos: torch.Tensor,
                          goal_pos: torch.Tensor, offsets: torch.Tensor, obs_pos: torch.Tensor,
                          obs_vel: torch.Tensor, obs_active: torch.Tensor, *state: torch.Tensor) -> tuple:
        """_step_worlds, then worlds that finished take the next episode ids in world order (from ids[0]; the
        pool's rows start at ids[1]), then the observation of every world: the same episodes as _reset_worlds."""
        post, terms, reward, events, _ = self._step_worlds(vel, *state, with_obs=False)
        done = events["done"]
        episode = ids[0] + done.cumsum(0) - 1
        row = (episode - ids[1]).clamp(0, start_pos.shape[0] - 1)
        d1, d2 = done.view(-1, 1), done.view(-1, 1, 1)
        old = dict(zip(self._STEP_STATE, post, strict=True))
        fresh = {
            "agent_pos": torch.where(d2, start_pos[row], old["agent_pos"]),
            "agent_vel": vel.masked_fill(d2, 0.0),
            "goal_pos": torch.where(d2, goal_pos[row], old["goal_pos"]),
            "offsets": torch.where(d2, offsets[row], old["offsets"]),
            "obs_pos": torch.where(d2, obs_pos[row], old["obs_pos"]),
            "obs_vel": torch.where(d2, obs_vel[row], old["obs_vel"]),
            "obs_active": torch.where(d1, obs_active[row], old["obs_active"]),
            "step_count": old["step_count"].masked_fill(done, 0),
            "episode_id": torch.where(done, episode, old["episode_id"]),
            "_collided": old["_collided"] & ~done,
            "_acc_f": old["_acc_f"].masked_fill(done, 0.0),
            "_acc_derr": old["_acc_derr"].masked_fill(done, 0.0),
            "_acc_path": old["_acc_path"].masked_fill(done, 0.0),
            "_min_sep": old["_min_sep"].masked_fill(done, math.inf),
        }
        fresh["_prev_goal_dist"] = torch.where(d1, (fresh["goal_pos"] - fresh["agent_pos"]).norm(dim=-1),
                                               old["_prev_goal_dist"])
        obs = self._observe(**{name: fresh[name] for name in self._STATE})
        return post, terms, reward, events, obs, fresh

    # ------------------------------------------------------------------ observation
    # The state an observation is a function of (the noise is seeded by episode id and step).
    _STATE = ("agent_pos", "agent_vel", "goal_pos", "offsets", "obs_pos", "obs_vel", "episode_id", "step_count")

    def _observe(self, rel: torch.Tensor | None = None, dist: torch.Tensor | None = None,
                 **state: torch.Tensor) -> dict[str, torch.Tensor]:
        """Observation of the current worlds, or of the given state tensors (see _STATE)."""
        for name in self._STATE:
            state.setdefault(name, getattr(self, name))
        cfg = self.cfg
        own_noise = entity_noise = None
        if cfg.obs_noise_pos > 0 or cfg.obs_noise_vel > 0:
            b, N = state["agent_pos"].shape[:2]
            k = min(cfg.max_entities, self._kinds.shape[0])
            ep, st = state["episode_id"], state["step_count"]
            own_noise = self._noise(ep, st, N) * self._noise_scale
            entity_noise = self._noise(ep, st, N * k, stream=2).view(b, N, k, ENTITY_DIM) * self._noise_scale
        return observe(state["agent_pos"], state["agent_vel"], state["goal_pos"], state["offsets"], state["obs_pos"],
                       state["obs_vel"], self._kinds, self.sensing, own_noise, entity_noise, rel, dist)

    def _noise(self, episode: torch.Tensor, step: torch.Tensor, rows: int, stream: int = 1) -> torch.Tensor:
        """Standard normal noise [b, rows, 4], a pure function of (seed, episode, step), like the episodes."""
        from formation.env.rng import uniform

        b = episode.shape[0]
        u = uniform(self.seed + 7919 * stream, episode * 4096 + step, 1 << 21, rows * 4).view(b, rows, 2, 2)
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
