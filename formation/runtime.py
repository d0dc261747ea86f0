"""On-robot runtime: exported policy + observation builder + Mecanum wheel speeds, no ROS, no env.

A robot program (a ROS node, a script on the Jetson) imports this module, loads the policy that
``python run.py mode=export method=ours`` wrote, and once per decision (10 Hz) passes the raw world
positions and velocities it has from motion capture::

    from formation.runtime import FormationRuntime, formation_offsets

    rt = FormationRuntime("outputs/export/.../policy.onnx", offsets, index=0)   # offsets [N, 2], world axes
    cmd = rt.act(position, velocity, goal, partner_positions, partner_velocities,
                 obstacle_positions, obstacle_velocities, heading=yaw)
    cmd.velocity        # (V_x, V_y) world frame, m/s
    cmd.body_velocity   # (V_x, V_y, omega) robot frame
    cmd.wheel_speeds    # (V_A, V_B, V_C, V_D), m/s, SPEC 11 order (formation.robot.wheel_speeds)

The observation is built by the environment's own function (:func:`formation.env.observation.observe`),
so for the same world state it is identical to the environment's (tests/test_runtime.py checks this bit
for bit): own features ``[g_x, g_y, speed,
heading, v_fx, v_fy]`` with the consensus velocity from the partners' positions and the formation
offsets, and the sensed entities (partners, obstacles, nearest wall points) within the sensing radius,
the K nearest, sorted far to near, zero padded. Velocities are what the env calls velocity: the
displacement over the last decision period divided by dt, i.e. mocap positions differenced at 10 Hz.

World frame: the env's, with the arena centred on the origin (walls are the lines x, y = +-bound).
Parameters not given to the constructor come from the export's ``policy.json`` (next to the model, required),
which records the world it was exported for; for another world (the paper's arena) export with its scenario,
which also picks its weights and body radii (``bound=`` alone moves only the walls, with a warning).
"""

from __future__ import annotations

import hashlib
import json
import math
import operator
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from formation.env.config import action_table
from formation.env.masks import CollisionShield, EdgeMask, TerminalApproach, unavailable_moves
from formation.env.observation import Sensing, observe
from formation.env.world import ENTITY_DYNAMIC, ENTITY_STATIC
from formation.robot import DEFAULT_CONFIG, wheel_speeds

ArrayLike = Sequence[float] | Sequence[Sequence[float]] | np.ndarray | torch.Tensor

# policy.json formats this runtime reads (formation.export.FORMAT writes the newest)
FORMATS = ("formation-policy-v1",)


def file_sha256(path: str | Path) -> str:
    """sha256 of a file (policy.json records the model files' digests, so a model and another export's JSON are
    not run together)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()

# The env's defaults (conf/env/default.yaml), used when neither the caller nor policy.json gives a value.
DEFAULTS: dict[str, Any] = {
    "sensing_radius": 6.0,
    "max_entities": 16,
    "sense_walls": True,
    "bound": 9.5,
    "consensus_gain": 0.5,
    "max_speed": 1.0,
    "speed_levels": [0.0, 0.25, 0.5, 0.75, 1.0],
    "num_directions": 8,
    "dt": 0.1,
    "agent_radius": 0.5,
    "obstacle_radius": 0.5,
}


@dataclass
class Command:
    """One decision for one robot."""

    action: int  # the env's discrete action index (speed_idx * num_directions + dir_idx)
    velocity: tuple[float, float]  # commanded (V_x, V_y), world frame, m/s
    body_velocity: tuple[float, float, float]  # (V_x, V_y, omega) in the robot frame
    wheel_speeds: tuple[float, float, float, float]  # (V_A, V_B, V_C, V_D), m/s
    logits: np.ndarray  # [40] scores of the world action indices


@dataclass
class Observation:
    """What the policy sees, for R robots: ``own [R, 6]``, ``entities [R, K, 4]``, ``entity_count [R]``."""

    own: torch.Tensor
    entities: torch.Tensor
    entity_count: torch.Tensor
    entity_kind: torch.Tensor  # [R, K] 0 pad, 1 agent, 2 moving / 3 static obstacle, 4 wall (the env's codes)
    agent: torch.Tensor | None = None  # [R] each row's index in the formation (a separate-actor policy needs it)


def formation_offsets(canonical: ArrayLike, heading: float) -> np.ndarray:
    """Canonical offsets ``[N, 2]`` (agent 0 along +x, e.g. policy.json's ``env.offsets_canonical``) rotated
    to world axes for a formation facing ``heading`` (rad), as the env does for start -> goal."""
    off = np.asarray(canonical, dtype=np.float64)
    c, s = math.cos(heading), math.sin(heading)
    return np.stack([c * off[:, 0] - s * off[:, 1], s * off[:, 0] + c * off[:, 1]], -1)


def _t(x: ArrayLike | None, shape: tuple[int, ...], name: str = "input") -> torch.Tensor:
    """float32 tensor of ``shape`` (``-1`` entries free); None -> an empty ``[0, 2]``. A NaN or inf fails: a
    tracker's dropout would otherwise reach the policy as a stand-still (NaN logits) or hide an obstacle."""
    if x is None:
        return torch.zeros(0, 2, dtype=torch.float32)
    if isinstance(x, torch.Tensor):
        t = x if x.dtype == torch.float32 else x.to(torch.float32)
    elif isinstance(x, np.ndarray) and x.dtype == np.float32:
        t = torch.from_numpy(x)
    else:
        t = torch.as_tensor(np.asarray(x, dtype=np.float32))
    if t.numel() == 0:
        t = t.reshape(0, *shape[1:])
    if t.dim() != len(shape) or any(s not in (-1, d) for s, d in zip(shape, t.shape, strict=True)):
        raise ValueError(f"{name}: expected shape {shape} (-1 = any), got {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} holds NaN or inf (a lost track?): give finite values, or leave the body out")
    return t


class _Backend:
    """(own, entities, count[, agent]) -> (logits [R, 40] np.float32, action [R] np.int64); ``separate``: the
    export of separate actors (network.shared_actor=false), which also takes each row's agent index."""

    def __init__(self, model_path: Path, backend: str | None, threads: int, separate: bool = False) -> None:
        kind = backend or ("onnx" if model_path.suffix == ".onnx" else "torchscript")
        self.kind = kind
        self.separate = separate
        if kind == "onnx":
            from formation.export import onnx_session

            self.session = onnx_session(model_path, threads=threads)
        elif kind == "torchscript":
            self.module = torch.jit.load(str(model_path)).eval()
        else:
            raise ValueError(f"backend={backend!r}: expected 'onnx' or 'torchscript'")

    def __call__(self, own: torch.Tensor, ent: torch.Tensor, count: torch.Tensor,
                 agent: torch.Tensor | None = None) -> tuple[np.ndarray, np.ndarray]:
        extra: tuple[torch.Tensor, ...] = ()
        if self.separate:
            if agent is None:
                raise ValueError("this policy has separate actors per agent: give each row's agent index "
                                 "(Observation.agent; observe and observe_team set it)")
            extra = (agent.long().reshape(-1),)
        if self.kind == "onnx":
            feeds = {"own": own.numpy(), "entities": ent.numpy(), "entity_count": count.numpy().astype(np.int64)}
            if extra:
                feeds["agent"] = extra[0].numpy()
            logits, action = self.session.run(["logits", "action"], feeds)
            return logits, action
        with torch.inference_mode():
            logits, action = self.module(own, ent, count, *extra)
        return logits.numpy(), action.numpy()


class FormationRuntime:
    """The exported policy for one robot (or a whole team) of a formation, fed from raw world state.

    ``offsets``: ``[N, 2]`` desired offsets of every robot from the formation centroid, world axes
    (the env's ``env.offsets[b]``; :func:`formation_offsets` builds them from the canonical shape).
    ``index``: this robot's row in ``offsets``; partners are passed in formation order without it.
    ``max_entities`` defaults to the K the policy was exported with (trained with), other parameters
    to policy.json's ``env`` block, then to the env defaults. ``half_length``/``half_width`` are the
    chassis' H and W (formation.robot defaults). ``yaw_gain`` (1/s, default 0 as in the simulator)
    adds omega = -yaw_gain * (heading - yaw_ref) to hold the chassis' heading against drift.
    ``edge_mask``/``shield`` (and their settings, ``shield_moving_horizon`` included; ``agent_radius``/
    ``obstacle_radius`` for the shield's contact distances) override what policy.json says; with the shield,
    pass the obstacles' velocities. ``terminal_radius`` (m; policy.json's, else off) turns on the terminal
    approach: within it of its slot the robot takes the available move that ends nearest the slot
    (:class:`~formation.env.masks.TerminalApproach`); its Command keeps the policy's masked logits.
    ``terminal_consensus_max`` (m/s) lets it park only while its observed consensus velocity is at most this
    (its partners assembled around it). For the optional settings, None means "as policy.json says" and
    False turns them off: ``shield_moving_horizon=False`` (and with it ``shield_moving_min_speed``, which
    picks the obstacles that horizon looks at), ``shield_moving_min_speed=False``, ``terminal_radius=False``,
    ``terminal_consensus_max=False``.
    """

    def __init__(
        self,
        model_path: str | Path,
        offsets: ArrayLike,
        index: int = 0,
        *,
        sensing_radius: float | None = None,
        max_entities: int | None = None,
        sense_walls: bool | None = None,
        bound: float | None = None,
        consensus_gain: float | None = None,
        max_speed: float | None = None,
        speed_levels: Sequence[float] | None = None,
        num_directions: int | None = None,
        half_length: float | None = None,
        half_width: float | None = None,
        yaw_gain: float = 0.0,
        yaw_ref: float = 0.0,
        backend: str | None = None,
        threads: int = 1,
        meta_path: str | Path | None = None,
        edge_mask: bool | None = None,
        edge_margin: float | None = None,
        shield: bool | None = None,
        shield_horizon: float | None = None,
        shield_margin: float | None = None,
        shield_moving_horizon: float | bool | None = None,
        shield_moving_min_speed: float | bool | None = None,
        agent_radius: float | None = None,
        obstacle_radius: float | None = None,
        terminal_radius: float | bool | None = None,
        terminal_consensus_max: float | bool | None = None,
    ) -> None:
        self.model_path = Path(model_path)
        meta_file = Path(meta_path) if meta_path else self.model_path.with_suffix(".json")
        if not meta_file.is_file():  # without it the runtime would fall back to the env's defaults silently
            raise FileNotFoundError(
                f"{meta_file}: not found; the export writes it beside the model with the settings the policy was "
                "exported with (K nearest entities, field, masks, terminal rule): copy it with the model"
                + ("" if meta_path else ", or pass meta_path="))
        try:
            self.meta: dict[str, Any] = json.loads(meta_file.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise ValueError(f"{meta_file}: not the export's JSON ({err})") from None
        if not isinstance(self.meta, dict):
            raise ValueError(f"{meta_file}: not the export's JSON (expected an object)")
        # a JSON that is not an export's (another tool's, an empty one) would run on the env's defaults, as a
        # missing one would: K = 16, no masks, the field's walls
        fmt = self.meta.get("format")
        if fmt not in FORMATS or "max_entities" not in self.meta or not isinstance(self.meta.get("env", {}), dict):
            raise ValueError(f"{meta_file}: not the export's JSON (format {fmt!r}, expected one of {list(FORMATS)} "
                             "with max_entities and an env object): use the policy.json mode=export wrote beside "
                             "the model")
        kind = backend or ("onnx" if self.model_path.suffix == ".onnx" else "torchscript")
        digest = (self.meta.get("files") or {}).get(kind)
        if digest is not None and self.model_path.is_file() and file_sha256(self.model_path) != digest:
            raise ValueError(f"{self.model_path}: not the model {meta_file.name} was written for (its {kind} sha256 "
                             f"is {digest[:12]}...): copy the model and its policy.json from the same export")
        env_meta = self.meta.get("env", {})

        def pick(name: str, given: Any, meta_key: str | None = None) -> Any:
            if given is not None:
                return given
            if meta_key and meta_key in self.meta:
                return self.meta[meta_key]
            return env_meta.get(name, DEFAULTS[name])

        self.sensing_radius = float(pick("sensing_radius", sensing_radius))
        self.max_entities = int(pick("max_entities", max_entities, "max_entities"))
        self.sense_walls = bool(pick("sense_walls", sense_walls))
        self.bound = float(pick("bound", bound))
        exported_bound = env_meta.get("bound")
        if bound is not None and exported_bound is not None and abs(self.bound - float(exported_bound)) > 1e-9:
            warnings.warn(f"FormationRuntime: bound={self.bound:g} differs from the field the policy was exported for "
                          f"({float(exported_bound):g} m, scenario {env_meta.get('scenario', '?')}): its weights, body "
                          "radii and shield distances are that field's; export with that scenario instead "
                          "(python run.py mode=export scenario=arena ...)", stacklevel=2)
        self.consensus_gain = float(pick("consensus_gain", consensus_gain))
        self.max_speed = float(pick("max_speed", max_speed))
        levels = [float(v) for v in pick("speed_levels", speed_levels)]
        self.num_directions = int(pick("num_directions", num_directions))
        # the network's 40 outputs are the moves of the table it was trained with, and the goal-frame graph rotates
        # them in steps of its 8 directions: other speeds may scale the moves, other counts would misread them
        trained_directions = int(env_meta.get("num_directions", DEFAULTS["num_directions"]))
        if self.num_directions != trained_directions:
            raise ValueError(f"num_directions={self.num_directions}: the policy was exported with "
                             f"{trained_directions} directions (policy.json), and its outputs are those moves")
        trained_levels = len(env_meta.get("speed_levels", DEFAULTS["speed_levels"]))
        if len(levels) != trained_levels:
            raise ValueError(f"speed_levels={levels}: the policy was exported with {trained_levels} speed levels "
                             f"(policy.json), and its {trained_levels * trained_directions} outputs are those moves")
        self.half_length = float(DEFAULT_CONFIG["half_length"] if half_length is None else half_length)
        self.half_width = float(DEFAULT_CONFIG["half_width"] if half_width is None else half_width)
        self.yaw_gain, self.yaw_ref = float(yaw_gain), float(yaw_ref)
        self.offsets = _t(offsets, (-1, 2), "offsets").clone()  # the caller's array may change under it
        self.num_agents = self.offsets.shape[0]
        if self.num_agents < 2:  # as env.num_agents: a formation (and its consensus term) needs two robots
            raise ValueError(f"offsets give {self.num_agents} robot(s): a formation needs at least 2")
        try:
            index = operator.index(index)  # 1.5 was taken for robot 1
        except TypeError:
            raise ValueError(f"index={index!r}: give the robot's formation index, an integer") from None
        if not 0 <= index < self.num_agents:
            raise ValueError(f"index={index} outside 0..{self.num_agents - 1}")
        self.index = int(index)
        exported_k = self.meta.get("max_entities")
        if max_entities is not None and exported_k is not None and int(max_entities) != int(exported_k):
            warnings.warn(f"FormationRuntime: max_entities={max_entities}: the policy was trained on the "
                          f"{exported_k} nearest entities (policy.json)", stacklevel=2)
        # Action table exactly as FormationEnv builds it (float64, then float32).
        self.action_table = action_table(levels, self.num_directions).to(torch.float32)
        if max(levels) > self.max_speed + 1e-9:
            raise ValueError(f"speed_levels {levels} exceed max_speed={self.max_speed}")
        self.action_table_list = [(float(x), float(y)) for x, y in self.action_table.tolist()]
        separate = not self.meta.get("shared_actor", True)
        trained = int(self.meta.get("actor_agents", self.num_agents))
        if separate and trained != self.num_agents:
            raise ValueError(f"offsets give {self.num_agents} robots: this policy has separate actors for {trained} "
                             "agents (network.shared_actor=false), one per formation index")
        network = self.meta.get("network")
        team = network.get("num_agents") if isinstance(network, dict) else None
        if not separate and team is not None and int(team) != self.num_agents:  # mode=eval notes it too
            warnings.warn(f"FormationRuntime: offsets give {self.num_agents} robots; the policy was trained with "
                          f"{int(team)} (it acts per robot, so it runs, but that team size was never trained)",
                          stacklevel=2)
        self.policy = _Backend(self.model_path, backend, threads, separate)
        def setting(key: str, given: Any, default: Any) -> Any:  # the masks' keys sit at policy.json's top level
            return self.meta.get(key, default) if given is None else given

        def optional(key: str, given: Any) -> Any:  # None: as policy.json says (else off); False: off
            return None if given is False else setting(key, given, None)

        # method=ours_edge / ours_shield exports say so in policy.json; the masks need only this robot's observation
        self.edge_mask = bool(setting("edge_mask", edge_mask, False))
        if self.edge_mask and not self.sense_walls:
            raise ValueError("edge_mask needs sense_walls=True: the mask finds the edge through the sensed walls")
        margin = setting("edge_margin", edge_margin, EdgeMask.DEFAULT_MARGIN)  # the mask checks it
        self._edge = EdgeMask(self.action_table, float(pick("dt", None)), margin) if self.edge_mask else None
        self.shield = bool(setting("shield", shield, False))
        self._shield = None
        self._warned_still = False
        self._warned_static = False
        if self.shield:  # contact distances from the body radii of policy.json's env
            moving = optional("shield_moving_horizon", shield_moving_horizon)
            slow = optional("shield_moving_min_speed", shield_moving_min_speed)
            if moving is None and shield_moving_min_speed is None:  # policy.json's minimum is moot without the horizon
                slow = None
            radii = float(pick("agent_radius", agent_radius)), float(pick("obstacle_radius", obstacle_radius))
            self._shield = CollisionShield.from_radii(
                self.action_table, *radii,
                setting("shield_horizon", shield_horizon, CollisionShield.DEFAULT_HORIZON),
                setting("shield_margin", shield_margin, CollisionShield.DEFAULT_MARGIN),
                moving, slow)
        radius = optional("terminal_radius", terminal_radius)
        consensus = optional("terminal_consensus_max", terminal_consensus_max)
        if radius is None and terminal_consensus_max is None:  # policy.json's waiting is moot once its rule is off
            consensus = None
        self._terminal = TerminalApproach.from_settings(self.action_table, float(pick("dt", None)), self.max_speed,
                                                        radius, consensus)
        self.terminal_radius = None if self._terminal is None else self._terminal.radius
        self.terminal_consensus_max = None if self._terminal is None else self._terminal.consensus_max

    def set_offsets(self, offsets: ArrayLike) -> None:
        """New formation offsets ``[N, 2]`` (world axes), e.g. for a new mission with another heading."""
        self.offsets = _t(offsets, (self.num_agents, 2), "offsets").clone()

    # ------------------------------------------------------------------ observation
    def observe_team(
        self,
        team_positions: ArrayLike,
        team_velocities: ArrayLike,
        goals: ArrayLike,
        obstacle_positions: ArrayLike | None = None,
        obstacle_velocities: ArrayLike | None = None,
        rows: Sequence[int] | None = None,
        obstacle_static: ArrayLike | None = None,
    ) -> Observation:
        """Observations of robots ``rows`` (all by default) from the team's ``[N, 2]`` positions and
        velocities, their goals (``[N, 2]`` or ``[len(rows), 2]``) and the obstacles' ``[M, 2]``.
        ``obstacle_static`` (bool ``[M]``) marks the obstacles that never move; it matters only to a shield
        with ``shield_moving_horizon``, which looks further at the others (without it every obstacle counts
        as moving).

        The environment's observation function for one world (b = 1), noise off.
        """
        n, K = self.num_agents, self.max_entities
        ap = _t(team_positions, (n, 2), "team_positions").unsqueeze(0)
        av = _t(team_velocities, (n, 2), "team_velocities").unsqueeze(0)
        gp = _t(goals, (-1, 2), "goals")
        op = _t(obstacle_positions, (-1, 2), "obstacle_positions").unsqueeze(0)
        if self._shield is not None and obstacle_velocities is None and op.shape[1] and not self._warned_still:
            warnings.warn("FormationRuntime: the collision shield is on but no obstacle_velocities were given; it "
                          "treats every obstacle as standing still", stacklevel=2)
            self._warned_still = True
        ov = torch.zeros_like(op) if obstacle_velocities is None else \
            _t(obstacle_velocities, (op.shape[1], 2), "obstacle_velocities").unsqueeze(0)
        if ov.shape != op.shape:
            raise ValueError(f"obstacle velocities {tuple(ov.shape[1:])} do not match positions {tuple(op.shape[1:])}")
        if rows is not None:  # a negative row read another robot and fed a separate-actor graph agent -1
            try:
                rows = [operator.index(r) for r in rows]
            except TypeError:
                raise ValueError(f"rows={list(rows)}: expected robot indices in 0..{n - 1}") from None
            if not rows or not all(0 <= r < n for r in rows):
                raise ValueError(f"rows={rows}: expected robot indices in 0..{n - 1}")
        sel = torch.arange(n) if rows is None else torch.as_tensor(rows, dtype=torch.long)
        if gp.shape[0] == len(sel) and gp.shape[0] != n:
            full = torch.zeros(n, 2)
            full[sel] = gp
            gp = full
        if gp.shape[0] != n:
            raise ValueError(f"goals must be [N={n}, 2] or one per requested row, got {tuple(gp.shape)}")
        gp = gp.unsqueeze(0)

        m = op.shape[1]
        static = torch.zeros(m, dtype=torch.bool) if obstacle_static is None else \
            torch.as_tensor(np.asarray(obstacle_static), dtype=torch.bool).reshape(-1)
        if static.shape[0] != m:
            raise ValueError(f"obstacle_static has {static.shape[0]} entries for {m} obstacles")
        if (obstacle_static is None and m and self._shield is not None and self._shield.moving_horizon is not None
                and not self._warned_static):
            warnings.warn("FormationRuntime: shield_moving_horizon is on but no obstacle_static was given; every "
                          "obstacle is looked at as a moving one", stacklevel=2)
            self._warned_static = True
        kinds = torch.tensor([1] * n + [2] * m + [4] * (4 if self.sense_walls else 0))
        kinds[n:n + m] = torch.where(static, ENTITY_STATIC, ENTITY_DYNAMIC)
        sensing = Sensing(self.sensing_radius, K, self.sense_walls, self.bound, self.consensus_gain, self.max_speed)
        obs = observe(ap, av, gp, self.offsets.unsqueeze(0), op, ov, kinds, sensing)
        own, ent, count, kind = obs["own"], obs["entities"], obs["entity_count"], obs["entity_kind"]
        return Observation(own[0, sel], ent[0, sel], count[0, sel], kind[0, sel], sel)

    def observe(
        self,
        position: ArrayLike,
        velocity: ArrayLike,
        goal: ArrayLike,
        partner_positions: ArrayLike,
        partner_velocities: ArrayLike,
        obstacle_positions: ArrayLike | None = None,
        obstacle_velocities: ArrayLike | None = None,
        obstacle_static: ArrayLike | None = None,
    ) -> Observation:
        """This robot's observation (a batch of one)."""
        pos, vel = self._team(position, velocity, partner_positions, partner_velocities)
        return self.observe_team(pos, vel, _t(goal, (2,), "goal").view(1, 2), obstacle_positions, obstacle_velocities,
                                 rows=[self.index], obstacle_static=obstacle_static)

    def _team(self, position: ArrayLike, velocity: ArrayLike, partner_positions: ArrayLike,
              partner_velocities: ArrayLike) -> tuple[torch.Tensor, torch.Tensor]:
        n, i = self.num_agents, self.index
        pp = _t(partner_positions, (n - 1, 2), "partner_positions")
        pv = _t(partner_velocities, (n - 1, 2), "partner_velocities")
        pos = torch.cat([pp[:i], _t(position, (2,), "position").view(1, 2), pp[i:]])
        vel = torch.cat([pv[:i], _t(velocity, (2,), "velocity").view(1, 2), pv[i:]])
        return pos, vel

    # ------------------------------------------------------------------ decisions
    def decide(self, obs: Observation, headings: ArrayLike | float = 0.0) -> list[Command]:
        """Run the policy on ``obs`` and turn each row's action into velocities and wheel speeds."""
        logits, action = self.policy(obs.own.contiguous(), obs.entities.contiguous(), obs.entity_count, obs.agent)
        bad = None
        if self._edge is not None or self._shield is not None:  # the exported logits are in world action order
            bad = unavailable_moves(obs.entities, obs.entity_kind, self._edge, self._shield)
            logits = np.where(bad.numpy(), -np.inf, logits).astype(np.float32)
            action = logits.argmax(-1)
        if self._terminal is not None:  # own: slot - position, speed, heading, consensus velocity (world axes)
            action = self._terminal.choose(torch.as_tensor(action).long(), obs.own[:, :2], bad,
                                           obs.own[:, 4:6]).numpy()
        rows = len(action)
        try:
            yaws = np.broadcast_to(np.asarray(headings, dtype=np.float64), (rows,))
        except (TypeError, ValueError):
            raise ValueError(f"headings: expected one yaw (rad) or {rows}, got {headings!r}") from None
        if not np.isfinite(yaws).all():
            raise ValueError(f"heading holds NaN or inf ({headings!r}): the wheel speeds would be NaN")
        table = self.action_table_list
        out = []
        for r in range(rows):
            a = int(action[r])
            vx, vy = table[a]  # world frame, as FormationEnv.velocity_command (levels <= max_speed)
            yaw = float(yaws[r])
            c, s = math.cos(yaw), math.sin(yaw)
            bx, by = c * vx + s * vy, -s * vx + c * vy  # rotate by -heading into the robot frame
            omega = -self.yaw_gain * math.atan2(math.sin(yaw - self.yaw_ref), math.cos(yaw - self.yaw_ref))
            wheels = wheel_speeds(bx, by, omega, self.half_length, self.half_width)
            out.append(Command(action=a, velocity=(vx, vy), body_velocity=(bx, by, omega),
                               wheel_speeds=tuple(float(w) for w in wheels),  # type: ignore[arg-type]
                               logits=np.asarray(logits[r])))
        return out

    def act(
        self,
        position: ArrayLike,
        velocity: ArrayLike,
        goal: ArrayLike,
        partner_positions: ArrayLike,
        partner_velocities: ArrayLike,
        obstacle_positions: ArrayLike | None = None,
        obstacle_velocities: ArrayLike | None = None,
        heading: float = 0.0,
        obstacle_static: ArrayLike | None = None,
    ) -> Command:
        """One decision for this robot from raw world positions and velocities (``heading``: its yaw, rad)."""
        obs = self.observe(position, velocity, goal, partner_positions, partner_velocities,
                           obstacle_positions, obstacle_velocities, obstacle_static)
        return self.decide(obs, heading)[0]

    def act_team(
        self,
        team_positions: ArrayLike,
        team_velocities: ArrayLike,
        goals: ArrayLike,
        obstacle_positions: ArrayLike | None = None,
        obstacle_velocities: ArrayLike | None = None,
        headings: ArrayLike | float = 0.0,
        obstacle_static: ArrayLike | None = None,
    ) -> list[Command]:
        """Decisions for all N robots in one batched policy call (a central computer driving the team)."""
        obs = self.observe_team(team_positions, team_velocities, goals, obstacle_positions, obstacle_velocities,
                                obstacle_static=obstacle_static)
        return self.decide(obs, headings)
