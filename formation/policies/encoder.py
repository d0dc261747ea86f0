"""Obstacle encoders: variable-length entity lists to a fixed-size latent.

Entities arrive right-padded and sorted FAR TO NEAR (docs/CONTRACTS.md): row ``m`` has
``count[m]`` valid entries at indices ``0..count-1``, the nearest at ``count-1``, zeros after.

* :class:`LSTMEncoder` (method=ours): one ``nn.LSTM`` pass over the padded sequence, output
  gathered at each row's last valid index. The LSTM is causal, so padding after that index cannot
  change it (padding-invariant by construction); rows with no entity give zeros. This is 1.5-2.5x
  faster than ``pack_padded_sequence`` on this CPU (PERF-NOTES.md). Columns beyond the batch's
  largest count are dropped before the LSTM (exact, and cheap in sparse stages).
* :class:`NearestEncoder` (method=mappo ablation): the nearest entity's 4 (6) features, zeros if none.
"""

from __future__ import annotations

import warnings

import torch
import torch.nn as nn

APPROACH_HORIZON = 5.0  # s: times of closest approach are clipped here (an entity's approach beyond is not urgent)


def entity_feature_dim(approach: bool) -> int:
    """Features per entity the encoders see: position and velocity, plus t* and the miss distance."""
    return 6 if approach else 4


class _EntityFeatures(nn.Module):
    """Fixed scaling (and optional relative velocity and closest-approach features) of raw entities ``[M, K, 4]``.

    ``approach``: two more features per entity from its position p relative to the agent and its
    velocity v relative to the agent's: the time of closest approach ``t* = clip(-p.v / |v|^2, 0, H)``
    (divided by H) and the distance then, ``|p + v t*|`` (divided by the position scale). They are what
    CADRL-style avoidance reasons with, rotation-invariant, and cost the LSTM nothing to learn."""

    def __init__(self, position_scale: float, velocity_scale: float, relative_velocity: bool,
                 approach: bool = False) -> None:
        super().__init__()
        self.relative_velocity = relative_velocity
        self.approach = approach
        self.dim = entity_feature_dim(approach)
        scale = [1.0 / position_scale] * 2 + [1.0 / velocity_scale] * 2
        scale += [1.0 / APPROACH_HORIZON, 1.0 / position_scale] if approach else []
        self.register_buffer("scale", torch.tensor(scale))

    def forward(self, entities: torch.Tensor, own_velocity: torch.Tensor | None) -> torch.Tensor:
        x = entities
        if not (self.relative_velocity or self.approach):
            return x * self.scale
        # (padding rows become non-zero below, which is harmless: nothing after a row's last valid entry
        # reaches the output)
        rel = x[..., 2:4] - own_velocity.unsqueeze(1) if own_velocity is not None else x[..., 2:4]
        if self.relative_velocity and own_velocity is not None:
            x = torch.cat([x[..., :2], rel], dim=-1)
        if self.approach:
            p = entities[..., :2]
            t = (-(p * rel).sum(-1) / (rel.square().sum(-1) + 1e-9)).clamp(0.0, APPROACH_HORIZON)
            miss = (p + rel * t.unsqueeze(-1)).norm(dim=-1)
            x = torch.cat([x, t.unsqueeze(-1), miss.unsqueeze(-1)], dim=-1)
        return x * self.scale


_BF16_LSTM: dict[str, bool] = {}
_BF16_FALLBACK = "bf16 autocast of the LSTM is not supported"


def bf16_lstm_supported(device_type: str) -> bool:
    """Whether ``nn.LSTM`` runs under bf16 autocast on this device (probed once, forward and backward).

    On CPUs without AVX-512 (e.g. AVX2-only AMD EPYC), oneDNN cannot build its bf16 LSTM primitive and raises
    "could not create a primitive descriptor"; the encoder then runs the LSTM in fp32 instead."""
    if device_type not in _BF16_LSTM:
        with torch.inference_mode(False), torch.enable_grad():  # the probe needs autograd, even inside evaluation
            lstm = nn.LSTM(2, 2, batch_first=True).to(device_type)
            try:
                with torch.autocast(device_type=device_type, dtype=torch.bfloat16):
                    out, _ = lstm(torch.zeros(1, 1, 2, device=device_type))
                out.float().sum().backward()
                _BF16_LSTM[device_type] = True
            except RuntimeError:
                _BF16_LSTM[device_type] = False
                # Every run that probes says so, a sweep's later jobs too: an "always" rule for this one
                # message, appended so that the user's own filters (ignore, error) still come first.
                warnings.filterwarnings("always", message=_BF16_FALLBACK, category=UserWarning, append=True)
                warnings.warn(f"{_BF16_FALLBACK} on this {device_type} (oneDNN needs AVX-512 for it): network.bf16 "
                              "is ignored, the LSTM runs in fp32 (slower, as accurate)", stacklevel=3)
    return _BF16_LSTM[device_type]


def reprobe_bf16_lstm() -> None:
    """Forget the probe's answer, so that the next bf16 forward probes again.

    The probe's ``nn.LSTM`` initialises its weights from torch's global generator. A training run that is the
    first in its process draws those numbers at its first forward; clearing the answer when a run seeds torch
    makes every later run in the same process (a Hydra multirun, a test session) draw them at the same point, so
    the same seed gives the same run, and the runs that made the shipped policies keep their random stream."""
    _BF16_LSTM.clear()


class LSTMEncoder(nn.Module):
    """LSTM over the far-to-near entity sequence; returns the state after the nearest entity."""

    def __init__(
        self,
        hidden_size: int = 128,
        position_scale: float = 6.0,
        velocity_scale: float = 1.0,
        relative_velocity: bool = False,
        bf16: bool = False,
        trim_padding: bool = True,
        approach_features: bool = False,
    ) -> None:
        super().__init__()
        self.out_dim = hidden_size
        self.features = _EntityFeatures(position_scale, velocity_scale, relative_velocity, approach_features)
        self.lstm = nn.LSTM(self.features.dim, hidden_size, batch_first=True)
        self.bf16 = bf16
        self.trim_padding = trim_padding

    def forward(
        self, entities: torch.Tensor, count: torch.Tensor, own_velocity: torch.Tensor | None = None
    ) -> torch.Tensor:
        count = count.reshape(-1).long()
        m = entities.shape[0]
        if self.trim_padding and not torch.jit.is_tracing():
            kmax = int(count.max()) if m > 0 else 0
            if kmax == 0:
                return entities.new_zeros(m, self.out_dim)
            entities = entities[:, :kmax]
        x = self.features(entities, own_velocity)
        bf16 = self.bf16 and bf16_lstm_supported(x.device.type)
        with torch.autocast(device_type=x.device.type, dtype=torch.bfloat16, enabled=bf16):
            out, _ = self.lstm(x)
        out = out.float()
        idx = (count - 1).clamp(min=0, max=out.shape[1] - 1)
        last = out.gather(1, idx.view(m, 1, 1).expand(m, 1, self.out_dim)).squeeze(1)
        return last * (count > 0).unsqueeze(-1).to(last.dtype)


class NearestEncoder(nn.Module):
    """The single nearest entity's (scaled) features; zeros when nothing is sensed."""

    def __init__(
        self,
        position_scale: float = 6.0,
        velocity_scale: float = 1.0,
        relative_velocity: bool = False,
        approach_features: bool = False,
        **_: object,
    ) -> None:
        super().__init__()
        self.features = _EntityFeatures(position_scale, velocity_scale, relative_velocity, approach_features)
        self.out_dim = self.features.dim

    def forward(
        self, entities: torch.Tensor, count: torch.Tensor, own_velocity: torch.Tensor | None = None
    ) -> torch.Tensor:
        count = count.reshape(-1).long()
        m = entities.shape[0]
        idx = (count - 1).clamp(min=0, max=entities.shape[1] - 1)
        nearest = entities.gather(1, idx.view(m, 1, 1).expand(m, 1, entities.shape[-1]))  # [M, 1, 4]
        x = self.features(nearest, own_velocity).squeeze(1)
        return x * (count > 0).unsqueeze(-1).to(x.dtype)


def make_encoder(kind: str, **kwargs: object) -> LSTMEncoder | NearestEncoder:
    """Build an encoder by name: ``lstm`` (ours) or ``nearest`` (mappo ablation)."""
    if kind == "lstm":
        return LSTMEncoder(**kwargs)  # type: ignore[arg-type]
    if kind == "nearest":
        return NearestEncoder(**kwargs)  # type: ignore[arg-type]
    raise ValueError(f"unknown encoder '{kind}' (expected 'lstm' or 'nearest')")
