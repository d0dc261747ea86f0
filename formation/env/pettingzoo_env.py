"""PettingZoo ParallelEnv view of one world, so the environment can be taken to other MARL libraries.

Each agent observes a flat float32 vector [own (6), entities (4K, far to near, zero padded), count (1)] and
acts with Discrete(40). The batched torch env underneath runs a single world, and it does auto-reset
(SAME_STEP): on the step that ends an episode it has already started the next one, so this view reports that
step's info["final_obs"] as the agents' last observation and ends all agents; the next reset() starts that
next episode (k + 1 of the seed) afresh through options["episode_ids"], or episode 0 of a new seed.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from pettingzoo import ParallelEnv

from formation.env.config import EnvConfig
from formation.env.rng import check_seed
from formation.env.world import CAUSES, ENTITY_DIM, OWN_DIM, FormationEnv


class FormationParallelEnv(ParallelEnv):
    metadata = {"name": "formation_v0", "render_modes": []}

    def __init__(self, cfg: EnvConfig, seed: int = 0):
        self._env = FormationEnv(cfg, num_envs=1, seed=seed)
        self.possible_agents = [f"agent_{i}" for i in range(cfg.num_agents)]
        self.agents: list[str] = []
        dim = OWN_DIM + ENTITY_DIM * cfg.max_entities + 1
        self._obs_space = gym.spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)
        self._act_space = gym.spaces.Discrete(cfg.num_actions)
        self._episode = 0
        self._last: dict[str, np.ndarray] = {}

    def observation_space(self, agent: str) -> gym.Space:
        return self._obs_space

    def action_space(self, agent: str) -> gym.Space:
        return self._act_space

    def _flat(self, obs: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
        own, ent, cnt = obs["own"][0], obs["entities"][0], obs["entity_count"][0]
        flat = torch.cat([own, ent.flatten(1), cnt.unsqueeze(-1).float()], -1).numpy().astype(np.float32)
        return {a: flat[i] for i, a in enumerate(self.possible_agents)}

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        if seed is not None:
            self._env.seed = check_seed(seed)  # a whole number in [0, 2**32), as FormationEnv.reset takes
            self._episode = 0
        obs, _ = self._env.reset(options={"episode_ids": torch.tensor([self._episode])})
        self._episode += 1
        self.agents = list(self.possible_agents)
        self._last = self._flat(obs)
        return dict(self._last), {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("no episode is running: call reset() first (an episode ends all agents at once)")
        missing = [a for a in self.agents if a not in actions]
        unknown = [a for a in actions if a not in self.possible_agents]
        if missing or unknown:  # a default move for a forgotten agent would pass silently
            raise ValueError(f"actions need one entry per agent {self.agents}: "
                             + "; ".join(x for x in (missing and f"missing {missing}", unknown and f"unknown {unknown}")
                                         if x))
        picked = []
        for a in self.possible_agents:
            v = np.asarray(actions[a])
            if v.shape != () or not np.issubdtype(v.dtype, np.integer):  # int(2.7) would be move 2
                raise ValueError(f"actions[{a!r}]={actions[a]!r}: one whole action index 0..{self._act_space.n - 1}")
            picked.append(int(v))
        act = torch.tensor([picked], dtype=torch.int64)
        obs, reward, term, trunc, info = self._env.step(act)
        done = bool(info["done"][0])
        flat = self._flat(info["final_obs"]) if done else self._flat(obs)
        r = float(reward[0])
        infos: dict[str, dict] = {a: {} for a in self.agents}
        if done:
            cause = CAUSES[int(info["episode"]["cause"][0])]
            infos = {a: {"cause": cause} for a in self.agents}
        out = ({a: flat[a] for a in self.agents}, {a: r for a in self.agents},
               {a: bool(term[0]) for a in self.agents}, {a: bool(trunc[0]) for a in self.agents}, infos)
        if done:
            self.agents = []
        return out

    def close(self) -> None:
        pass
