"""A thin PPO subclass: value normalisation (PopArt), loss sanity checks, an optional KL anchor and shield loss.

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


class ActorAuxLoss:
    """Auxiliary actor losses added to each PPO minibatch: a KL anchor and a shield loss, each optional.

    rsl-rl 5.5.2's PPO.update has one slot for an auxiliary actor loss, the one its symmetry extension uses
    (``augment_batch``, ``compute_loss``, ``use_mirror_loss``, ``mirror_loss_coeff``); this object fills that
    slot, so the update itself stays rsl-rl's. Both terms read the distribution PPO.update has just computed
    for the minibatch, so neither draws a sample or moves the RNG stream.

    * **Anchor** (``train.anchor_kl``): ``anchor_coef`` x KL(reference || actor). A fine-tune that starts from a
      good policy (the distilled one) drifts away from it under the paper's reward (docs/training.md, Session
      10); this keeps it near the frozen reference unless the advantages pay for the move (as DAPG /
      BC-regularised PPO). The forward KL is the reference's cross-entropy under the actor up to a constant:
      behaviour cloning of the reference, weighted by its own confidence.
    * **Shield loss** (``train.shield_loss``): ``shield_coef`` x mean over rows of -log(1 - P(vetoed)), where
      P(vetoed) is the probability the actor puts on the moves a method's masks would remove (the
      observation's ``vetoed`` group, which the actor does not apply). The policy acts unmasked, as at run
      time, and PPO's reward stays the paper's; the term only teaches it to leave the vetoed moves, which the
      masked logits of ``method=ours_shield`` training cannot (a masked logit gets no gradient). With such a
      masked method the policy acts behind its masks and the term reads the logits before them
      (``EntityActor.raw_logits``): PPO trains the masked policy, and the term teaches the unmasked one to leave
      the vetoed moves, whose logits PPO's loss does not reach.
    """

    use_mirror_loss = True
    mirror_loss_coeff = 1.0  # each term carries its own coefficient

    def __init__(self, reference: nn.Module | None = None, anchor_coef: float = 0.0, shield_coef: float = 0.0) -> None:
        for name, coef in (("KL anchor", anchor_coef), ("shield loss", shield_coef)):
            if not (math.isfinite(coef) and coef >= 0):
                raise ValueError(f"{name} coefficient must be a number >= 0, got {coef}")
        if (reference is None) != (anchor_coef == 0):
            raise ValueError("the KL anchor needs both a reference actor and a coefficient > 0")
        if reference is None and shield_coef == 0:
            raise ValueError("an auxiliary loss with neither a KL anchor nor a shield loss does nothing")
        self.reference = reference
        if reference is not None:
            reference.eval()
            for p in reference.parameters():
                p.requires_grad_(False)
        self.anchor_coef, self.shield_coef = float(anchor_coef), float(shield_coef)
        self.reset_stats()

    def reset_stats(self) -> None:
        self.sums = {"anchor_kl": 0.0, "shield": 0.0, "vetoed_mass": 0.0}
        self.count = 0

    def augment_batch(self, batch: object, original_batch_size: int) -> None:
        """No augmentation: the slot's other use."""

    def compute_loss(self, actor: nn.Module, batch: object, original_batch_size: int) -> torch.Tensor:
        # The actor's distribution holds this minibatch's log-probabilities (PPO.update just ran it).
        new = actor.output_distribution_params[0][:original_batch_size]  # type: ignore[attr-defined]
        obs = batch.observations  # type: ignore[attr-defined]
        loss = new.new_zeros(())
        if self.reference is not None:
            with torch.no_grad():  # logits, not a forward pass: that would draw a sample and move the RNG stream
                old = torch.log_softmax(self.reference.masked_logits(obs).float(), dim=-1)[:original_batch_size]  # type: ignore[operator]
            kl = actor.get_kl_divergence((old,), (new,)).mean()  # type: ignore[attr-defined]
            loss = loss + self.anchor_coef * kl
            self.sums["anchor_kl"] += float(kl.detach())
        if self.shield_coef > 0:
            if "vetoed" not in obs.keys():
                raise ValueError("the shield loss needs the observation's 'vetoed' moves (RslFormationEnv(advise=...))")
            vetoed = obs["vetoed"][:original_batch_size]
            log_p = new
            if "unavailable" in obs.keys():  # trained behind masks: the vetoes are learned by the unmasked logits
                log_p = torch.log_softmax(actor.raw_logits[:original_batch_size].float(), dim=-1)  # type: ignore[union-attr]
            shield, mass = shield_loss(log_p, vetoed)
            loss = loss + self.shield_coef * shield
            self.sums["shield"] += float(shield.detach())
            self.sums["vetoed_mass"] += float(mass)
        self.count += 1
        return loss

    def mean_stats(self) -> dict[str, float]:
        """The terms in use, averaged over the update's minibatches (logged as ``Loss/<name>``)."""
        used = (["anchor_kl"] if self.reference is not None else []) + (
            ["shield", "vetoed_mass"] if self.shield_coef > 0 else [])
        return {k: self.sums[k] / max(self.count, 1) for k in used}


def shield_loss(log_p: torch.Tensor, vetoed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean over rows of -log(1 - P(vetoed)), and the mean vetoed probability itself (for the log).

    ``log_p`` ``[B, 40]`` log-probabilities, ``vetoed`` bool ``[B, 40]``. Computed as
    -log(sum of allowed probabilities) by logsumexp, so it stays finite while the allowed mass is tiny. A row
    whose every move is vetoed has nothing to teach and counts zero (the masks never leave a row empty: where
    every move is unsafe, the shield keeps those of largest clearance).
    """
    allowed = log_p.masked_fill(vetoed, float("-inf"))
    log_allowed = torch.logsumexp(allowed, dim=-1)
    some = (~vetoed).any(dim=-1)
    per_row = torch.where(some, -log_allowed, torch.zeros_like(log_allowed))
    mass = (log_p.exp() * vetoed).sum(dim=-1)
    return per_row.mean(), mass.detach().mean()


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

    def set_aux_loss(self, reference: nn.Module | None = None, anchor_coef: float = 0.0,
                     shield_coef: float = 0.0) -> None:
        """Add the KL anchor and/or the shield loss to every minibatch loss (see :class:`ActorAuxLoss`)."""
        if self.symmetry is not None and not isinstance(self.symmetry, ActorAuxLoss):
            raise ValueError("the KL anchor and the shield loss use rsl-rl's symmetry loss slot: they cannot run "
                             "with symmetry_cfg")
        self.symmetry = ActorAuxLoss(reference, anchor_coef, shield_coef)  # type: ignore[assignment]

    def update(self) -> dict[str, float]:
        aux = self.symmetry if isinstance(self.symmetry, ActorAuxLoss) else None
        if aux is not None:
            aux.reset_stats()
        losses = super().update()
        if aux is not None:
            losses.pop("symmetry")
            losses.update(aux.mean_stats())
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
