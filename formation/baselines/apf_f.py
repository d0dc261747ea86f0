"""APF-F (SPEC 9): artificial potential fields with a formation term.

v = clip(v_att + sum_j v_rep,j + formation_gain * v_f, max_speed)

* attraction: goal_gain * (goal - p), saturated at max_speed (the gradient of a quadratic potential
  near the slot, of a conic one far away);
* repulsion (Khatib's classic inverse-distance field): for an entity at body gap rho below its
  influence distance rho0, k * (1/rho - 1/rho0) / rho^2 pushing directly away from it; exactly zero
  for rho >= rho0. The gap is the centre distance minus both radii for agents and obstacles, the
  centre distance to the bound line for wall points (the bound limits the centre);
* formation: the consensus velocity v_f of the observation.

Known failure modes (the paper reports APF-F as the weakest baseline): local minima where attraction
and repulsion cancel (an obstacle straight between an agent and its slot, or the formation term
holding an agent behind an obstacle), and oscillation in narrow passages or next to an obstacle that
moves across the agent's path. Nothing here tries to escape them: that is the method.
Only the observation is used: the learned policy's sensing radius, and the env's K entities (16; the shipped
learned policies see their trained 8, docs/baselines.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from formation.baselines.orca import KIND_AGENT, KIND_DYNAMIC, KIND_STATIC, KIND_WALL
from formation.baselines.orca_f import goal_velocity
from formation.env.geometry import clip_norm
from formation.policies.base import Policy


def repulsion(rel_pos: torch.Tensor, gap: torch.Tensor, gain: torch.Tensor, influence: torch.Tensor,
              min_gap: float = 0.05) -> torch.Tensor:
    """Khatib repulsion velocity from each entity, [..., K, 2]: gain * (1/rho - 1/rho0) / rho^2 along
    -rel_pos/|rel_pos| when rho < rho0, zero otherwise. rho is clamped at min_gap (contact)."""
    rho = gap.clamp_min(min_gap)
    magnitude = gain * (1.0 / rho - 1.0 / influence) / (rho * rho)
    magnitude = torch.where(gap < influence, magnitude, torch.zeros_like(magnitude))
    direction = -rel_pos / rel_pos.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    return magnitude.unsqueeze(-1) * direction


class ApfFPolicy(Policy):
    """Goal attraction + inverse-distance repulsion + consensus, clipped to the maximum speed. Build it with
    :func:`formation.baselines.make_baseline`, which fills what ``cfg`` leaves out from conf/method/apf_f.yaml
    (the ``cfg.get`` fallbacks here are the untuned starting values)."""

    name = "apf_f"

    def __init__(self, cfg: Mapping[str, Any], env_cfg: Any):
        self.max_speed = float(env_cfg.max_speed)
        self.agent_radius = float(env_cfg.agent_radius)
        self.obstacle_radius = float(env_cfg.obstacle_radius)
        self.goal_gain = float(cfg.get("goal_gain", 1.0))
        self.formation_gain = float(cfg.get("formation_gain", 1.0))
        self.min_gap = float(cfg.get("min_gap", 0.05))
        # Gain and influence distance per entity kind (index = kind code; 0 = padding, never repels).
        self.gain = torch.tensor([0.0, float(cfg.get("agent_gain", 0.2)), float(cfg.get("dynamic_gain", 1.0)),
                                  float(cfg.get("static_gain", 1.0)), float(cfg.get("wall_gain", 1.0))])
        self.influence = torch.tensor([1.0, float(cfg.get("agent_influence", 0.5)),
                                       float(cfg.get("dynamic_influence", 1.5)),
                                       float(cfg.get("static_influence", 1.5)),
                                       float(cfg.get("wall_influence", 1.0))])

    def repulsive_velocity(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Sum of the repulsions of every sensed entity, [B, N, 2]."""
        ent, kind = obs["entities"], obs["entity_kind"]
        rel = ent[..., 0:2]
        dist = rel.norm(dim=-1)
        r = self.agent_radius
        combined = torch.where(kind == KIND_AGENT, 2 * r, r + self.obstacle_radius)
        gap = torch.where(kind == KIND_WALL, dist, dist - combined)
        gain = self.gain.to(rel)[kind]
        influence = self.influence.to(rel)[kind]
        valid = (kind == KIND_AGENT) | (kind == KIND_DYNAMIC) | (kind == KIND_STATIC) | (kind == KIND_WALL)
        rep = repulsion(rel, gap, gain, influence, self.min_gap) * valid.unsqueeze(-1)
        return rep.sum(-2)

    @torch.no_grad()
    def act(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        own = obs["own"]
        v = goal_velocity(own[..., 0:2], self.goal_gain, self.max_speed)
        v = v + self.repulsive_velocity(obs) + self.formation_gain * own[..., 4:6]
        return clip_norm(v, self.max_speed)

    def reset(self, done_mask: torch.Tensor | None = None) -> None:
        """Stateless: nothing to forget."""
