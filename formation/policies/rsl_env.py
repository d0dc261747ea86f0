"""rsl-rl ``VecEnv`` adapter: worlds x agents flattened into one batch of agent rows.

Row ``b * N + i`` is agent ``i`` of world ``b``. Each row gets the team reward and its world's
done flag; the centralised critic sees the world's global ``state`` plus a one-hot agent identity
(rows of one world share a state but are different agents). ``num_actions`` is 1: one stored
index per row (see models.py on the action width). With ``frame="goal"`` the stored index is the
policy's local one and is mapped to the world index here. With action masks (``edge``, ``shield``: a
method such as ours_shield) every observation also carries ``unavailable`` (bool ``[B*N, 40]``, the
policy's local action order), MAPPO's available actions, which the actor applies to its logits. With
``advise`` (``train.shield_loss``) another method's masks go into ``vetoed`` instead, in the same order:
the actor does not apply them, the shield loss reads them (formation.policies.ppo.ActorAuxLoss); a masked
method may be advised by its own masks (the same objects), and then both groups hold the same moves.
"""

from __future__ import annotations

from typing import Any

import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from formation.env.masks import CollisionShield, EdgeMask, unavailable_moves
from formation.policies.models import goal_octant, to_local_mask, to_world_actions


class RslFormationEnv(VecEnv):
    """Wrap a ``FormationEnv`` (docs/CONTRACTS.md) for rsl-rl's OnPolicyRunner."""

    def __init__(
        self, env: Any, reward_scale: float = 1.0, seed: int | None = None, frame: str = "world",
        edge: EdgeMask | None = None, shield: CollisionShield | None = None,
        advise: tuple[EdgeMask | None, CollisionShield | None] | None = None,
    ) -> None:
        self.env = env
        self.num_worlds = int(env.num_envs)
        self.num_agents = int(env.num_agents)
        self.num_envs = self.num_worlds * self.num_agents
        self.num_actions = 1
        self.max_entities = int(env.max_entities)
        self.max_episode_length = int(env.cfg.max_steps)
        self.device = getattr(env, "device", "cpu")
        self.cfg = env.cfg
        self.reward_scale = float(reward_scale)
        self.frame = frame
        self.edge, self.shield = edge, shield
        self.advise = advise
        # advised by its own masks (the same objects): the vetoed moves are the unavailable ones, computed once
        self._advise_is_own = advise is not None and advise[0] is edge and advise[1] is shield
        self.episode_length_buf = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)
        self._agent_id = torch.eye(self.num_agents, device=self.device).repeat(self.num_worlds, 1)
        obs, _ = env.reset(seed=seed)
        self._obs = self.convert_obs(obs)
        self.last_info: dict = {}
        self.last_reward: torch.Tensor = torch.zeros(self.num_worlds, device=self.device)

    def convert_obs(self, obs: dict[str, torch.Tensor]) -> TensorDict:
        """Env observation dict ``[B, N, ...]`` -> TensorDict of ``[B*N, ...]`` rows (copies)."""
        b, n = self.num_worlds, self.num_agents
        own = obs["own"].reshape(b * n, -1).float().clone()
        ent = obs["entities"].reshape(b * n, obs["entities"].shape[-2], 4).float().clone()
        count = obs["entity_count"].reshape(b * n).long().clone()
        state = obs["state"].float().repeat_interleave(n, dim=0)
        groups = {"own": own, "entities": ent, "entity_count": count, "state": state, "agent_id": self._agent_id}
        kind = obs["entity_kind"].reshape(b * n, -1)
        q = goal_octant(own) if self.frame == "goal" else None
        world_bad = unavailable_moves(ent, kind, self.edge, self.shield)
        if world_bad is not None:
            groups["unavailable"] = to_local_mask(world_bad, q)
        if self.advise is not None:
            vetoed = world_bad if self._advise_is_own else unavailable_moves(ent, kind, *self.advise)
            if vetoed is not None:
                groups["vetoed"] = to_local_mask(vetoed, q)
        return TensorDict(groups, batch_size=[b * n], device=self.device)

    def get_observations(self) -> TensorDict:
        return self._obs

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        a = actions.reshape(-1).round().long()
        if self.frame == "goal":  # the policy acts in its goal-aligned frame (models.canonical_own)
            a = to_world_actions(a, goal_octant(self._obs["own"]))
        a = a.view(self.num_worlds, self.num_agents)
        obs, reward, terminated, truncated, info = self.env.step(a)
        done = info.get("done", terminated | truncated).bool()
        n = self.num_agents
        self._obs = self.convert_obs(obs)
        self.last_info = info
        self.last_reward = reward
        rewards = (reward.float() * self.reward_scale).repeat_interleave(n)
        dones = done.repeat_interleave(n).long()
        # bootstrap at time limits only (rsl-rl adds gamma * V(s) to the reward of such steps)
        time_outs = (truncated.bool() & ~terminated.bool()).repeat_interleave(n)
        self.episode_length_buf = torch.where(dones.bool(), 0, self.episode_length_buf + 1)
        return self._obs, rewards, dones, {"time_outs": time_outs}
