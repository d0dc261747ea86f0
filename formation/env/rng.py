"""Counter-based random numbers: uniform draws as a pure function of (seed, episode, stream, index).

Episode k of an evaluation with seed s must not depend on the batch size or on the method (SPEC 1). A
stateful generator per world would need a Python loop over worlds at every reset; hashing the counters
instead gives every world its own reproducible stream with batched tensor ops only.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

_M32 = 0xFFFFFFFF


def _mul_wrap(x: torch.Tensor, c: int) -> torch.Tensor:
    return (x * c) & _M32  # product < 2^64; eager int64 wraps, the low 32 bits stay exact


def _mul_low32(x: torch.Tensor, c: int) -> torch.Tensor:
    """(x * c) & _M32 for x, c < 2^32 without a product past 2^63: signed overflow is undefined in the C++
    torch.compile generates (eager torch wraps). Low 32 bits of x c = low 32 of x_lo c + ((x_hi c) mod 2^16) 2^16."""
    return ((x & 0xFFFF) * c + (((x >> 16) * c) & 0xFFFF) * 65536) & _M32


def _mix32(x: torch.Tensor, mul: Callable[[torch.Tensor, int], torch.Tensor] = _mul_wrap) -> torch.Tensor:
    """lowbias32 integer hash (C. Wellons), on int64 tensors holding uint32 values."""
    x = x & _M32
    x = x ^ (x >> 16)
    x = mul(x, 0x7FEB352D)
    x = x ^ (x >> 15)
    x = mul(x, 0x846CA68B)
    x = x ^ (x >> 16)
    return x


def _mix32_no_overflow(x: torch.Tensor) -> torch.Tensor:
    """_mix32 with overflow-free products, for the compiled twin: the same bits (tested)."""
    return _mix32(x, _mul_low32)


_hash = _mix32  # compile_hash() swaps in the compiled twin: integer ops, the same bits


def compile_hash() -> None:
    """Hash through torch.compile from now on: one fused loop instead of ~11 passes over the draws, which
    makes spawning ~1.8x faster. Integer arithmetic is exact, so every draw stays bit-identical (tested)."""
    global _hash
    if _hash is not _mix32:
        return
    compiled = torch.compile(_mix32_no_overflow, dynamic=True)

    def hash_flat(x: torch.Tensor) -> torch.Tensor:
        # One graph for every shape: a rank-1 tensor of its own (a view's base would be guarded on), and sizes
        # 0 and 1 (which would get graphs of their own) stay eager.
        return _mix32(x) if x.numel() < 2 else compiled(x.flatten().clone()).view(x.shape)

    _hash = hash_flat


def uniform(seed: int, episode: torch.Tensor, stream: int, count: int) -> torch.Tensor:
    """float64 uniforms in (0, 1), shape [len(episode), count], a pure function of its arguments."""
    return uniform_at(seed, episode, stream, torch.arange(count, dtype=torch.int64, device=episode.device))


def uniform_at(seed: int, episode: torch.Tensor, stream: int, index: torch.Tensor) -> torch.Tensor:
    """The draws of `uniform(seed, episode, stream, count)` at the positions `index` [n] only, [len(episode), n].

    Every draw hashes its own counter, so any subset can be computed alone: rejection sampling hashes the
    first few candidates and reaches for the rest only where those fail."""
    episode = episode.to(torch.int64)
    base = _hash(torch.full_like(episode, (seed * 0x9E3779B9) & _M32) ^ _hash(episode & _M32))
    base = _hash(base ^ _hash(episode >> 32) ^ (stream * 0x85EBCA6B & _M32))
    h = _hash(base.unsqueeze(-1) + index.to(torch.int64) * 0x2545F491)
    h = _hash(h ^ (h >> 7) ^ base.unsqueeze(-1))
    return (h.to(torch.float64) + 0.5) / 4294967296.0
