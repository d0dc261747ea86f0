"""Density curriculum: obstacle counts grow in small stages, switched by measured success.

Stage ``k`` is a pair ``(n_dynamic, n_static)``. Each world trains on the current stage, except a
fraction ``replay`` of worlds that draw an earlier stage (so easy cases are not forgotten). The
success rate that gates a switch is measured only on episodes that were actually played at the
current stage (counts apply at each world's next reset, so the stage an episode ran under is
tracked per world).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any

import torch


class DensityCurriculum:
    def __init__(
        self,
        stages: Sequence[Sequence[int]],
        num_worlds: int,
        threshold: float = 0.8,
        min_episodes: int = 200,
        window: int = 400,
        replay: float = 0.2,
        seed: int = 0,
    ) -> None:
        if not stages:
            raise ValueError("curriculum needs at least one stage")
        self.stages = [(int(s[0]), int(s[1])) for s in stages]
        self.num_worlds = num_worlds
        self.threshold = threshold
        self.min_episodes = min_episodes
        self.replay = replay
        self.stage = 0
        self.gen = torch.Generator().manual_seed(seed)
        self.assigned = torch.zeros(num_worlds, dtype=torch.long)  # applied at the next reset
        self.active = torch.zeros(num_worlds, dtype=torch.long)  # stage of the running episode
        self.results: deque[float] = deque(maxlen=window)

    @property
    def final(self) -> bool:
        return self.stage == len(self.stages) - 1

    def counts(self, stage: int | None = None) -> tuple[int, int]:
        return self.stages[self.stage if stage is None else stage]

    def assign(self, env: Any) -> None:
        """Draw each world's stage (current or, with probability ``replay``, an earlier one)."""
        stage = torch.full((self.num_worlds,), self.stage, dtype=torch.long)
        if self.stage > 0 and self.replay > 0:
            back = torch.rand(self.num_worlds, generator=self.gen) < self.replay
            earlier = torch.randint(0, self.stage, (self.num_worlds,), generator=self.gen)
            stage = torch.where(back, earlier, stage)
        self.assigned = stage
        table = torch.tensor(self.stages, dtype=torch.long)
        env.set_obstacle_counts(table[stage, 0], table[stage, 1])

    def start(self, env: Any) -> None:
        """Apply the current stage to every world and reset them (call before the first rollout)."""
        self.assign(env)
        self.active = self.assigned.clone()

    def record(self, done: torch.Tensor, success: torch.Tensor) -> None:
        """Record finished episodes (``done``/``success`` are ``[B]`` bool) and roll the stage bookkeeping."""
        if not bool(done.any()):
            return
        cur = done & (self.active == self.stage)
        if bool(cur.any()):
            self.results.extend(success[cur].float().tolist())
        self.active = torch.where(done, self.assigned, self.active)

    @property
    def success_rate(self) -> float:
        return float(sum(self.results) / len(self.results)) if self.results else float("nan")

    def maybe_advance(self, env: Any) -> bool:
        """Move to the next stage when the current one's success rate passes the threshold."""
        if self.final or len(self.results) < self.min_episodes or self.success_rate < self.threshold:
            return False
        self.stage += 1
        self.results.clear()
        self.assign(env)
        return True

    def state_dict(self) -> dict:
        return {"stage": self.stage, "results": list(self.results)}

    def load_state_dict(self, state: dict) -> None:
        self.stage = min(int(state["stage"]), len(self.stages) - 1)
        self.results.clear()
        self.results.extend(float(x) for x in state.get("results", []))
