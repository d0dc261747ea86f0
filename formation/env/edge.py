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
    decision late, the Mecanum wheels' lag behind the command.
    """

    def __init__(self, action_table: torch.Tensor, dt: float, margin: float = 0.2) -> None:
        self.action_table = action_table.float()  # [A, 2] world velocity of each world action index
        self.dt = float(dt)
        self.margin = float(margin)

    @classmethod
    def for_env(cls, env_cfg: Any, margin: float = 0.2) -> EdgeMask:
        """The mask for an environment config's action table and decision step."""
        return cls(env_cfg.action_table(), env_cfg.dt, margin)

    def unavailable(self, entities: torch.Tensor, kind: torch.Tensor) -> torch.Tensor:
        """Bool ``[M, A]`` over world action indices; entities ``[M, K, 4]`` (world axes), kind ``[M, K]``."""
        v = self.action_table.to(entities.device)  # [A, 2]
        w = entities[..., :2].float()
        d = w.norm(dim=-1)
        u = w / d.clamp_min(1e-9).unsqueeze(-1)
        outward = torch.einsum("ad,mkd->mak", v, u) * self.dt  # [M, A, K]: step towards each entity
        # a move towards a line may not end within margin of it; moves along (up to float error) or away may
        closer = (outward > 1e-6) & (outward > (d - self.margin).unsqueeze(1)) & (kind == ENTITY_WALL).unsqueeze(1)
        return closer.any(-1)
