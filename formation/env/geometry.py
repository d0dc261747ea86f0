"""Formation geometry and reward shapes (SPEC sections 2 and 6), batched over leading dims.

Every function here is pure (tensors in, tensors out; formation_order: an array, for the drawings), so the
reward and the metrics are unit-testable against hand-computed answers and invariances.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np
import torch


@functools.lru_cache(maxsize=16)
def _eye(n: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    return torch.eye(n, dtype=dtype, device=device)


def regular_polygon_offsets(num_agents: int, side: float) -> torch.Tensor:
    """Centred offsets of a regular polygon with agent 0 on the +x axis ("pointing forward")."""
    circumradius = side / (2.0 * math.sin(math.pi / num_agents))
    angles = torch.arange(num_agents, dtype=torch.float64) * (2.0 * math.pi / num_agents)
    return torch.stack([torch.cos(angles), torch.sin(angles)], dim=-1) * circumradius


def formation_order(offsets: Any) -> np.ndarray:
    """Agent order around the formation (by angle of the offsets about their centroid), so that a polygon drawn
    through the agents in this order does not cross itself whatever their indices (the trajectory PNG, the
    viewer)."""
    off = np.asarray(offsets, dtype=np.float64).reshape(-1, 2)
    c = off - off.mean(axis=0, keepdims=True)
    return np.argsort(np.arctan2(c[:, 1], c[:, 0]), kind="stable")


def normalized_laplacian(positions: torch.Tensor) -> torch.Tensor:
    """L^ = I - D^-1/2 A D^-1/2 of the complete graph with weights w_ij = ||p_i - p_j||^2.

    positions: [..., N, 2] -> [..., N, N]. Coincident agents give zero degree; the clamp keeps the
    result finite (the formation error is then large, which is the right signal).
    """
    diff = positions.unsqueeze(-2) - positions.unsqueeze(-3)
    adjacency = (diff * diff).sum(-1)  # diagonal is exactly 0
    degree = adjacency.sum(-1).clamp_min(1e-12)
    inv_sqrt = degree.rsqrt()
    eye = _eye(positions.shape[-2], positions.dtype, positions.device)
    return eye - inv_sqrt.unsqueeze(-1) * adjacency * inv_sqrt.unsqueeze(-2)


def formation_error(positions: torch.Tensor, desired_laplacian: torch.Tensor) -> torch.Tensor:
    """f = ||L^(p) - L^_des||_F^2; invariant to translation, rotation, reflection and scale."""
    delta = normalized_laplacian(positions) - desired_laplacian
    return (delta * delta).sum((-1, -2))


def pairwise_distances(positions: torch.Tensor) -> torch.Tensor:
    """[..., N, 2] -> [..., N, N] distances between every pair (0 on the diagonal)."""
    return distance(positions.unsqueeze(-2) - positions.unsqueeze(-3))


def distance_error(positions: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """Mean absolute error of inter-agent distances against the desired shape, in metres."""
    return distance_error_from(pairwise_distances(positions), pairwise_distances(offsets))


def distance_error_from(dist: torch.Tensor, desired: torch.Tensor) -> torch.Tensor:
    """distance_error from the pairwise distance matrices [..., N, N] the caller already has: both triangles
    are summed (the matrices are symmetric, the diagonals 0 - 0)."""
    n = dist.shape[-1]
    return (dist - desired).abs().sum((-1, -2)) / (n * (n - 1))


def distance(rel: torch.Tensor) -> torch.Tensor:
    """Length of 2-vectors [..., 2] -> [...]. hypot is 3-4x faster here than norm over a last dim of size 2."""
    return torch.hypot(rel[..., 0], rel[..., 1])


def clip_norm(v: torch.Tensor, max_norm: float) -> torch.Tensor:
    """Scale each 2-vector down to at most max_norm, keeping its direction."""
    norm = v.norm(dim=-1, keepdim=True)
    return v * (max_norm / norm.clamp_min(max_norm)).clamp(max=1.0)


def consensus_velocity(positions: torch.Tensor, offsets: torch.Tensor, gain: float, max_speed: float) -> torch.Tensor:
    """v_f,i = -k_f sum_j ((p_i - p_j) - (d_i - d_j)), clipped (SPEC 2, sign corrected).

    sum_j over j != i equals N*(e_i - mean(e)) with e = p - d, which is O(N) instead of O(N^2).
    """
    e = positions - offsets
    n = positions.shape[-2]
    v = -gain * n * (e - e.mean(-2, keepdim=True))
    return clip_norm(v, max_speed)


def danger_penalty(gap: torch.Tensor, delta: float, b: float, c: float, cap: float) -> torch.Tensor:
    """min(r_danger(g), cap) for 0 <= g <= delta, else 0 (SPEC 6, corrected form).

    r_danger(g) = b (1/(e^(g/c) - 1) - 1/(e^(delta/c) - 1)): zero at the danger boundary, growing as the
    gap closes, infinite at contact, hence the cap. Gaps <= 0 are collisions and are handled by the caller.
    """
    g = gap.clamp_min(1e-9)
    r = b * (1.0 / torch.expm1(g / c) - 1.0 / math.expm1(delta / c))
    inside = (gap <= delta) & (gap >= 0)
    return torch.where(inside, r.clamp(max=cap), torch.zeros_like(r))


def pair_penalty(gap: torch.Tensor, collision: float, delta: float, b: float, c: float) -> torch.Tensor:
    """Per-pair avoidance penalty (positive): r_collision if the bodies overlap, else the capped danger term."""
    return torch.where(gap < 0, torch.full_like(gap, collision), danger_penalty(gap, delta, b, c, collision / 2))
