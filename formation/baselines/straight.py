"""The simplest controller: drive to the goal slot plus the consensus term, with no avoidance.

It is the reference for "what the world does to a method that ignores obstacles" (SPEC 12: 0 % success
in every obstacle scenario, because every obstacle is aimed at the formation) and the smoke test of the
evaluation pipeline on the empty scenario.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from formation.env.geometry import clip_norm
from formation.policies.base import Policy


class StraightPolicy(Policy):
    """v = clip(goal_gain * g + formation_gain * v_f, max_speed), from the observation alone."""

    name = "straight"

    def __init__(self, max_speed: float = 1.0, goal_gain: float = 1.0, formation_gain: float = 1.0):
        self.max_speed, self.goal_gain, self.formation_gain = max_speed, goal_gain, formation_gain

    def act(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        own = obs["own"]
        # Goal velocity saturates at max_speed far away and slows down linearly inside 1 m.
        goal = clip_norm(self.goal_gain * own[..., 0:2], self.max_speed)
        return clip_norm(goal + self.formation_gain * own[..., 4:6], self.max_speed)
