"""Available-action masks applied to a policy's logits (beyond the paper; ``method=ours_edge``,
``method=ours_shield`` and the exported runtime): moves that would leave the field (:class:`EdgeMask`) and
moves that would run into a sensed agent or obstacle within a short horizon (:class:`CollisionShield`);
and a classical final approach among the moves they leave (:class:`TerminalApproach`).

All read only the agent's own observation (world axes), so a masked policy stays decentralised. The masks
return a bool ``[M, A]`` over world action indices (``True`` = unavailable) that never fills a row.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import torch

from formation.env.world import ENTITY_AGENT, ENTITY_DYNAMIC, ENTITY_STATIC, ENTITY_WALL


def _real(value: Any, key: str, unit: str) -> float:
    """``value`` as a float if it is a real number (not a bool); anything else is a one-line ValueError naming
    ``key``, so a mistyped setting is caught where the mask is built, whoever builds it."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{key}={value!r}: must be {unit}")
    return float(value)


class EdgeMask:
    """A move is unavailable when one step of it would carry the agent's centre towards an out-of-bounds line
    and to within ``margin`` of it (or across it).

    The lines come from the agent's own observation (the sensed wall entities: the nearest point of each
    line within range), so the mask is as decentralised as the policy. Standing still, and moving along or away
    from every line, are always available.
    The step is the commanded velocity times dt; ``margin`` (m) is kept free between the stepped centre and
    the line, for what the observation does not tell: noise on the sensed wall position, a command executed a
    decision late, the Mecanum wheels' lag behind the command. It assumes the agent is inside the field:
    past a line, the sensed nearest point lies behind the agent and the mask cannot tell (the episode has
    ended by then in the env; on a robot, keep the margin larger than the overshoot).
    """

    DEFAULT_MARGIN = 0.2  # m: covers 0.05 m of position noise and one late decision (docs/evaluation.md)

    def __init__(self, action_table: torch.Tensor, dt: float, margin: float = DEFAULT_MARGIN) -> None:
        if not _real(margin, "edge_margin", "a number of metres") >= 0:
            raise ValueError(f"edge_margin={margin}: must be >= 0 (metres kept free before the field edge)")
        self.action_table = action_table.float()  # [A, 2] world velocity of each world action index
        self.dt = float(dt)
        self.margin = float(margin)

    @classmethod
    def for_env(cls, env_cfg: Any, margin: float = DEFAULT_MARGIN) -> EdgeMask:
        """The mask for an environment config's action table and decision step."""
        return cls(env_cfg.action_table(), env_cfg.dt, margin)

    def unavailable(self, entities: torch.Tensor, kind: torch.Tensor) -> torch.Tensor:
        """Bool ``[M, A]`` over world action indices; entities ``[M, K, 4]`` (world axes), kind ``[M, K]``."""
        v = self.action_table.to(entities.device)  # [A, 2]
        w = entities[..., :2].float()
        # The lines are axis-aligned: take the wall's normal as the dominant axis of its sensed point, so that
        # noise on the other coordinate cannot turn a move along the wall into one towards it.
        axis = w.abs().argmax(dim=-1, keepdim=True)
        u = torch.zeros_like(w).scatter(-1, axis, w.gather(-1, axis).sign())
        d = (w * u).sum(-1)  # distance to the line along its normal
        outward = torch.einsum("ad,mkd->mak", v, u) * self.dt  # [M, A, K]: step towards each entity
        # a move towards a line may not end within margin of it; moves along (up to float error) or away may
        closer = (outward > 1e-6) & (outward > (d - self.margin).unsqueeze(1)) & (kind == ENTITY_WALL).unsqueeze(1)
        bad = closer.any(-1)
        return bad & ~bad.all(-1, keepdim=True)  # an action table without standing still: never mask a row empty


class CollisionShield:
    """A move is unavailable when, with every sensed agent and obstacle keeping its observed velocity, the
    agent moving at it would come within ``margin`` of contact during the next ``horizon`` seconds.

    A velocity-obstacle test over the discrete action table (the shielding of safe RL, as in Alshiekh et al.
    2018; ORCA and CADRL reason with the same truncated cones): for an entity at relative position p with
    velocity u, the move v gives the relative motion p + (u - v) t, whose closest approach over
    t in [0, horizon] must stay ``contact + margin`` away, contact being the sum of the two radii. The policy
    keeps its choice among the remaining moves, so it still decides where to go; the shield only vetoes. When
    every move is unsafe (an obstacle aimed at a cornered agent), the moves with the largest clearance stay
    available rather than none. Walls are the :class:`EdgeMask`'s job: pass its mask as ``also`` (which must
    leave every row something, as the edge mask does). The closest approach includes t = 0, so an agent already
    inside the margin of a body finds every move that does not close in tied at the present gap: the shield
    then stops it from closing in further but does not tell it which way is out.

    ``moving_horizon`` (off by default) looks further ahead at moving obstacles only: a move is first removed
    if it would come within the margin of a dynamic obstacle during the next ``moving_horizon`` seconds (or of
    anything during ``horizon``); only when that would leave nothing does the ``horizon`` rule above decide.
    On dense validation episodes, every collision that the 0.5 s shield let through came within 10 decisions of
    a step on which an agent of that world had no safe move left (benchmarks/shield_cornered.py): an aimed
    obstacle corners the agent before the short horizon sees it. Static bodies and agents keep the short
    horizon, since an agent can always stop short of them. ``moving_min_speed`` (off by default) gives the
    longer look only to dynamic obstacles whose observed speed is at least this: the slow ones that sit on or
    beside a goal slot are then approached like static bodies, where a long look would keep the agent off its
    slot (docs/results/session15_prereg.md).
    """

    DEFAULT_HORIZON = 0.5  # s: chosen on validation episodes (docs/evaluation.md "Collision shield")
    DEFAULT_MARGIN = 0.1  # m

    def __init__(self, action_table: torch.Tensor, agent_contact: float, obstacle_contact: float,
                 horizon: float = DEFAULT_HORIZON, margin: float = DEFAULT_MARGIN,
                 moving_horizon: float | None = None, moving_min_speed: float | None = None) -> None:
        if not _real(horizon, "shield_horizon", "a number of seconds") > 0:
            raise ValueError(f"shield_horizon={horizon}: must be > 0 (seconds looked ahead)")
        if not _real(margin, "shield_margin", "a number of metres") >= 0:
            raise ValueError(f"shield_margin={margin}: must be >= 0 (metres kept free before contact)")
        if moving_horizon is not None:
            _real(moving_horizon, "shield_moving_horizon", "a number of seconds (or null: off)")
        if moving_horizon is not None and not moving_horizon >= horizon:
            raise ValueError(f"shield_moving_horizon={moving_horizon}: must be >= shield_horizon={horizon} (or null: "
                             "off)")
        self.action_table = action_table.float()
        self.agent_contact, self.obstacle_contact = float(agent_contact), float(obstacle_contact)
        self.horizon, self.margin = float(horizon), float(margin)
        self.moving_horizon = None if moving_horizon is None else float(moving_horizon)
        if moving_min_speed is not None:
            if not _real(moving_min_speed, "shield_moving_min_speed", "a speed >= 0 in m/s (or null: off)") >= 0:
                raise ValueError(f"shield_moving_min_speed={moving_min_speed}: a speed >= 0 in m/s (or null: off)")
            if moving_horizon is None:
                raise ValueError(f"shield_moving_min_speed={moving_min_speed}: needs shield_moving_horizon (it picks "
                                 "which dynamic obstacles that horizon looks at)")
        self.moving_min_speed = None if moving_min_speed is None else float(moving_min_speed)

    @classmethod
    def from_radii(cls, action_table: torch.Tensor, agent_radius: float, obstacle_radius: float,
                   horizon: float = DEFAULT_HORIZON, margin: float = DEFAULT_MARGIN,
                   moving_horizon: float | None = None, moving_min_speed: float | None = None) -> CollisionShield:
        """Contact distances from the body radii: two agents touch at 2 r_agent, an agent and an obstacle
        at r_agent + r_obstacle (the env's collision rule)."""
        return cls(action_table, 2 * agent_radius, agent_radius + obstacle_radius, horizon, margin, moving_horizon,
                   moving_min_speed)

    @classmethod
    def for_env(cls, env_cfg: Any, horizon: float = DEFAULT_HORIZON, margin: float = DEFAULT_MARGIN,
                moving_horizon: float | None = None, moving_min_speed: float | None = None) -> CollisionShield:
        """The shield for an environment config's action table and body radii."""
        return cls.from_radii(env_cfg.action_table(), env_cfg.agent_radius, env_cfg.obstacle_radius, horizon, margin,
                              moving_horizon, moving_min_speed)

    def clearance(self, entities: torch.Tensor, kind: torch.Tensor,
                  moving_horizon: float | None = None) -> torch.Tensor:
        """``[M, A]``: the smallest gap to contact (m) over the horizon and the sensed agents and obstacles
        (+inf where there is none); entities ``[M, K, 4]`` (relative position, velocity; world axes). With
        ``moving_horizon``, dynamic obstacles are looked at over that horizon instead."""
        return self._clearances(entities, kind, (moving_horizon,))[0]

    def _clearances(self, entities: torch.Tensor, kind: torch.Tensor,
                    moving_horizons: tuple[float | None, ...]) -> list[torch.Tensor]:
        """:meth:`clearance` for each moving-obstacle horizon, sharing the closest-approach times."""
        v = self.action_table.to(entities.device)
        if entities.shape[1] == 0:  # nothing sensed (K = 0)
            return [torch.full((entities.shape[0], v.shape[0]), torch.inf, device=entities.device)
                    for _ in moving_horizons]
        p = entities[..., :2].float().unsqueeze(1)  # [M, 1, K, 2]
        w = entities[..., 2:4].float().unsqueeze(1) - v.view(1, -1, 1, 2)  # [M, A, K, 2] motion relative to the move
        t_free = (-(p * w).sum(-1) / (w * w).sum(-1).clamp_min(1e-12)).clamp_min(0.0)  # unbounded closest approach
        contact = torch.where(kind == ENTITY_AGENT, self.agent_contact, self.obstacle_contact).unsqueeze(1)
        body = ((kind == ENTITY_AGENT) | (kind == ENTITY_DYNAMIC) | (kind == ENTITY_STATIC)).unsqueeze(1)
        fast = kind == ENTITY_DYNAMIC  # the bodies a moving-obstacle horizon looks at
        if self.moving_min_speed is not None:  # slow movers are looked at like static bodies
            fast = fast & (entities[..., 2:4].float().norm(dim=-1) >= self.moving_min_speed)
        out = []
        for moving in moving_horizons:
            horizon: float | torch.Tensor = self.horizon
            if moving is not None:
                horizon = torch.where(fast, moving, self.horizon).unsqueeze(1).float()
            gap = (p + w * t_free.clamp(max=horizon).unsqueeze(-1)).norm(dim=-1)
            out.append(torch.where(body, gap - contact, torch.inf).amin(-1))
        return out

    def unavailable(self, entities: torch.Tensor, kind: torch.Tensor, also: torch.Tensor | None = None) -> torch.Tensor:
        """Bool ``[M, A]`` over world action indices: the unsafe moves, together with ``also`` (e.g. the edge
        mask's). A row where nothing would be left keeps the moves of ``also``'s complement with the largest
        clearance. With ``moving_horizon``, the moves unsafe over it are removed first where that leaves
        something."""
        moving = () if self.moving_horizon is None else (self.moving_horizon,)
        clear, *far_clear = self._clearances(entities, kind, (None, *moving))
        bad = clear < self.margin
        if also is not None:
            bad = bad | also
            clear = clear.masked_fill(also, -torch.inf)
        best = clear >= clear.amax(-1, keepdim=True)
        short = torch.where(bad.all(-1, keepdim=True), ~best, bad)
        if not far_clear:
            return short
        far = (far_clear[0] < self.margin) | bad  # a longer look only adds
        return torch.where(far.all(-1, keepdim=True), short, far)


TERMINAL_SETTINGS = ("terminal_radius", "terminal_consensus_max")  # a method's keys for TerminalApproach


def _positive(value: Any, key: str, unit: str) -> float | None:
    """None (off) or a finite number > 0; anything else is a one-line ValueError naming ``key``."""
    if value is None:
        return None
    what = f"{unit} (or null: off)"
    if not (math.isfinite(checked := _real(value, key, what)) and checked > 0):
        raise ValueError(f"{key}={value!r}: must be {what}")
    return checked


class TerminalApproach:
    """Within ``radius`` of its slot, an agent takes the available move whose end point is nearest the slot
    (standing still once it is there); farther out, the policy's move stands.

    A learned policy trained on the paper's reward drives at full speed also beside its own slot, where the
    40 moves include slower ones that would stop on it (docs/training.md "Session 13": the distilled policy's
    timeouts end with the agents circling their slots). The rule chooses only among the moves the masks
    allow: without them nothing keeps the approach off an obstacle that sits on or passes the slot
    (unmasked it lost 18 points on validation episodes), so use it with ``method=ours_shield``.

    ``consensus_max`` (m/s, off by default) makes an agent wait for its partners: it parks only while the
    consensus velocity it observes (``own[4:6]``, which grows with its partners' displacement from the
    formation around it) is at most this. Agents that park on their slots 2 m apart leave a partner that
    arrives on the wrong side of them a 1 m gap, its own diameter, which the shield does not let it pass
    (sparse validation episodes, docs/evaluation.md "Terminal approach").
    """

    def __init__(self, action_table: torch.Tensor, dt: float, radius: float,
                 consensus_max: float | None = None, max_speed: float | None = None, prefix: str = "") -> None:
        checked = _positive(radius, f"{prefix}terminal_radius", "a finite distance > 0 in m")
        if checked is None:
            raise ValueError("terminal_radius=None: a TerminalApproach needs a radius (None means no rule at all)")
        self.radius = checked
        self.consensus_max = _positive(consensus_max, f"{prefix}terminal_consensus_max", "a finite speed > 0 in m/s")
        if self.consensus_max is not None and max_speed is not None and self.consensus_max >= max_speed:
            # the observed consensus velocity is clipped at max_speed
            raise ValueError(f"{prefix}terminal_consensus_max={consensus_max}: must be below max_speed={max_speed:g} "
                             "m/s (the observed consensus velocity is clipped there, so the rule would never wait)")
        self.action_table = action_table.float()
        self.dt = float(dt)

    @classmethod
    def from_settings(cls, action_table: torch.Tensor | None, dt: float, max_speed: float, radius: Any,
                      consensus_max: Any = None, prefix: str = "") -> TerminalApproach | None:
        """The rule a method config or policy.json asks for (keys ``prefix + TERMINAL_SETTINGS``), checked; None
        when ``radius`` is None (off); waiting without a radius is refused, since it conditions nothing."""
        if radius is None:
            consensus = _positive(consensus_max, f"{prefix}terminal_consensus_max", "a finite speed > 0 in m/s")
            if consensus is not None:
                raise ValueError(f"{prefix}terminal_consensus_max={consensus:g}: needs {prefix}terminal_radius (the "
                                 "rule it conditions is off)")
            return None
        if action_table is None:
            raise ValueError(f"{prefix}terminal_radius={radius}: the terminal approach needs the action table")
        return cls(action_table, dt, radius, consensus_max, max_speed, prefix)

    @classmethod
    def for_env(cls, env_cfg: Any, radius: float, consensus_max: float | None = None) -> TerminalApproach:
        """The rule for an environment config's action table, decision step and speed limit."""
        return cls(env_cfg.action_table(), env_cfg.dt, radius, consensus_max, env_cfg.max_speed)

    def near(self, to_slot: torch.Tensor, consensus: torch.Tensor | None = None) -> torch.Tensor:
        """Bool ``[M]``: the rows the rule decides: within ``radius`` of their slots (to_slot ``[M, 2]``: slot -
        position) and, with ``consensus_max``, with an observed consensus velocity (``[M, 2]``) at most that."""
        near = to_slot.float().norm(dim=-1) <= self.radius
        if self.consensus_max is None:
            return near
        if consensus is None:
            raise ValueError("terminal_consensus_max is set: the rule needs the observed consensus velocity")
        return near & (consensus.float().norm(dim=-1) <= self.consensus_max)

    def choose(self, actions: torch.Tensor, to_slot: torch.Tensor, bad: torch.Tensor | None = None,
               consensus: torch.Tensor | None = None) -> torch.Tensor:
        """World action indices ``[M]``: ``actions`` with the rows :meth:`near` replaced by the available
        move (``bad`` ``[M, A]``: True = unavailable, None = all available) that ends nearest the slot.
        Ties go to the lowest action index (the slower move: index = speed level x directions + direction)."""
        table = self.action_table.to(to_slot.device)
        end = (to_slot.float().unsqueeze(1) - table.unsqueeze(0) * self.dt).norm(dim=-1)  # [M, A] left after each
        if bad is not None:
            end = end.masked_fill(bad, torch.inf)
        best, nearest = end.min(-1)
        take = self.near(to_slot, consensus) & torch.isfinite(best)
        return torch.where(take, nearest, actions)


def unavailable_moves(entities: torch.Tensor, kind: torch.Tensor, edge: EdgeMask | None = None,
                      shield: CollisionShield | None = None) -> torch.Tensor | None:
    """Bool ``[M, A]`` over world action indices of the moves the given masks remove (None: no mask)."""
    bad = None if edge is None else edge.unavailable(entities, kind)
    return bad if shield is None else shield.unavailable(entities, kind, also=bad)
