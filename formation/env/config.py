"""The environment's configuration: one validated dataclass built from the Hydra groups env, scenario, reward.

Every number of SPEC sections 1 to 6 comes from conf/ (no defaults here), so a user changes the world by
editing YAML or passing an override, and a bad value fails at construction with one line naming it.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from formation.env.geometry import regular_polygon_offsets

CONF_DIR = Path(__file__).resolve().parents[2] / "conf"


class ConfigError(ValueError):
    """A configuration value that cannot work; the message names it in one line."""


def config_number(name: str, value: Any, kind: type = float, at_least: float | None = None,
                  above: float | None = None, at_most: float | None = None) -> Any:
    """``kind(value)``, or a ConfigError naming ``name``: Hydra passes a mistyped value on as a string, and
    int() of it would fail later, far from the setting. ``kind=int`` refuses a fraction (int(2.5) would silently
    be 2); ``at_least``, ``above`` and ``at_most`` bound the value."""
    # any real that is not an int (numpy's float32 included, which is not a float subclass)
    fractional_kind = isinstance(value, numbers.Real) and not isinstance(value, numbers.Integral)
    try:
        if kind is int and fractional_kind and not float(value).is_integer():
            raise ValueError
        number = kind(value)
    except (TypeError, ValueError):
        what = "not a whole number" if kind is int and fractional_kind else "not a number"
        raise ConfigError(f"{name}={value!r}: {what}") from None
    def shown(bound: float) -> str:  # 4294967295, not 4.29497e+09
        return str(int(bound)) if float(bound).is_integer() else f"{bound:g}"

    if at_least is not None and not number >= at_least:
        raise ConfigError(f"{name}={value!r}: must be >= {shown(at_least)}")
    if above is not None and not number > above:
        raise ConfigError(f"{name}={value!r}: must be > {shown(above)}")
    if at_most is not None and not number <= at_most:
        raise ConfigError(f"{name}={value!r}: must be <= {shown(at_most)}")
    return number


def _finite(name: str, value: Any) -> float:
    number = config_number(name, value)
    if not math.isfinite(number):
        raise ConfigError(f"{name}={value!r}: must be a finite number")
    return number


def check_settings(given: Mapping[str, Any], base: Mapping[str, Any], prefix: str = "",
                   optional: Collection[str] = (), free: Collection[str] = ()) -> None:
    """A one-line ConfigError for the first setting of ``given`` that ``base`` (the same config files with no
    command-line overrides) does not have, or whose value is not of the file's kind: true/false for a bool, a
    finite number for a number. Hydra passes ``eval.greedy=maybe`` on as a string (which is true) and
    ``+eval.episode=3`` as a new key that nothing reads. ``optional``: keys (dotted) that may be added;
    ``free``: keys whose value may be of another kind than the file's (``distill.bf16``: false, true or all)."""
    for key, value in given.items():
        name = f"{prefix}{key}"
        if key not in base:
            if not any(name == o or name.startswith(f"{o}.") for o in optional):
                raise ConfigError(f"{name}: not a setting; {prefix.rstrip('.') or 'the top level'} has "
                                  f"{', '.join(map(str, base))}")
            continue
        default = base[key]
        if name in free or value is None or default is None:
            continue
        if isinstance(default, Mapping):
            if not isinstance(value, Mapping):
                raise ConfigError(f"{name}={value!r}: a group of settings ({', '.join(map(str, default))})")
            check_settings(value, default, f"{name}.", optional, free)
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"{name}={value!r}: must be true or false")
        elif isinstance(default, (int, float)):
            if isinstance(value, bool):
                raise ConfigError(f"{name}={value!r}: must be a finite number")
            _finite(name, value)


def action_table(speed_levels: Any, num_directions: int) -> torch.Tensor:
    """World velocity [levels x directions, 2] (float64) of each discrete action, index = speed * dirs + direction."""
    speeds = torch.tensor([float(v) for v in speed_levels], dtype=torch.float64)
    ang = torch.arange(num_directions, dtype=torch.float64) * (2 * math.pi / num_directions)
    return (speeds[:, None, None] * torch.stack([ang.cos(), ang.sin()], -1)[None]).reshape(-1, 2)


@dataclass(frozen=True)
class RewardConfig:
    avoid_weight: float
    nav_weight: float
    formation_weight: float
    collision_penalty: float
    danger_distance: float
    danger_b: float
    danger_c: float
    goal_bonus: float
    out_of_bounds_penalty: float = 0.0  # per agent out of the field, in r_avoid's units (0: the paper)
    failure_penalty: float = 0.0  # once per episode, on its first collision or exit, in r_avoid's units (0: the paper)
    wall_danger: float = 0.0  # weight of the danger term between each agent and the field's edge (0: the paper)
    time_penalty: float = 0.0  # every step of a running episode, in r_avoid's units (0: the paper)


@dataclass(frozen=True)
class EnvConfig:
    scenario: str
    num_agents: int
    offsets: tuple[tuple[float, float], ...]  # canonical frame, agent 0 pointing along +x
    field_half: float
    bound: float
    dt: float
    max_steps: int
    agent_radius: float
    obstacle_radius: float
    max_speed: float
    goal_distance: float
    start_box: float
    goal_tolerance: float
    consensus_gain: float
    sensing_radius: float
    max_entities: int
    sense_walls: bool
    speed_levels: tuple[float, ...]
    num_directions: int
    num_dynamic: int
    num_static: int
    max_dynamic: int
    max_static: int
    obstacle_speed_min: float
    obstacle_speed_max: float
    dyn_progress_range: tuple[float, float]
    dyn_lateral: float
    dyn_time_jitter: float
    dyn_clear_start: float
    dyn_clear_goal: float
    dyn_clear_obstacle: float
    static_progress_range: tuple[float, float]
    static_lateral: float
    static_clear_slot: float
    static_clear_static: float
    spawn_attempts: int
    spawn_rounds: int
    spawn_pool: int  # episodes spawned ahead in one batch for the auto-resets (0: spawn each reset alone)
    terminate_on_collision: bool
    dynamics: str  # "ideal" (p += v dt) or "mecanum" (wheel PID chain of formation.robot)
    obs_noise_pos: float  # std of Gaussian noise on observed positions, m
    obs_noise_vel: float  # std of Gaussian noise on observed velocities, m/s
    action_delay: int  # decisions between choosing a command and the robot executing it
    compile: bool  # torch.compile the step (same results; faster after a one-off compile of ~20-60 s)
    reward: RewardConfig
    robot: dict | None = None  # conf/robot/<name>.yaml when dynamics is "mecanum"

    @property
    def num_actions(self) -> int:
        return len(self.speed_levels) * self.num_directions

    @property
    def max_obstacles(self) -> int:
        return self.max_dynamic + self.max_static

    def offsets_tensor(self) -> torch.Tensor:
        return torch.tensor(self.offsets, dtype=torch.float64)

    def action_table(self) -> torch.Tensor:
        return action_table(self.speed_levels, self.num_directions)


def _as_dict(node: Any) -> dict:
    if node is None:
        return {}
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(node, DictConfig):
            return OmegaConf.to_container(node, resolve=True)  # type: ignore[return-value]
    except ImportError:  # pragma: no cover
        pass
    return dict(node)


def _typed(name: str, value: Any, kind: str) -> Any:
    """``value`` as the EnvConfig/RewardConfig field type ``kind`` (its annotation), or a one-line ConfigError
    naming it: a mistyped value (env.dt=abc, env.terminate_on_collision=no) failed deep inside, or ran as
    something else (the string 'no' is true)."""
    if kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{name}={value!r}: must be true or false")
        return value
    if kind in ("int", "float") and isinstance(value, bool):
        raise ConfigError(f"{name}={value!r}: not a number")
    if kind == "int":
        return config_number(name, value, int)
    if kind == "float":
        return _finite(name, value)
    if kind.startswith("tuple[float"):
        if isinstance(value, (str, bytes, Mapping)) or not hasattr(value, "__iter__"):
            raise ConfigError(f"{name}={value!r}: a list of numbers")
        items = tuple(_finite(f"{name}[{i}]", v) for i, v in enumerate(value))
        if kind == "tuple[float, float]" and len(items) != 2:
            raise ConfigError(f"{name}={list(value)!r}: a [low, high] pair")
        if not items:
            raise ConfigError(f"{name}=[]: at least one number")
        return items
    if kind == "str" and not isinstance(value, str):
        raise ConfigError(f"{name}={value!r}: a name")
    return value


def _offsets_from(formation: Any, num_agents: int) -> tuple[tuple[float, float], ...]:
    if not isinstance(formation, Mapping):
        raise ConfigError(f"env.formation={formation!r}: a mapping with shape (regular_polygon or offsets) and its "
                          "side or offsets")
    unknown = set(formation) - {"shape", "side", "offsets"}
    if unknown:
        raise ConfigError(f"env.formation: unknown key(s) {sorted(unknown)}; options: shape, side, offsets")
    shape = formation.get("shape", "regular_polygon")
    if shape == "regular_polygon":
        if formation.get("offsets") is not None:  # they would be ignored, and a wrong count with them
            raise ConfigError("env.formation.offsets is given but env.formation.shape=regular_polygon ignores it; "
                              "set env.formation.shape=offsets")
        side = _finite("env.formation.side", formation.get("side"))
        if side <= 0:
            raise ConfigError(f"env.formation.side={side}: must be > 0")
        off = regular_polygon_offsets(num_agents, side)
    elif shape == "offsets":
        raw = formation.get("offsets")
        if raw is not None and (isinstance(raw, (str, bytes, Mapping)) or not hasattr(raw, "__len__")):
            raise ConfigError(f"env.formation.offsets={raw!r}: a list of [x, y] per agent")
        if raw is None or len(raw) != num_agents:
            got = None if raw is None else len(raw)
            raise ConfigError(f"env.formation.offsets has {got} entries but env.num_agents={num_agents}")
        pairs = []
        for i, xy in enumerate(raw):
            if isinstance(xy, (str, bytes, Mapping)) or not hasattr(xy, "__len__") or len(xy) != 2:
                raise ConfigError(f"env.formation.offsets[{i}]={xy!r}: an [x, y] pair in m")
            pairs.append([_finite(f"env.formation.offsets[{i}][{j}]", v) for j, v in enumerate(xy)])
        off = torch.tensor(pairs, dtype=torch.float64)
        off = off - off.mean(0)  # offsets are relative to the centroid by definition
        if off[0].norm() < 1e-9:
            raise ConfigError("env.formation.offsets: agent 0 sits on the centroid, so it cannot point at the goal")
        angle = math.atan2(float(off[0, 1]), float(off[0, 0]))  # rotate agent 0 onto +x
        c, s = math.cos(-angle), math.sin(-angle)
        off = off @ torch.tensor([[c, s], [-s, c]], dtype=torch.float64)
    else:
        raise ConfigError(f"env.formation.shape={shape!r}: expected 'regular_polygon' or 'offsets'")
    return tuple((float(x), float(y)) for x, y in off.tolist())


def build_env_config(env: Any, scenario: Any, reward: Any, robot: Any = None, given: Collection[str] | None = None,
                     **overrides: Any) -> EnvConfig:
    """Merge the config groups and validate. A scenario may set env keys under `env:` (the arena's lengths) and
    reward keys under `reward:` (the arena's danger lengths);
    the keys in ``given`` (``formation.side``, ``agent_radius``, ...: default, the ``env.`` keys of this run's
    command line, when ``scenario`` is the run's own) keep env's value, since the user set them for this run."""
    env_d = _as_dict(env)
    scen_d = _as_dict(scenario)
    # the command line's reward.* keys win over the scenario's reward block as its env.* keys do over its env block
    given_reward = _keys_given("reward", str(scen_d.get("name", ""))) if given is None else set()
    if given is None:
        given = _keys_given("env", str(scen_d.get("name", "")))
    for key, value in _as_dict(scen_d.get("env")).items():
        if key == "formation" and isinstance(value, Mapping) and isinstance(env_d.get(key), Mapping):
            if key not in given:  # merged key by key: env.formation.side=... on the command line wins
                env_d[key] = {**env_d[key], **{k: v for k, v in value.items() if f"formation.{k}" not in given}}
        elif key not in given:
            env_d[key] = value
    rew_d = _as_dict(reward)
    for key, value in _as_dict(scen_d.get("reward")).items():  # the arena's danger lengths, scaled like its world
        if key not in given_reward:
            rew_d[key] = value
    counts = {"num_dynamic": scen_d.get("num_dynamic"), "num_static": scen_d.get("num_static")}
    rew_fields = {f.name for f in dataclasses.fields(RewardConfig)}
    for key, value in overrides.items():
        if key in ("num_dynamic", "num_static"):
            counts[key] = value
        elif key in rew_fields:
            rew_d[key] = value  # also a newer option that an older run folder's reward config lacks
        elif key in env_d or key in ("max_dynamic", "max_static"):
            env_d[key] = value
        else:
            raise ConfigError(f"make_env: unknown override {key!r}")
    for key, value in counts.items():
        if value is None:
            raise ConfigError(f"scenario.{key} is missing")
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise ConfigError(f"scenario.{key}={value!r}: must be a non-negative integer")

    n = env_d.get("num_agents")
    if not isinstance(n, int) or n < 2:
        raise ConfigError(f"env.num_agents={n!r}: must be an integer >= 2")
    if n == 2:
        import warnings

        warnings.warn("env.num_agents=2: the normalised Laplacian of two agents is the same for every placement "
                      "(it is scale invariant), so the formation error and the reward's formation term are 0; "
                      "distance_error_m still measures the slots", stacklevel=2)
    formation = env_d.pop("formation")
    fields = {f.name for f in dataclasses.fields(EnvConfig)}
    known = fields - {"scenario", "offsets", "num_dynamic", "num_static", "reward", "max_dynamic", "max_static",
                      "robot"}
    unknown = set(env_d) - known - {"max_dynamic", "max_static"}
    if unknown:
        raise ConfigError(f"env: unknown key(s) {sorted(unknown)}")
    missing = known - set(env_d)
    if missing:
        raise ConfigError(f"env: missing key(s) {sorted(missing)}")
    max_dyn = env_d.pop("max_dynamic", None)
    max_sta = env_d.pop("max_static", None)
    max_dyn = counts["num_dynamic"] if max_dyn is None else config_number("env.max_dynamic", max_dyn, int, at_least=0)
    max_sta = counts["num_static"] if max_sta is None else config_number("env.max_static", max_sta, int, at_least=0)
    kinds = {f.name: str(f.type) for f in dataclasses.fields(EnvConfig)}
    env_d = {k: _typed(f"env.{k}", v, kinds[k]) for k, v in env_d.items()}
    bad = set(rew_d) - rew_fields
    if bad:
        raise ConfigError(f"reward: unknown key(s) {sorted(bad)}")
    required = {f.name for f in dataclasses.fields(RewardConfig) if f.default is dataclasses.MISSING}
    if required - set(rew_d):  # the later options have defaults, so older run folders' configs still load
        raise ConfigError(f"reward: missing key(s) {sorted(required - set(rew_d))}")

    cfg = EnvConfig(
        robot=_as_dict(robot) or None,
        scenario=str(scen_d.get("name", "custom")),
        offsets=_offsets_from(formation, n),
        max_dynamic=max_dyn,
        max_static=max_sta,
        reward=RewardConfig(**{k: _finite(f"reward.{k}", v) for k, v in rew_d.items()}),
        **counts,
        **env_d,
    )
    validate(cfg)
    return cfg


def command_line_overrides() -> list[str]:
    """This run's command-line overrides (``key=value``, ``+key=...``, ...); none outside Hydra."""
    from hydra.core.hydra_config import HydraConfig

    try:
        return list(HydraConfig.get().overrides.task)
    except ValueError:  # not under Hydra (tests, notebooks)
        return []


def run_command() -> str:
    """The command that gives this run (for a checkpoint's provenance): the command line, or for a job of a -m
    sweep, run.py with the job's own overrides (the sweep's line names every job's values at once)."""
    import sys

    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    command = " ".join(sys.argv)
    try:
        hydra_cfg = HydraConfig.get()
    except ValueError:  # not under Hydra
        return command
    if hydra_cfg.mode != RunMode.MULTIRUN:
        return command
    return f"run.py {' '.join(hydra_cfg.overrides.task)}  # job {hydra_cfg.job.num} of: {command}"


def command_line_keys() -> set[str]:
    """The keys this run's command line set (``key=...``, ``+key=...``, ``++key=...``, ``~key``)."""
    return {o.split("=", 1)[0].lstrip("+~") for o in command_line_overrides()}


def run_choice(group: str) -> str | None:
    """The option of config group ``group`` this run composed (``method=<file>``); None outside Hydra."""
    from hydra.core.hydra_config import HydraConfig

    try:
        return HydraConfig.get().runtime.choices.get(group)
    except ValueError:  # not under Hydra
        return None


def _keys_given(group: str, scenario: str) -> set[str]:
    """The ``<group>.<key>`` settings (``env``, ``reward``) of this run's command line, without the prefix, for the
    run's own scenario: they were set for it, and win over its ``env:`` / ``reward:`` block; another scenario the
    run builds (robustness's arena cells, a distillation's validation) keeps its own blocks."""
    own = run_choice("scenario")
    if own is not None and own != scenario:
        return set()
    return {k.removeprefix(f"{group}.") for k in command_line_keys() if k.startswith(f"{group}.")}


def validate(cfg: EnvConfig) -> None:
    """Reject values that cannot describe a working world, each with a one-line message."""
    for part, prefix in ((cfg, "env."), (cfg.reward, "reward.")):  # inf passed the bounds below, nan came later
        for field in dataclasses.fields(part):
            value = getattr(part, field.name)
            if any(isinstance(v, float) and not math.isfinite(v) for v in (value if isinstance(value, tuple)
                                                                          else (value,))):
                raise ConfigError(f"{prefix}{field.name}={value!r}: must be finite")
    positive = ["field_half", "bound", "dt", "agent_radius", "obstacle_radius", "max_speed", "goal_distance",
                "start_box", "goal_tolerance", "sensing_radius"]
    for name in positive:
        if not getattr(cfg, name) > 0:
            raise ConfigError(f"env.{name}={getattr(cfg, name)}: must be > 0")
    if not isinstance(cfg.spawn_pool, int) or isinstance(cfg.spawn_pool, bool) or cfg.spawn_pool < 0:
        raise ConfigError(f"env.spawn_pool={cfg.spawn_pool!r}: must be an integer >= 0")
    for name in ("max_steps", "max_entities", "num_directions", "spawn_attempts", "spawn_rounds"):
        v = getattr(cfg, name)
        if not isinstance(v, int) or v < 1:
            raise ConfigError(f"env.{name}={v!r}: must be an integer >= 1")
    if cfg.bound > cfg.field_half:
        raise ConfigError(f"env.bound={cfg.bound} exceeds env.field_half={cfg.field_half}")
    if cfg.start_box >= cfg.bound:
        raise ConfigError(f"env.start_box={cfg.start_box} must be inside env.bound={cfg.bound}")
    if cfg.goal_distance > 2 * math.sqrt(2) * cfg.start_box:
        raise ConfigError(f"env.goal_distance={cfg.goal_distance} cannot fit in a start box of half-size "
                          f"{cfg.start_box}")
    if cfg.num_dynamic > cfg.max_dynamic or cfg.num_static > cfg.max_static:
        raise ConfigError(
            f"obstacle counts {cfg.num_dynamic}+{cfg.num_static} exceed capacity max_dynamic={cfg.max_dynamic}, "
            f"max_static={cfg.max_static}")
    lo, hi = cfg.static_progress_range
    long, wide, r = max(hi - lo, 0.0) * cfg.goal_distance, 2 * cfg.static_lateral, cfg.static_clear_static / 2
    if cfg.num_static > 1 and r > 0:  # discs of radius r round the obstacles are disjoint inside the corridor + r:
        fit = math.floor((long * wide + 2 * r * (long + wide) + math.pi * r * r) / (math.pi * r * r))
        if cfg.num_static > fit:  # an upper bound; spawning would try 512 rounds (minutes) before it gave up
            raise ConfigError(f"scenario.num_static={cfg.num_static}: at most {fit} static obstacles "
                              f"env.static_clear_static={cfg.static_clear_static} m apart fit in the corridor "
                              f"({long:.1f} m x {wide:.1f} m: env.static_progress_range of env.goal_distance, "
                              "2 x env.static_lateral)")
    if not 0 <= cfg.obstacle_speed_min <= cfg.obstacle_speed_max:
        raise ConfigError(f"env.obstacle_speed range [{cfg.obstacle_speed_min}, {cfg.obstacle_speed_max}] is invalid")
    for name in ("dyn_progress_range", "static_progress_range"):
        lo, hi = getattr(cfg, name)
        if not 0 <= lo <= hi <= 1:
            raise ConfigError(f"env.{name}=[{lo}, {hi}]: must satisfy 0 <= low <= high <= 1")
    if any(s < 0 for s in cfg.speed_levels) or max(cfg.speed_levels) > cfg.max_speed + 1e-9:
        raise ConfigError(f"env.speed_levels={list(cfg.speed_levels)}: must lie in [0, max_speed={cfg.max_speed}]")
    off = cfg.offsets_tensor()
    if len(off) >= 2:
        d = (off[:, None] - off[None]).norm(dim=-1) + torch.eye(len(off)) * 1e9
        if d.min() < 2 * cfg.agent_radius:
            raise ConfigError(f"env.formation: agents' desired slots overlap (closest pair {d.min():.3f} m apart "
                              f"< 2 * agent_radius = {2 * cfg.agent_radius})")
    reach = float(off.norm(dim=-1).max())  # a slot's distance from the formation's centre
    if cfg.start_box + reach > cfg.bound:  # S and G are centres in the box: a slot could start or end outside
        raise ConfigError(f"env.formation: slots reach {reach:.3g} m from the centre, so with env.start_box="
                          f"{cfg.start_box} a start or goal slot can lie outside env.bound={cfg.bound}; shrink the "
                          "formation or the start box")
    if not isinstance(cfg.compile, bool):
        raise ConfigError(f"env.compile={cfg.compile!r}: must be true or false")
    if cfg.dynamics not in ("ideal", "mecanum"):
        raise ConfigError(f"env.dynamics={cfg.dynamics!r}: expected 'ideal' or 'mecanum'")
    if cfg.obs_noise_pos < 0 or cfg.obs_noise_vel < 0:
        raise ConfigError(f"env.obs_noise_pos={cfg.obs_noise_pos}, obs_noise_vel={cfg.obs_noise_vel}: must be >= 0")
    if not isinstance(cfg.action_delay, int) or cfg.action_delay < 0:
        raise ConfigError(f"env.action_delay={cfg.action_delay!r}: must be an integer >= 0")
    if cfg.reward.danger_distance <= 0 or cfg.reward.danger_c <= 0:
        raise ConfigError("reward.danger_distance and reward.danger_c must be > 0")
    for key in ("out_of_bounds_penalty", "failure_penalty", "wall_danger", "time_penalty"):  # beyond the paper
        value = getattr(cfg.reward, key)
        if not (math.isfinite(value) and value >= 0):
            raise ConfigError(f"reward.{key}={value}: must be a finite number >= 0 (0 = the paper)")
