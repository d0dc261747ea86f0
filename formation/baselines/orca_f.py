"""ORCA-F (SPEC 9): ORCA picks, from what the agent senses, the velocity nearest to a formation-aware
preferred velocity.

preferred velocity = clip(goal-seeking velocity toward the slot (slowing down near it)
                          + formation_gain * consensus velocity v_f, max_speed)

Agents share responsibility (half each); dynamic and static obstacle discs get the full responsibility
from the agent, with their own time horizon; the nearest wall points keep the agent centre inside
the bound. Everything comes from the observation (docs/CONTRACTS.md): the learned policy's sensing radius, and
the env's K entities (16; the shipped learned policies see their trained 8, docs/baselines.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from formation.baselines.orca import OrcaParams, orca_velocities
from formation.env.geometry import clip_norm
from formation.policies.base import Policy


def own_velocity(own: torch.Tensor) -> torch.Tensor:
    """The agent's current velocity from the observation's speed and heading."""
    speed, heading = own[..., 2], own[..., 3]
    return torch.stack([speed * heading.cos(), speed * heading.sin()], -1)


def goal_velocity(goal: torch.Tensor, gain: float, max_speed: float) -> torch.Tensor:
    """gain * (goal - p), saturated at max_speed: full speed far away, a linear slow-down within
    max_speed / gain metres of the slot."""
    return clip_norm(gain * goal, max_speed)


class OrcaFPolicy(Policy):
    """ORCA with a goal + consensus preferred velocity, batched over all agents of all worlds. Build it with
    :func:`formation.baselines.make_baseline`, which fills what ``cfg`` leaves out from conf/method/orca_f.yaml
    (the ``cfg.get`` fallbacks here are the untuned starting values)."""

    name = "orca_f"

    def __init__(self, cfg: Mapping[str, Any], env_cfg: Any):
        self.max_speed = float(env_cfg.max_speed)
        self.goal_gain = float(cfg.get("goal_gain", 1.0))
        self.formation_gain = float(cfg.get("formation_gain", 1.0))
        sensing = float(env_cfg.sensing_radius)
        self.params = OrcaParams(
            time_step=float(env_cfg.dt),
            # the sensing radius unless a smaller distance is set: a robot sees no further, nor should ORCA-F ignore
            # what the learned policy sees (a pinned 6 m ignored env.sensing_radius=8)
            neighbor_dist=sensing if cfg.get("neighbor_dist") is None else min(float(cfg["neighbor_dist"]), sensing),
            max_neighbors=int(cfg.get("max_neighbors", 10)),
            time_horizon=float(cfg.get("time_horizon", 5.0)),
            time_horizon_obst=float(cfg.get("time_horizon_obst", 5.0)),
            time_horizon_wall=float(cfg.get("time_horizon_wall", 0.5)),
            radius=float(env_cfg.agent_radius),
            obstacle_radius=float(env_cfg.obstacle_radius),
            max_speed=self.max_speed,
            agent_margin=float(cfg.get("agent_margin", 0.0)),
            obstacle_margin=float(cfg.get("obstacle_margin", 0.0)),
            wall_margin=float(cfg.get("wall_margin", 0.0)),
            obstacles_hard=bool(cfg.get("obstacles_hard", True)),
        )

    def preferred_velocity(self, own: torch.Tensor) -> torch.Tensor:
        """clip(goal velocity + formation_gain * v_f, max_speed), [B, N, 2]."""
        pref = goal_velocity(own[..., 0:2], self.goal_gain, self.max_speed)
        pref = pref + self.formation_gain * own[..., 4:6]
        return clip_norm(pref, self.max_speed)

    @torch.no_grad()
    def act(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        own, ent, kind = obs["own"], obs["entities"], obs["entity_kind"]
        B, N, K = kind.shape
        pref = self.preferred_velocity(own)
        vel = orca_velocities(
            own_velocity(own).reshape(B * N, 2), pref.reshape(B * N, 2),
            ent[..., 0:2].reshape(B * N, K, 2), ent[..., 2:4].reshape(B * N, K, 2), kind.reshape(B * N, K),
            self.params,
        )
        return clip_norm(vel.reshape(B, N, 2).to(own.dtype), self.max_speed)

    def reset(self, done_mask: torch.Tensor | None = None) -> None:
        """Stateless: nothing to forget."""
