"""Counter-based random numbers: uniform draws as a pure function of (seed, episode, stream, index).

Episode k of an evaluation with seed s must not depend on the batch size or on the method (SPEC 1). A
stateful generator per world would need a Python loop over worlds at every reset; hashing the counters
instead gives every world its own reproducible stream with batched tensor ops only.
"""

from __future__ import annotations

import numpy as np
import torch

_M32 = 0xFFFFFFFF
SEED_LIMIT = 1 << 32  # seeds enter the hash modulo 2**32: larger ones would replay smaller ones' episodes


def check_seed(seed: object) -> int:
    """`seed` as a Python int, or a one-line ValueError unless it is a whole number (an int or a numpy integer,
    not a bool) in [0, 2**32): the range in which distinct seeds give distinct episodes."""
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < SEED_LIMIT:
        raise ValueError(f"seed={seed!r}: must be a whole number in [0, 2**32)")
    return int(seed)


def _mix32(x: torch.Tensor) -> torch.Tensor:
    """lowbias32 integer hash (C. Wellons), on int64 tensors holding uint32 values."""
    x = x & _M32
    x = x ^ (x >> 16)
    x = (x * 0x7FEB352D) & _M32
    x = x ^ (x >> 15)
    x = (x * 0x846CA68B) & _M32  # product < 2^64; int64 wraps, the low 32 bits stay exact
    x = x ^ (x >> 16)
    return x


def uniform(seed: int, episode: torch.Tensor, stream: int, count: int) -> torch.Tensor:
    """float64 uniforms in (0, 1), shape [len(episode), count], a pure function of its arguments."""
    return uniform_at(seed, episode, stream, torch.arange(count, dtype=torch.int64, device=episode.device))


def uniform_at(seed: int, episode: torch.Tensor, stream: int, index: torch.Tensor) -> torch.Tensor:
    """The draws of `uniform(seed, episode, stream, count)` at the positions `index` [n] only, [len(episode), n].

    Every draw hashes its own counter, so any subset can be computed alone: rejection sampling hashes the
    first few candidates and reaches for the rest only where those fail."""
    episode = episode.to(torch.int64)
    base = _mix32(torch.full_like(episode, (seed * 0x9E3779B9) & _M32) ^ _mix32(episode & _M32))
    base = _mix32(base ^ _mix32(episode >> 32) ^ (stream * 0x85EBCA6B & _M32))
    h = _mix32(base.unsqueeze(-1) + index.to(torch.int64) * 0x2545F491)
    h = _mix32(h ^ (h >> 7) ^ base.unsqueeze(-1))
    return (h.to(torch.float64) + 0.5) / 4294967296.0
