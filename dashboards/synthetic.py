"""Synthetic episode recordings (for tests, benchmarks and trying the viewer without a trained policy).

python -m dashboards.synthetic OUT_FOLDER [--steps 600] [--obstacles 25] [--methods a,b]
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dashboards.recording import write_recording


def polygon_offsets(n: int, radius: float = 1.0) -> np.ndarray:
    a = 2 * math.pi * np.arange(n) / max(n, 1) + math.pi / 2
    return np.stack([radius * np.cos(a), radius * np.sin(a)], axis=-1).astype(np.float32)


def synthetic_episode(
    *,
    num_steps: int = 100,
    num_agents: int = 4,
    num_obstacles: int = 6,
    num_static: int | None = None,
    seed: int = 0,
    episode: int = 0,
    method: str = "synthetic",
    scenario: str = "dense",
    dt: float = 0.1,
    collide_at: int | None = None,
    wobble: float = 0.0,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Arrays and meta of a plausible episode: the formation crosses the field from the lower left to the
    upper right while dynamic obstacles drift on straight lines (bouncing off the bound).

    Obstacles depend only on ``seed``/``episode`` (as in the real environment), so episodes of several
    ``method``s with the same seed share them; ``wobble`` perturbs the agents per method.
    With ``collide_at`` the episode ends at that step with agent 0 hitting dynamic obstacle 0.
    """
    rng = np.random.default_rng([seed, episode])
    mrng = np.random.default_rng([seed, episode, sum(map(ord, method))])
    t_count = num_steps + 1
    radius_a, radius_o, bound, half = 0.2, 0.3, 9.5, 10.0
    offsets = polygon_offsets(num_agents, 1.0 if num_agents > 1 else 0.0)
    start, goal = np.array([-6.5, -6.5], np.float32), np.array([6.5, 6.5], np.float32)
    s = (np.arange(t_count, dtype=np.float32) / max(num_steps, 1))[:, None]
    ease = s * s * (3 - 2 * s)
    center = start + (goal - start) * ease  # [T+1, 2]
    phase = mrng.uniform(0, 2 * math.pi, size=(num_agents, 1))
    jitter = wobble * np.sin(np.arange(t_count)[None, :] * 0.15 + phase)  # [N, T+1]
    agent_pos = center[:, None, :] + offsets[None] * (1 + 0.15 * np.sin(np.pi * s))[:, :, None]
    agent_pos = agent_pos + jitter.T[:, :, None] * np.array([0.7, -0.7], np.float32)
    agent_pos = agent_pos.astype(np.float32)
    goals = (goal + offsets).astype(np.float32)

    n_static = num_obstacles // 3 if num_static is None else num_static
    obstacle_static = np.zeros(num_obstacles, bool)
    obstacle_static[num_obstacles - n_static :] = True
    p0 = rng.uniform(-8.5, 8.5, size=(num_obstacles, 2)).astype(np.float32)
    v = rng.uniform(-0.6, 0.6, size=(num_obstacles, 2)).astype(np.float32)
    v[obstacle_static] = 0
    obstacle_pos = np.empty((t_count, num_obstacles, 2), np.float32)
    obstacle_vel = np.empty_like(obstacle_pos)
    p = p0.copy()
    for t in range(t_count):
        obstacle_pos[t], obstacle_vel[t] = p, v
        p = p + v * dt
        out = np.abs(p) > bound - radius_o
        v = np.where(out, -v, v)
        p = np.clip(p, -(bound - radius_o), bound - radius_o)

    outcome, collision = "success", None
    if collide_at is not None and num_obstacles > 0:
        collide_at = int(min(max(collide_at, 1), num_steps))
        # Park dynamic obstacle 0 on agent 0 at the collision step (touching: gap -0.05 m).
        direction = np.array([1.0, 0.0], np.float32)
        hit = agent_pos[collide_at, 0] + direction * (radius_a + radius_o - 0.05)
        vel = np.array([-0.5, 0.0], np.float32)
        for t in range(collide_at + 1):
            obstacle_pos[t, 0] = hit - vel * (collide_at - t) * dt
            obstacle_vel[t, 0] = vel
        obstacle_static[0] = False
        agent_pos, obstacle_pos, obstacle_vel = (
            agent_pos[: collide_at + 1],
            obstacle_pos[: collide_at + 1],
            obstacle_vel[: collide_at + 1],
        )
        outcome = "collision_dynamic"
        collision = {"step": collide_at, "agent": 0, "other_kind": "dynamic", "other": 0}
        num_steps = collide_at
    agent_vel = np.zeros_like(agent_pos)
    agent_vel[1:] = (agent_pos[1:] - agent_pos[:-1]) / dt
    rel = agent_pos - agent_pos.mean(axis=1, keepdims=True)
    formation_error = np.linalg.norm(rel - offsets[None], axis=-1).mean(axis=1).astype(np.float32)
    gaps = [np.full(num_steps + 1, np.inf, np.float32)]
    if num_agents > 1:
        d = np.linalg.norm(agent_pos[:, :, None] - agent_pos[:, None], axis=-1)
        d[:, np.arange(num_agents), np.arange(num_agents)] = np.inf
        gaps.append(d.min(axis=(1, 2)) - 2 * radius_a)
    if num_obstacles:
        d = np.linalg.norm(agent_pos[:, :, None] - obstacle_pos[:, None], axis=-1)
        gaps.append(d.min(axis=(1, 2)) - radius_a - radius_o)
    min_clearance = np.minimum.reduce(gaps).astype(np.float32)
    min_clearance[~np.isfinite(min_clearance)] = 99.0
    arrays = {
        "agent_pos": agent_pos,
        "agent_vel": agent_vel.astype(np.float32),
        "obstacle_pos": obstacle_pos,
        "obstacle_vel": obstacle_vel,
        "obstacle_static": obstacle_static,
        "goals": goals,
        "formation_error": formation_error,
        "min_clearance": min_clearance,
    }
    meta = {
        "method": method,
        "scenario": scenario,
        "seed": int(seed),
        "episode": int(episode),
        "dt": float(dt),
        "agent_radius": radius_a,
        "obstacle_radius": radius_o,
        "bound": bound,
        "field_half": half,
        "offsets": offsets.tolist(),
        "outcome": outcome,
        "time_s": round(num_steps * dt, 6),
        "collision": collision,
    }
    return arrays, meta


def write_synthetic(path: str | Path, **kwargs: Any) -> Path:
    arrays, meta = synthetic_episode(**kwargs)
    return write_recording(path, meta=meta, **arrays)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dashboards.synthetic", description=__doc__)
    ap.add_argument("out", type=Path)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--obstacles", type=int, default=12)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--methods", default="mappo,orca_f,apf_f")
    a = ap.parse_args(argv)
    for ep in range(a.episodes):
        for k, m in enumerate(a.methods.split(",")):
            p = write_synthetic(
                a.out / m / f"episode_{ep:03d}.npz",
                num_steps=a.steps,
                num_agents=a.agents,
                num_obstacles=a.obstacles,
                seed=ep,
                episode=ep,
                method=m,
                wobble=0.3 * k,
                collide_at=a.steps // 2 if (m == "apf_f" and ep == 0) else None,
            )
            print(p)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
