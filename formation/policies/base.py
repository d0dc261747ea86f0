"""The common interface of every method (learned policies and baselines)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping

import torch


class Policy(ABC):
    """A controller for all agents of a batch of worlds.

    ``act`` maps the environment observation dict (see docs/CONTRACTS.md) to actions: a LongTensor
    ``[B, N]`` of discrete indices in 0..39 or a FloatTensor ``[B, N, 2]`` of world-frame velocities.
    ``reset`` is called with the ``[B]`` mask of worlds whose episode just ended.
    """

    name: str = "policy"

    @abstractmethod
    def act(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Return the actions for every agent of every world."""

    def reset(self, done_mask: torch.Tensor | None = None) -> None:  # noqa: B027 - optional hook
        """Forget per-episode state of the worlds in ``done_mask`` (all when None)."""

    def seed(self, seed: int) -> None:  # noqa: B027 - optional hook
        """Seed the method's own randomness, if it has any (evaluation calls it with the episodes' seed)."""
