"""Policies: the common :class:`Policy` interface and the learned MAPPO actor (LSTM obstacle encoder).

The learned-model modules (``models``, ``learned``) import rsl-rl; they are loaded lazily so that
baselines can import :class:`Policy` cheaply.
"""

from __future__ import annotations

from typing import Any

from formation.policies.base import Policy

__all__ = ["Policy", "LearnedPolicy", "load_learned_policy"]


def __getattr__(name: str) -> Any:
    if name in ("LearnedPolicy", "load_learned_policy"):
        from formation.policies import learned

        return getattr(learned, name)
    raise AttributeError(f"module 'formation.policies' has no attribute {name!r}")
