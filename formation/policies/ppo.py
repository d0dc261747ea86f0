"""A thin PPO subclass: value normalisation (PopArt), loss sanity checks and an optional KL anchor.

Everything else (rollouts, GAE, the clipped surrogate, minibatching) is rsl-rl's PPO unchanged.
"""

from __future__ import annotations

import math

import torch
from rsl_rl.algorithms import PPO
from tensordict import TensorDict
from torch import nn


class NonFiniteLossError(ValueError):
    """A PPO loss or parameter became NaN or inf."""


class ReferenceKL:
    """KL(reference || actor) on each minibatch's observations, added to the PPO loss times ``coef``.

    A fine-tune that starts from a good policy (the distilled one) drifts away from it under the paper's
    reward (docs/training.md, Session 10); this term keeps it near the frozen reference unless the
    advantages pay for the move (as DAPG / BC-regularised PPO). rsl-rl 5.5.2's PPO.update has one slot
    for an auxiliary actor loss, the one its symmetry extension uses (``augment_batch``, ``compute_loss``,
    ``use_mirror_loss``, ``mirror_loss_coeff``); this object fills that slot, so the update itself stays
    rsl-rl's. The forward KL is the reference's cross-entropy under the actor up to a constant: behaviour
    cloning of the reference, weighted by its own confidence.
    """

    use_mirror_loss = True

    def __init__(self, reference: nn.Module, coef: float) -> None:
        if not (math.isfinite(coef) and coef > 0):
            raise ValueError(f"KL anchor coefficient must be a positive number, got {coef}")
        self.reference = reference.eval()
        for p in self.reference.parameters():
            p.requires_grad_(False)
        self.mirror_loss_coeff = float(coef)

    def augment_batch(self, batch: object, original_batch_size: int) -> None:
        """No augmentation: the slot's other use."""

    def compute_loss(self, actor: nn.Module, batch: object, original_batch_size: int) -> torch.Tensor:
        # The actor's distribution holds this minibatch's log-probabilities (PPO.update just ran it).
        new = tuple(p[:original_batch_size] for p in actor.output_distribution_params)  # type: ignore[attr-defined]
        with torch.no_grad():  # logits, not a forward pass: that would draw a sample and move the RNG stream
            logits = self.reference.masked_logits(batch.observations)  # type: ignore[attr-defined,operator]
            old = (torch.log_softmax(logits.float(), dim=-1)[:original_batch_size],)
        return actor.get_kl_divergence(old, new).mean()  # type: ignore[attr-defined]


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

    def set_anchor(self, reference: nn.Module, coef: float) -> None:
        """Add ``coef`` x KL(reference || actor) to every minibatch loss (see :class:`ReferenceKL`)."""
        if self.symmetry is not None and not isinstance(self.symmetry, ReferenceKL):
            raise ValueError("the KL anchor uses rsl-rl's symmetry loss slot: it cannot run with symmetry_cfg")
        self.symmetry = ReferenceKL(reference, coef)  # type: ignore[assignment]

    def update(self) -> dict[str, float]:
        losses = super().update()
        if isinstance(self.symmetry, ReferenceKL):
            losses["anchor_kl"] = losses.pop("symmetry")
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
