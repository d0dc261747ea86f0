"""The observation of SPEC section 4 as one pure function, shared by the environment and the robot runtime.

Each agent sees its own 6 values and up to K sensed entities (the other agents, the obstacles and the
nearest points of the four walls within the sensing radius): the K nearest, ordered far to near so that
the LSTM's final state is dominated by the nearest, right-padded with zeros and counted. Both the batched
env (B worlds, padded obstacle slots parked far away) and a robot's runtime (one world, only the obstacles
it knows) call `observe`, so a deployed policy sees exactly what it was trained on.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch

from formation.env.geometry import consensus_velocity, distance

OWN_DIM, ENTITY_DIM = 6, 4


@dataclass(frozen=True)
class Sensing:
    """What shapes the observation; FormationEnv takes it from EnvConfig, the runtime from policy.json."""

    sensing_radius: float
    max_entities: int
    sense_walls: bool
    bound: float
    consensus_gain: float
    max_speed: float


@functools.lru_cache(maxsize=64)
def _constants(n: int, e: int, k: int, bound: float, device: torch.device,
               dtype: torch.dtype) -> tuple[torch.Tensor, ...]:
    """Per-shape constants, built once: the self mask [N, E], slot numbers [k], the wall points' parts (in
    `dtype`, the positions' own: not torch's default dtype, which would turn float32 observations float64)."""
    # Built without in-place writes: under torch.compile this is traced, and inductor 2.13 miscompiles the
    # slice assignment fused with the distance mask.
    self_mask = torch.cat([torch.eye(n, dtype=torch.bool, device=device),
                           torch.zeros(n, e - n, dtype=torch.bool, device=device)], 1)
    slots = torch.arange(k, device=device)
    # Nearest point of the wall x = +-bound is (+-bound, y): relative (+-bound - x, 0); likewise for y.
    wall_at = torch.tensor([[bound, 0.0], [-bound, 0.0], [0.0, bound], [0.0, -bound]], dtype=dtype, device=device)
    wall_axis = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, 1.0]], dtype=dtype, device=device)
    return self_mask, slots, wall_at, wall_axis


@functools.lru_cache(maxsize=32)
def sorting_network(n: int, keep: int) -> tuple[tuple[int, int], ...]:
    """Comparators (i, j), i < j, that leave the `keep` smallest of n values sorted in positions 0..keep-1.

    Batcher's odd-even merge sort for the next power of two; comparators reaching past n are dropped (padding
    with +inf never moves, so they are no-ops), then those that cannot reach an output below `keep`."""
    p2 = 1 << max(0, (n - 1).bit_length())
    comparators = []
    p = 1
    while p < p2:
        k = p
        while k >= 1:
            for j in range(k % p, p2 - k, 2 * k):
                for i in range(min(k, p2 - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p) and i + j + k < n:
                        comparators.append((i + j, i + j + k))
            k //= 2
        p *= 2
    live, kept = set(range(keep)), []
    for a, b in reversed(comparators):
        if a in live or b in live:
            kept.append((a, b))
            live |= {a, b}
    return tuple(reversed(kept))


def nearest(d: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of the k smallest of d [..., E] (+0.0 or more, or +inf; never -0.0, which hypot and abs do not
    give) in ascending order, and how many of them are finite [...].

    Eager code calls topk. Under torch.compile a sorting network runs instead: each value is packed with its
    index into one int64 key (a non-negative float's bits order like the float), so the network is ~150 pairs
    of min/max that the compiler fuses into one loop, 4-5x faster than topk's per-row sort here. The network
    puts exact ties lower index first, topk in no specified order; only finite distances' order is used."""
    count = torch.isfinite(d).sum(-1).clamp_max(k)
    if not torch.compiler.is_compiling():
        return d.topk(k, dim=-1, largest=False, sorted=True).indices, count
    E = d.shape[-1]
    bits = max(1, (E - 1).bit_length())
    index = torch.arange(E, device=d.device)
    keys = (d.view(torch.int32).to(torch.int64) << bits) | index
    cols = list(keys.unbind(-1))
    for a, b in sorting_network(E, k):
        cols[a], cols[b] = torch.minimum(cols[a], cols[b]), torch.maximum(cols[a], cols[b])
    return torch.stack(cols[:k], -1) & ((1 << bits) - 1), count


def observe(agent_pos: torch.Tensor, agent_vel: torch.Tensor, goal_pos: torch.Tensor, offsets: torch.Tensor,
            obs_pos: torch.Tensor, obs_vel: torch.Tensor, kinds: torch.Tensor, sensing: Sensing,
            own_noise: torch.Tensor | None = None, entity_noise: torch.Tensor | None = None,
            rel: torch.Tensor | None = None, dist: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Observations of b worlds of N agents and M obstacles (float32).

    agent_pos, agent_vel, goal_pos, offsets: [b, N, 2]; obs_pos, obs_vel: [b, M, 2]; kinds [N + M (+ 4)]:
    the entity-kind code of each candidate (agents, obstacles, walls). own_noise [b, N, 4] (position, velocity)
    is added to the goal and the own velocity, entity_noise [b, N, k, 4] to the sensed entities. rel
    [b, N, N + M, 2] and dist [b, N, N + M] (entity minus agent, and its norm) may be passed when the caller
    already has them. Returns own [b, N, 6], entities [b, N, K, 4], entity_count [b, N], entity_kind
    [b, N, K] and the critic's state [b, N * (6 + 4 K)].
    """
    b, N = agent_pos.shape[:2]
    K = sensing.max_entities
    E = kinds.shape[0]
    k = min(K, E)
    self_mask, slots, wall_at, wall_axis = _constants(N, E, k, float(sensing.bound), agent_pos.device,
                                                      agent_pos.dtype)

    av, gp = agent_vel, goal_pos
    if own_noise is not None:
        av, gp = av + own_noise[..., 2:4], gp + own_noise[..., 0:2]
    speed = av.norm(dim=-1, keepdim=True)
    heading = torch.atan2(av[..., 1:2], av[..., 0:1])
    vf = consensus_velocity(agent_pos, offsets, sensing.consensus_gain, sensing.max_speed)
    own = torch.cat([gp - agent_pos, speed, heading, vf], -1)

    # Candidates: other agents and obstacles (relative position, velocity), then the wall points (velocity 0).
    if rel is None:
        rel = torch.cat([agent_pos, obs_pos], 1).unsqueeze(1) - agent_pos.unsqueeze(2)
        dist = distance(rel)
    vel = torch.cat([agent_vel, obs_vel], 1).unsqueeze(1).expand(b, N, -1, 2)
    feat = torch.cat([rel, vel], -1)  # [b, N, N + M, 4]
    if sensing.sense_walls:
        wall = wall_at - agent_pos.unsqueeze(2) * wall_axis  # [b, N, 4, 2]
        feat = torch.cat([feat, torch.cat([wall, torch.zeros_like(wall)], -1)], 2)
        dist = torch.cat([dist, wall.abs().sum(-1)], -1)
    d = dist.masked_fill(self_mask | (dist > sensing.sensing_radius), math.inf)

    near_i, count = nearest(d, k)
    # Far to near, valid entries first: slot j holds the (count-1-j)-th nearest.
    order = near_i.gather(-1, (count.unsqueeze(-1) - 1 - slots).clamp_min(0))
    valid = slots < count.unsqueeze(-1)
    ent = feat.gather(2, order.unsqueeze(-1).expand(b, N, k, ENTITY_DIM)) * valid.unsqueeze(-1)
    kind = kinds[order] * valid
    if entity_noise is not None:
        ent = ent + entity_noise * valid.unsqueeze(-1)
    if k < K:
        ent = torch.cat([ent, ent.new_zeros(b, N, K - k, ENTITY_DIM)], 2)
        kind = torch.cat([kind, kind.new_zeros(b, N, K - k)], 2)
    state = torch.cat([own, ent.flatten(2)], -1).flatten(1)
    return {"own": own, "entities": ent, "entity_count": count, "entity_kind": kind, "state": state}
