"""A thin PPO subclass: value normalisation (PopArt) and loss sanity checks.

Everything else (rollouts, GAE, the clipped surrogate, minibatching) is rsl-rl's PPO unchanged.
"""

from __future__ import annotations

import math

import torch
from rsl_rl.algorithms import PPO
from tensordict import TensorDict


class NonFiniteLossError(ValueError):
    """A PPO loss or parameter became NaN or inf."""


class FormationPPO(PPO):
    """rsl-rl PPO plus PopArt value normalisation (when the critic supports it) and NaN checks."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.base_value_loss_coef = self.value_loss_coef

    def compute_returns(self, obs: TensorDict) -> None:
        super().compute_returns(obs)
        update = getattr(self._raw_critic, "update_value_stats", None)
        if update is not None and getattr(self._raw_critic, "value_norm", False):
            update(self.storage.returns)
            std = float(self._raw_critic.v_std)  # type: ignore[attr-defined]
            # loss on raw values / std^2 == loss on the normalised head
            self.value_loss_coef = self.base_value_loss_coef / (std * std)

    def update(self) -> dict[str, float]:
        losses = super().update()
        bad = [k for k, v in losses.items() if not math.isfinite(v)]
        if bad:
            raise NonFiniteLossError(
                "PPO loss became non-finite ("
                + ", ".join(f"{k}={losses[k]}" for k in bad)
                + "): stopping training"
            )
        for name, p in list(self._raw_actor.named_parameters()) + list(self._raw_critic.named_parameters()):
            if not torch.isfinite(p).all():
                raise NonFiniteLossError(
                    f"parameter '{name}' became non-finite after the update: stopping training"
                )
        return losses
