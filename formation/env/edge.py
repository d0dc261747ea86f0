"""Available actions at the field edge (beyond the paper; ``method=ours_edge`` and the exported runtime)."""

from __future__ import annotations

from typing import Any

import torch

from formation.env.world import ENTITY_WALL


class EdgeMask:
    """A move is unavailable when one step of it would carry the agent's centre towards an out-of-bounds line
    and to within ``margin`` of it (or across it).

    The lines come from the agent's own observation (the sensed wall entities: the nearest point of each
    line within range), so the mask is as decentralised as the policy. Standing still, and moving along or away
    from every line, are always available.
    The step is the commanded velocity times dt; ``margin`` (m) is kept free between the stepped centre and
    the line, for what the observation does not tell: noise on the sensed wall position, a command executed a
    decision late, the Mecanum wheels' lag behind the command. It assumes the agent is inside the field:
    past a line, the sensed nearest point lies behind the agent and the mask cannot tell (the episode has
    ended by then in the env; on a robot, keep the margin larger than the overshoot).
    """

    DEFAULT_MARGIN = 0.2  # m: covers 0.05 m of position noise and one late decision (docs/evaluation.md)

    def __init__(self, action_table: torch.Tensor, dt: float, margin: float = DEFAULT_MARGIN) -> None:
        if not margin >= 0:
            raise ValueError(f"edge_margin={margin}: must be >= 0 (metres kept free before the field edge)")
        self.action_table = action_table.float()  # [A, 2] world velocity of each world action index
        self.dt = float(dt)
        self.margin = float(margin)

    @classmethod
    def for_env(cls, env_cfg: Any, margin: float = DEFAULT_MARGIN) -> EdgeMask:
        """The mask for an environment config's action table and decision step."""
        return cls(env_cfg.action_table(), env_cfg.dt, margin)

    def unavailable(self, entities: torch.Tensor, kind: torch.Tensor) -> torch.Tensor:
        """Bool ``[M, A]`` over world action indices; entities ``[M, K, 4]`` (world axes), kind ``[M, K]``."""
        v = self.action_table.to(entities.device)  # [A, 2]
        w = entities[..., :2].float()
        # The lines are axis-aligned: take the wall's normal as the dominant axis of its sensed point, so that
        # noise on the other coordinate cannot turn a move along the wall into one towards it.
        axis = w.abs().argmax(dim=-1, keepdim=True)
        u = torch.zeros_like(w).scatter(-1, axis, w.gather(-1, axis).sign())
        d = (w * u).sum(-1)  # distance to the line along its normal
        outward = torch.einsum("ad,mkd->mak", v, u) * self.dt  # [M, A, K]: step towards each entity
        # a move towards a line may not end within margin of it; moves along (up to float error) or away may
        closer = (outward > 1e-6) & (outward > (d - self.margin).unsqueeze(1)) & (kind == ENTITY_WALL).unsqueeze(1)
        bad = closer.any(-1)
        return bad & ~bad.all(-1, keepdim=True)  # an action table without standing still: never mask a row empty
