"""How the env config is built from its groups: what the command line sets wins over a scenario's env block,
and every formation or number that cannot describe a world is refused in one line naming it."""

from __future__ import annotations

import math
import warnings

import pytest
import torch
from omegaconf import OmegaConf

from formation import group_file, load_env_config
from formation.env import ConfigError
from formation.env.config import build_env_config
from formation.methods import check_team_size, new_run
from formation.policies.base import Policy


def _build(scenario: str = "arena", given: tuple[str, ...] = (), **env: object):
    """build_env_config of conf/env/default.yaml with ``env`` set (dotted keys) for ``scenario``."""
    base = OmegaConf.load(group_file("env", "default"))
    for key, value in env.items():
        OmegaConf.update(base, key.replace("__", "."), value, force_add=True)
    return build_env_config(base, OmegaConf.load(group_file("scenario", scenario)),
                            OmegaConf.load(group_file("reward", "paper")), given=given)


def _side(cfg) -> float:
    off = torch.tensor(cfg.offsets)
    return float((off[0] - off[1]).norm())


def test_the_command_lines_env_keys_win_over_the_scenarios() -> None:
    """scenario=arena sets env.formation.side=0.6 and env.agent_radius=0.15; env.formation.side=0.9 or
    env.agent_radius=0.2 on the command line used to be replaced by them without a word."""
    assert _side(_build()) == pytest.approx(0.6)
    assert _side(_build(formation__side=0.9)) == pytest.approx(0.6)  # not given: the arena's, as before
    assert _side(_build(formation__side=0.9, given=("formation.side",))) == pytest.approx(0.9)
    cfg = _build(agent_radius=0.2, given=("agent_radius",))
    assert cfg.agent_radius == 0.2 and cfg.obstacle_radius == 0.15  # the other arena keys stay
    square = [[0.5, 0.0], [0.0, 0.5], [-0.5, 0.0], [0.0, -0.5]]
    cfg = _build(num_agents=4, formation__shape="offsets", formation__offsets=square,
                 given=("num_agents", "formation.shape", "formation.offsets"))
    assert len(cfg.offsets) == 4 and cfg.field_half == 3.0
    assert _side(_build("dense", formation__side=2.5)) == pytest.approx(2.5)  # no env block: as always


@pytest.mark.parametrize(("env", "message"), [
    ({"formation__offsets": [[1, 0], [-1, 0], [0, 1]]},
     "env.formation.offsets is given but env.formation.shape=regular_polygon ignores it"),
    ({"formation__sidee": 3}, "env.formation: unknown key(s) ['sidee']"),
    ({"formation__shape": "offsets", "formation__offsets": 5}, "env.formation.offsets=5: a list of [x, y] per agent"),
    ({"formation": None}, "env.formation=None: a mapping"),
    ({"formation__shape": "offsets", "formation__offsets": [[1, 0], [-1], [0, 1]]},
     "env.formation.offsets[1]=[-1]: an [x, y] pair in m"),
    ({"formation__shape": "offsets", "formation__offsets": [[1, 0], [-1, math.nan], [0, 1]]},
     "env.formation.offsets[1][1]=nan: must be a finite number"),
    ({"formation__side": "abc"}, "env.formation.side='abc': not a number"),
    ({"formation__side": math.inf}, "env.formation.side=inf: must be a finite number"),
    ({"dt": math.inf}, "env.dt=inf: must be a finite number"),
    ({"max_speed": math.nan}, "env.max_speed=nan: must be a finite number"),
    ({"speed_levels": [0.0, math.inf]}, "env.speed_levels[1]=inf: must be a finite number"),
    # a mistyped value failed deep inside (TypeError) or ran as something else ('no' is true)
    ({"dt": "abc"}, "env.dt='abc': not a number"),
    ({"max_speed": None}, "env.max_speed=None: not a number"),
    ({"goal_tolerance": [1]}, "env.goal_tolerance=[1]: not a number"),
    ({"dyn_progress_range": [0.1]}, "env.dyn_progress_range=[0.1]: a [low, high] pair"),
    ({"terminate_on_collision": "no"}, "env.terminate_on_collision='no': must be true or false"),
    ({"sense_walls": 1}, "env.sense_walls=1: must be true or false"),
    ({"max_steps": 1.5}, "env.max_steps=1.5: not a whole number"),
    ({"max_steps": True}, "env.max_steps=True: not a number"),
    ({"dynamics": 3}, "env.dynamics=3: a name"),
])
def test_a_formation_or_number_that_is_no_world_is_one_line(env: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError) as err:
        _build("dense", **env)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_two_agents_warn_that_the_formation_error_says_nothing() -> None:
    with pytest.warns(UserWarning, match="env.num_agents=2: the normalised Laplacian of two agents"):
        cfg = load_env_config("sparse", num_agents=2)
    assert cfg.num_agents == 2
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_env_config("sparse")  # three: nothing to say


def test_a_learned_policy_on_another_team_size_is_noted_once(capsys: pytest.CaptureFixture[str]) -> None:
    class Trained(Policy):
        name, trained_agents = "ours", 3

        def act(self, obs):  # pragma: no cover - never stepped
            raise AssertionError

    new_run()
    four = load_env_config("sparse", num_agents=4)
    for _ in range(2):
        check_team_size(Trained(), four)
    err = capsys.readouterr().err
    assert err.count("note: env.num_agents=4: ours was trained with 3 agents") == 1
    check_team_size(Trained(), load_env_config("sparse"))
    assert capsys.readouterr().err == ""


def test_a_checkpoint_of_another_team_size_names_the_env_setting() -> None:
    from formation.policies.checkpoint import CheckpointMismatchError, check_network

    ckpt = {"network": {"num_agents": 3, "encoder_hidden": 64}}
    with pytest.raises(CheckpointMismatchError, match=r"num_agents=3 \(config 4\); use env.num_agents=3$"):
        check_network(ckpt, {"num_agents": 4, "encoder_hidden": 64}, "ours.pt", keys=("num_agents", "encoder_hidden"))
    with pytest.raises(CheckpointMismatchError, match="use env.num_agents=3 and the matching network= config$"):
        check_network(ckpt, {"num_agents": 4, "encoder_hidden": 128}, "ours.pt",
                      keys=("num_agents", "encoder_hidden"))


def test_run_py_passes_the_command_lines_env_keys(tmp_path) -> None:
    """End to end: scenario=arena env.formation.side=0.9 records slots 0.9 m apart."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    import numpy as np

    root = Path(__file__).resolve().parents[1]
    run = subprocess.run([sys.executable, str(root / "run.py"), "method=straight", "scenario=arena",
                          "env.formation.side=0.9", "eval.episodes=1", "eval.record=1", "eval.figure=false",
                          f"hydra.run.dir={tmp_path}"], capture_output=True, text=True, timeout=120, cwd=root)
    assert run.returncode == 0, run.stderr[-1500:]
    meta = json.loads(str(np.load(next(tmp_path.glob("episodes/*.npz")))["meta"]))
    off = np.asarray(meta["offsets"])
    assert np.linalg.norm(off[0] - off[1]) == pytest.approx(0.9, abs=1e-5)


@pytest.mark.parametrize(("key", "value", "message"), [
    ("avoid_weight", math.inf, "reward.avoid_weight=inf: must be a finite number"),
    ("goal_bonus", "abc", "reward.goal_bonus='abc': not a number"),
])
def test_a_reward_weight_that_is_no_number_is_one_line(key: str, value: object, message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace("[", r"\[")):
        load_env_config("sparse", **{key: value})


def test_another_scenario_of_the_run_keeps_its_own_env_block(tmp_path) -> None:
    """The command line's env.formation.side=2.5 is for scenario=dense; the robustness grid's arena cell keeps the
    arena's 0.6 m (2.5 m slots do not fit the 6 m arena, so the run would stop there)."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    run = subprocess.run([sys.executable, str(root / "run.py"), "mode=robustness", "method=straight",
                          "scenario=dense", "env.formation.side=2.5", "robustness.episodes=1",
                          "robustness.obs_noise=[0.0]", "robustness.action_delay=[0]", "robustness.dynamics=[ideal]",
                          "robustness.figure=false", f"hydra.run.dir={tmp_path}"],
                         capture_output=True, text=True, timeout=120, cwd=root)
    assert run.returncode == 0, run.stderr[-1500:]
    assert "arena ideal noise 0 delay 0" in run.stdout


def _still_formation_avoid(env) -> float:
    """The avoid term of one step with the agents standing in their slots around their start (no obstacles)."""
    env.reset(seed=0)
    env.agent_pos[:] = env.agent_pos.mean(1, keepdim=True) + env.offsets
    _, _, _, _, info = env.step(torch.zeros(env.num_envs, env.num_agents, dtype=torch.long))
    return float(info["reward_terms"]["avoid"].min())


def test_the_arena_scales_the_danger_lengths_with_its_world() -> None:
    """The arena scales every length of the main scenarios by 0.3 but left the reward's danger zone at 0.5 m: the
    0.3 m body gap of its 0.6 m triangle sat inside it, so keeping the formation cost about -100 per step (4x
    the full-speed progress reward), and its policy spread the triangle to 2 m sides (the scale-free formation
    error cannot see that). Its reward block now scales delta and c; other scenarios keep the paper's."""
    from formation import make_env

    arena, dense = make_env("arena", num_envs=2, num_dynamic=0), make_env("dense", num_envs=2)
    assert (arena.cfg.reward.danger_distance, arena.cfg.reward.danger_c) == (0.15, 0.15)
    assert (dense.cfg.reward.danger_distance, dense.cfg.reward.danger_c) == (0.5, 0.5)
    assert arena.cfg.reward.danger_b == dense.cfg.reward.danger_b  # a magnitude, not a length
    assert _still_formation_avoid(arena) == 0.0
    unscaled = make_env("arena", num_envs=2, num_dynamic=0, danger_distance=0.5, danger_c=0.5)
    assert _still_formation_avoid(unscaled) < -90.0
    # the same curve at scaled gaps: r(0.3 g) in the arena is r(g) in the field
    from formation.env.geometry import danger_penalty

    g = torch.tensor([0.05, 0.2, 0.4])
    assert torch.allclose(danger_penalty(0.3 * g, 0.15, 0.5, 0.15, 2.5), danger_penalty(g, 0.5, 0.5, 0.5, 2.5))


def test_the_command_lines_reward_keys_win_over_the_scenarios() -> None:
    """reward.danger_distance=0.4 with scenario=arena is the user's, as env.* keys are; the block's other key
    stays, and a run's other scenario (robustness's arena cells beside dense) keeps its own block."""
    from hydra import compose, initialize_config_dir
    from hydra.core.hydra_config import HydraConfig

    from formation.env.config import CONF_DIR

    def built(*overrides: str, scenario: str | None = None):
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            cfg = compose("config", overrides=list(overrides), return_hydra_config=True)
            HydraConfig.instance().set_config(cfg)
            scen = cfg.scenario if scenario is None else OmegaConf.load(group_file("scenario", scenario))
            return build_env_config(cfg.env, scen, cfg.reward).reward

    try:
        own = built("scenario=arena", "reward.danger_distance=0.4")
        assert (own.danger_distance, own.danger_c) == (0.4, 0.15)
        other = built("scenario=dense", "reward.danger_distance=0.4", scenario="arena")
        assert (other.danger_distance, other.danger_c) == (0.15, 0.15)
    finally:
        HydraConfig.instance().cfg = None


def test_too_many_static_obstacles_fail_at_once() -> None:
    """scenario.num_static=40 searched 512 spawn rounds for about six minutes before its error; the corridor's area
    bounds how many obstacles a clearance apart fit in it."""
    import time

    import formation

    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match=r"^scenario\.num_static=40: at most 14 static obstacles"):
        formation.make_env("dense", num_envs=4, num_static=40)
    assert time.perf_counter() - t0 < 5
    for scenario in ("sparse", "medium", "dense", "extreme", "arena"):  # the shipped counts pass
        formation.load_env_config(scenario)
    formation.make_env("dense", num_envs=2, num_static=8)  # under the bound: spawning decides

