"""Episode generation (SPEC 1): start/goal, rotated formation slots, aimed dynamic and corridor static obstacles.

Everything is batched over the R worlds being reset; the only Python loops run over obstacle slots and
rejection rounds. Draws come from `rng.uniform(seed, episode, stream, ...)`, so an episode is a pure
function of (seed, episode id, obstacle counts, obstacle capacity): the streams and offsets are laid out by
``max_dynamic`` / ``max_static``, so more slots than the counts give other obstacles (the same starts and goals).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from formation.env.config import ConfigError, EnvConfig
from formation.env.rng import uniform_at

FAR = 1.0e4  # inactive obstacle slots are parked here: never sensed, never hit


class SpawnError(ConfigError):
    """The scenario is too crowded to place an obstacle under the clearance rules."""


@dataclass
class Episode:
    start_centroid: torch.Tensor  # [R, 2]
    heading: torch.Tensor  # [R]
    offsets: torch.Tensor  # [R, N, 2] desired offsets in world axes
    start_pos: torch.Tensor  # [R, N, 2]
    goal_pos: torch.Tensor  # [R, N, 2]
    obs_pos: torch.Tensor  # [R, M, 2], dynamic slots first
    obs_vel: torch.Tensor  # [R, M, 2]
    obs_active: torch.Tensor  # [R, M] bool


def fold(x: torch.Tensor, bound: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Map an unbounded straight-line coordinate to a centre reflecting at +-bound, and the sign of its
    velocity there (the triangle wave of period 4*bound). Exact, however many reflections."""
    period = 4.0 * bound
    y = torch.remainder(x + bound, period)
    up = y < 2.0 * bound
    return torch.where(up, y - bound, 3.0 * bound - y), torch.where(up, 1.0, -1.0).to(x.dtype)


def _first_valid(valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Index of the first True along the last dim and whether any exists."""
    any_ok = valid.any(-1)
    return valid.to(torch.int8).argmax(-1), any_ok


def _pick(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """values [R, A, D] at index [R] -> [R, D]."""
    return values.gather(1, index.view(-1, 1, 1).expand(-1, 1, values.shape[-1])).squeeze(1)


def _clear(points: torch.Tensor, others: torch.Tensor, clearance: float | torch.Tensor,
           others_ok: torch.Tensor | None = None) -> torch.Tensor:
    """points [R, A, 2] at least `clearance` (scalar or per-other [P]) from every valid other [R, P, 2] -> [R, A].

    Squared distances per coordinate: no square root and no norm reduction on this hot path."""
    if others.shape[1] == 0:
        return torch.ones(points.shape[:2], dtype=torch.bool, device=points.device)
    dx = points[..., 0].unsqueeze(2) - others[..., 0].unsqueeze(1)
    dy = points[..., 1].unsqueeze(2) - others[..., 1].unsqueeze(1)
    ok = dx * dx + dy * dy >= torch.as_tensor(clearance, dtype=points.dtype, device=points.device) ** 2
    if others_ok is not None:
        ok |= ~others_ok.unsqueeze(1)
    return ok.all(-1)


FIRST_CHUNK = 4  # candidates hashed and tested up front; the rest of a round only where all of these fail


def spawn(cfg: EnvConfig, seed: int, episode: torch.Tensor, num_dynamic: torch.Tensor,
          num_static: torch.Tensor) -> Episode:
    """Generate episodes `episode` [R] (int64) with per-world obstacle counts [R]. float64 throughout."""
    dev = episode.device
    R = episode.shape[0]
    A = cfg.spawn_attempts
    C = min(A, FIRST_CHUNK)
    f64 = torch.float64

    # Every placement takes the first valid of A candidates per rejection round. Most placements succeed within
    # the first few, so round 0 hashes only the first C candidates of every stream, in one block, and a search
    # reaches for candidates C..A-1 only in the worlds where those failed. The draws are counter-based, so the
    # result is exactly that of testing all A at once. Stream 0: start (3 per candidate); 1+j: dynamic slot j
    # (5); 1+max_dynamic+j: static slot j (2).
    widths = [3] + [5] * cfg.max_dynamic + [2] * cfg.max_static
    starts, chunk = [0], [0]
    for w in widths:
        starts.append(starts[-1] + A * w)
        chunk.append(chunk[-1] + C * w)
    first = torch.cat([torch.arange(starts[k], starts[k] + C * w) for k, w in enumerate(widths)]).to(dev)
    block = uniform_at(seed, episode, 1 << 20, first)

    def draws(stream: int, width: int, rnd: int, rows: torch.Tensor | None = None, a0: int = 0,
              a1: int = C) -> torch.Tensor:
        """Candidates a0..a1-1 of round `rnd` for worlds `rows` (None: all): [r, a1 - a0, width]."""
        if rnd == 0 and a0 == 0 and a1 == C:
            b = block if rows is None else block[rows]
            return b[:, chunk[stream]:chunk[stream + 1]].view(-1, C, width)
        ep = episode if rows is None else episode[rows]
        offset, key = (starts[stream], 1 << 20) if rnd == 0 else (0, stream * 1024 + rnd)
        index = torch.arange(offset + a0 * width, offset + a1 * width, device=dev)
        return uniform_at(seed, ep, key, index).view(-1, a1 - a0, width)

    def search(make, n: int, want: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """First valid of one round's A candidates in each of n worlds. make(loc, a0, a1) -> (ok [r, a],
        value [r, a, D]) for the worlds loc (None: all n) and candidates a0..a1-1. -> (value [n, D], found [n])."""
        ok, value = make(None, 0, C)
        idx, found = _first_valid(ok)
        out = _pick(value, idx)
        if C < A:
            miss = ~found if want is None else want & ~found
            if miss.any():
                loc = miss.nonzero().squeeze(-1)
                ok, value = make(loc, C, A)
                idx, got = _first_valid(ok)
                out[loc] = torch.where(got[:, None], _pick(value, idx), out[loc])
                found[loc] = got
        return out, found

    # Start centroid and heading, redrawn until the goal centroid is inside the start box too.
    centroid = torch.zeros(R, 2, dtype=f64, device=dev)
    heading = torch.zeros(R, dtype=f64, device=dev)
    todo = torch.ones(R, dtype=torch.bool, device=dev)
    for rnd in range(cfg.spawn_rounds):
        rows = None if rnd == 0 else todo.nonzero().squeeze(-1)

        def start_candidates(loc, a0, a1, rnd=rnd, rows=rows):
            g = loc if rows is None else (rows if loc is None else rows[loc])
            u = draws(0, 3, rnd, g, a0, a1)
            s = (u[..., :2] * 2 - 1) * cfg.start_box
            th = u[..., 2] * 2 * math.pi
            goal = s + cfg.goal_distance * torch.stack([th.cos(), th.sin()], -1)
            return (goal.abs() <= cfg.start_box).all(-1), torch.cat([s, th.unsqueeze(-1)], -1)

        value, found = search(start_candidates, R if rows is None else rows.numel())
        got = found.nonzero().squeeze(-1) if rows is None else rows[found]
        centroid[got] = value[found, :2]
        heading[got] = value[found, 2]
        todo[got] = False
        if not todo.any():
            break
    if todo.any():
        raise SpawnError(f"could not place a goal {cfg.goal_distance} m away inside the start box "
                         f"+-{cfg.start_box} (episode {int(episode[todo][0])})")

    u_dir = torch.stack([heading.cos(), heading.sin()], -1)  # [R, 2]
    n_dir = torch.stack([-u_dir[:, 1], u_dir[:, 0]], -1)
    canon = cfg.offsets_tensor().to(dev)  # agent 0 on +x
    c, s_ = heading.cos()[:, None], heading.sin()[:, None]
    offsets = torch.stack([c * canon[:, 0] - s_ * canon[:, 1], s_ * canon[:, 0] + c * canon[:, 1]], -1)
    goal_centroid = centroid + cfg.goal_distance * u_dir
    start_pos = centroid[:, None] + offsets
    goal_pos = goal_centroid[:, None] + offsets
    slots_start, slots_goal = start_pos, goal_pos

    M = cfg.max_obstacles
    obs_pos = torch.full((R, M, 2), FAR, dtype=f64, device=dev)
    obs_vel = torch.zeros(R, M, 2, dtype=f64, device=dev)
    active = torch.zeros(R, M, dtype=torch.bool, device=dev)
    L = cfg.goal_distance

    # Static obstacles first (slots max_dynamic..M-1), then dynamic ones must clear them. Sequential
    # placement can jam (6 statics with 2.5 m spacing in the corridor fail about half the time), so a world
    # whose layout jams redraws its whole static layout in the next round.
    lo, hi = cfg.static_progress_range
    slots = torch.cat([slots_start, slots_goal], 1)
    todo = num_static > 0
    for rnd in range(cfg.spawn_rounds):
        rows = todo.nonzero().squeeze(-1)
        if rows.numel() == 0:
            break
        r = rows.numel()
        pos = torch.full((r, cfg.max_static, 2), FAR, dtype=f64, device=dev)
        placed = torch.zeros(r, cfg.max_static, dtype=torch.bool, device=dev)
        jammed = torch.zeros(r, dtype=torch.bool, device=dev)
        for j in range(cfg.max_static):
            want = j < num_static[rows]

            def static_candidates(loc, a0, a1, j=j, rnd=rnd, rows=rows, pos=pos, placed=placed):
                g = rows if loc is None else rows[loc]
                u = draws(1 + cfg.max_dynamic + j, 2, rnd, g, a0, a1)
                prog = lo + (hi - lo) * u[..., 0]
                lat = (u[..., 1] * 2 - 1) * cfg.static_lateral
                p = centroid[g, None] + (prog * L)[..., None] * u_dir[g, None] + lat[..., None] * n_dir[g, None]
                mine, mine_ok = (pos, placed) if loc is None else (pos[loc], placed[loc])
                return _clear(p, slots[g], cfg.static_clear_slot) & _clear(p, mine, cfg.static_clear_static,
                                                                              mine_ok), p

            value, found = search(static_candidates, r, want)
            take = want & found
            pos[take, j] = value[take]
            placed[take, j] = True
            jammed |= want & ~found
        good = rows[~jammed]
        obs_pos[good, cfg.max_dynamic:] = pos[~jammed]
        active[good, cfg.max_dynamic:] = placed[~jammed]
        todo[good] = False
    if todo.any():
        raise SpawnError(f"cannot place {int(num_static[todo][0])} static obstacles without overlap (episode "
                         f"{int(episode[todo][0])}): too many obstacles for the clearance rules")

    lo, hi = cfg.dyn_progress_range
    D = cfg.max_dynamic

    def dyn_candidates(u: torch.Tensor, rows: torch.Tensor | slice) -> tuple[torch.Tensor, torch.Tensor]:
        """Aimed obstacle candidates from draws u [..., A, 5] of worlds `rows` (leading dims broadcast)."""
        prog = lo + (hi - lo) * u[..., 0]
        lat = (u[..., 1] * 2 - 1) * cfg.dyn_lateral
        t_cross = prog * L / cfg.max_speed + (u[..., 2] * 2 - 1) * cfg.dyn_time_jitter
        speed = cfg.obstacle_speed_min + (cfg.obstacle_speed_max - cfg.obstacle_speed_min) * u[..., 3]
        ang = u[..., 4] * 2 * math.pi
        vel = speed[..., None] * torch.stack([ang.cos(), ang.sin()], -1)
        shape = (-1,) + (1,) * (u.dim() - 2) + (2,)
        cross = (centroid[rows].view(shape) + (prog * L)[..., None] * u_dir[rows].view(shape)
                 + lat[..., None] * n_dir[rows].view(shape))
        # Run the straight line backwards from the crossing point, folding in the wall reflections, so the
        # obstacle really is at `cross` at `t_cross`.
        p, sign = fold(cross - vel * t_cross[..., None], cfg.bound)
        return p, vel * sign

    n_agents = slots_start.shape[1]
    fixed_clearance = torch.tensor([cfg.dyn_clear_start] * n_agents + [cfg.dyn_clear_goal] * n_agents
                                   + [cfg.dyn_clear_obstacle] * cfg.max_static, dtype=f64, device=dev)

    def clear_of_fixed(p: torch.Tensor, rows: torch.Tensor | slice) -> torch.Tensor:
        """Clearance from the start and goal slots and the static obstacles; p [r, A, 2] -> [r, A]."""
        fixed = torch.cat([slots_start[rows], slots_goal[rows], obs_pos[rows, D:]], 1)
        fixed_ok = torch.cat([torch.ones_like(slots_start[rows, :, 0], dtype=torch.bool).repeat(1, 2),
                              active[rows, D:]], 1)
        return _clear(p, fixed, fixed_clearance, fixed_ok)

    if D:
        # Round 0's first candidates for every slot at once: clearance from the fixed things does not depend
        # on the order of the dynamic slots.
        u_all = torch.stack([draws(1 + j, 5, 0) for j in range(D)], 1)  # [R, D, C, 5]
        cand_p, cand_v = dyn_candidates(u_all, slice(None))
        fixed_ok = clear_of_fixed(cand_p.flatten(1, 2), slice(None)).view(R, D, C)
    for j in range(D):
        # Sequential part: clearance from the dynamic obstacles placed before this one.
        want = j < num_dynamic

        def dyn_round0(loc, a0, a1, j=j):
            if loc is None:  # the precomputed first candidates
                p, v, ok = cand_p[:, j], cand_v[:, j], fixed_ok[:, j]
            else:
                p, v = dyn_candidates(draws(1 + j, 5, 0, loc, a0, a1), loc)
                ok = clear_of_fixed(p, loc)
            mine, mine_ok = (obs_pos[:, :j], active[:, :j]) if loc is None else (obs_pos[loc, :j], active[loc, :j])
            return ok & _clear(p, mine, cfg.dyn_clear_obstacle, mine_ok), torch.cat([p, v], -1)

        value, found = search(dyn_round0, R, want)
        take = (want & found)[:, None]
        obs_pos[:, j] = torch.where(take, value[:, :2], obs_pos[:, j])
        obs_vel[:, j] = torch.where(take, value[:, 2:], obs_vel[:, j])
        active[:, j] = take[:, 0]
        todo = want & ~found
        for rnd in range(1, cfg.spawn_rounds):  # rare: redraw this slot for the worlds where it failed
            if not todo.any():
                break
            rows = todo.nonzero().squeeze(-1)
            p, v = dyn_candidates(draws(1 + j, 5, rnd, rows, 0, A), rows)
            ok = clear_of_fixed(p, rows) & _clear(p, obs_pos[rows, :j], cfg.dyn_clear_obstacle, active[rows, :j])
            idx, any_ok = _first_valid(ok)
            got = rows[any_ok]
            obs_pos[got, j] = _pick(p, idx)[any_ok]
            obs_vel[got, j] = _pick(v, idx)[any_ok]
            active[got, j] = True
            todo[got] = False
        if todo.any():
            raise SpawnError(f"cannot place dynamic obstacle {j + 1} of {int(num_dynamic[todo][0])} without overlap "
                             f"(episode {int(episode[todo][0])}): too many obstacles for the clearance rules")

    return Episode(centroid, heading, offsets, start_pos, goal_pos, obs_pos, obs_vel, active)
