"""The environment's public API edges: seed validation, gymnasium's np_random, observation dtypes, the info
format of finished worlds, and the docstrings that describe them."""

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pytest
import torch
from gymnasium.utils import seeding

import formation
from formation import load_env_config, make_env
from formation.env import FormationEnv
from formation.env import observation as observation_module
from formation.env.config import CONF_DIR

BAD_SEEDS = [-1, 2**32, 2**64, 1.5, 1.0, np.float64(2.0), "3", True, False, np.bool_(True), [1], torch.tensor(3)]


def _initial(env: FormationEnv) -> dict[str, torch.Tensor]:
    obs = env.observation
    return {**{k: v.clone() for k, v in obs.items()},
            **{n: getattr(env, n).clone() for n in ("agent_pos", "goal_pos", "offsets", "obs_pos", "obs_vel")}}


def _same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]) for k in a)


# ------------------------------------------------------------------ seeds
@pytest.mark.parametrize("seed", BAD_SEEDS, ids=repr)
def test_reset_refuses_a_seed_that_is_not_a_whole_number_in_range(seed):
    env = make_env("empty", num_envs=2, seed=0)
    with pytest.raises(ValueError, match=r"^seed=.*: must be a whole number in \[0, 2\*\*32\)$") as err:
        env.reset(seed=seed)
    assert "\n" not in str(err.value) and str(err.value).startswith(f"seed={seed!r}:")
    assert env.seed == 0  # nothing changed


@pytest.mark.parametrize("seed", BAD_SEEDS, ids=repr)
def test_construction_refuses_a_bad_seed(seed):
    with pytest.raises(ValueError, match=r"must be a whole number in \[0, 2\*\*32\)"):
        make_env("empty", num_envs=2, seed=seed)
    with pytest.raises(ValueError, match=r"must be a whole number in \[0, 2\*\*32\)"):
        FormationEnv(load_env_config("empty"), num_envs=2, seed=seed)


def test_message_names_the_value():
    with pytest.raises(ValueError) as err:
        make_env("empty", num_envs=1).reset(seed=-1)
    assert str(err.value) == "seed=-1: must be a whole number in [0, 2**32)"


def test_seed_2_32_does_not_silently_replay_seed_0():
    """The hash takes seeds modulo 2**32: 2**32 would give exactly the episodes of seed 0."""
    with pytest.raises(ValueError):
        make_env("dense", num_envs=2, seed=2**32)
    env = make_env("dense", num_envs=2, seed=0)
    with pytest.raises(ValueError):
        env.reset(seed=2**32 + 1000)


def test_numpy_integers_and_the_range_ends_are_whole_seeds():
    ref = make_env("dense", num_envs=3, seed=1000)
    ref.reset()
    for seed in (np.int64(1000), np.uint32(1000), np.int32(1000)):
        env = make_env("dense", num_envs=3, seed=seed)
        env.reset()
        assert type(env.seed) is int and env.seed == 1000
        assert _same(_initial(env), _initial(ref))
        env.reset(seed=0)
        env.reset(seed=seed)
        assert type(env.seed) is int and _same(_initial(env), _initial(ref))
    env = make_env("empty", num_envs=1, seed=2**32 - 1)
    env.reset(seed=0)
    env.reset(seed=np.uint64(2**32 - 1))
    assert env.seed == 2**32 - 1


def test_pettingzoo_reset_refuses_a_bad_seed():
    pytest.importorskip("pettingzoo")
    from formation.env.pettingzoo_env import FormationParallelEnv

    env = FormationParallelEnv(load_env_config("empty"), seed=0)
    for seed in (-1, 1.5, "3", True, 2**32):
        with pytest.raises(ValueError, match=r"must be a whole number in \[0, 2\*\*32\)"):
            env.reset(seed=seed)
    with pytest.raises(ValueError):
        FormationParallelEnv(load_env_config("empty"), seed=-1)
    env.reset(seed=np.int64(4))
    assert env._env.seed == 4


# ------------------------------------------------------------------ gymnasium's np_random
def test_reset_seed_seeds_np_random_and_leaves_the_episodes_alone():
    env = make_env("dense", num_envs=3, seed=0)
    env.reset(seed=7)
    assert env.np_random_seed == 7
    expected, _ = seeding.np_random(7)
    np.testing.assert_array_equal(env.np_random.random(5), expected.random(5))
    env.reset(seed=np.int64(9))
    assert env.np_random_seed == 9 and type(env.np_random_seed) is int

    # reset() without a seed keeps the generator where it is (gymnasium's semantics)
    env.reset(seed=7)
    first = env.np_random.random()
    env.reset()
    assert env.np_random.random() != first

    # drawing from np_random, or seeding it, changes neither the episodes nor torch's global generator
    fresh = make_env("dense", num_envs=3, seed=7)
    fresh.reset()
    env.np_random.random(100)
    torch_state = torch.random.get_rng_state()
    env.reset(seed=7)
    assert torch.equal(torch.random.get_rng_state(), torch_state)
    assert _same(_initial(env), _initial(fresh))


# ------------------------------------------------------------------ observation dtype
def _step_until_done(env: FormationEnv) -> tuple[dict, dict]:
    actions = torch.zeros(env.num_envs, env.num_agents, dtype=torch.long)
    while True:
        obs, _, _, _, info = env.step(actions)
        if info["done"].any():
            return obs, info


def _float_dtypes(obs: Mapping) -> dict[str, torch.dtype]:
    return {k: v.dtype for k, v in obs.items() if v.is_floating_point()}


def test_observation_is_float32_whatever_torch_default_dtype():
    ref = make_env("dense", num_envs=2, seed=3, max_steps=3)
    ref_obs0 = {k: v.clone() for k, v in ref.reset()[0].items()}
    ref_obs, ref_info = _step_until_done(ref)
    observation_module._constants.cache_clear()  # built under the float64 default, not reused from float32
    try:
        torch.set_default_dtype(torch.float64)
        env = make_env("dense", num_envs=2, seed=3, max_steps=3)
        obs0, _ = env.reset()
        obs, info = _step_until_done(env)
    finally:
        torch.set_default_dtype(torch.float32)
        observation_module._constants.cache_clear()
    for o in (obs0, obs, info["final_obs"]):
        assert set(_float_dtypes(o).values()) == {torch.float32}, _float_dtypes(o)
        assert o["own"].numpy().dtype == env.single_observation_space["own"].dtype
    assert _same(obs0, ref_obs0) and _same(obs, ref_obs) and _same(dict(info["final_obs"]), dict(ref_info["final_obs"]))


def test_observe_follows_the_positions_dtype():
    from formation.env.observation import Sensing, observe

    sensing = Sensing(3.0, 6, True, 10.0, 1.0, 1.0)
    kinds = torch.tensor([1, 1, 2, 4, 4, 4, 4])
    gen = torch.Generator().manual_seed(0)
    args = [torch.rand(2, n, 2, generator=gen) * 4 for n in (2, 2, 2, 2, 1, 1)]
    observation_module._constants.cache_clear()
    try:
        torch.set_default_dtype(torch.float64)
        out32 = observe(*args, kinds, sensing)
        out64 = observe(*(a.double() for a in args), kinds, sensing)
    finally:
        torch.set_default_dtype(torch.float32)
        observation_module._constants.cache_clear()
    assert set(_float_dtypes(out32).values()) == {torch.float32}
    assert set(_float_dtypes(out64).values()) == {torch.float64}
    assert _same(out32, observe(*args, kinds, sensing))


# ------------------------------------------------------------------ info of finished worlds
def test_final_obs_is_a_mapping_of_the_finished_rows_only():
    env = make_env("empty", num_envs=3, seed=0, max_steps=5)
    env.reset()
    actions = torch.zeros(3, env.num_agents, dtype=torch.long)
    _, _, _, _, info = env.step(actions)
    assert set(info) == {"reward_terms", "done"}  # nothing finished: no episode, final_obs, final_state
    env.step_count[1] = env.cfg.max_steps - 1  # only world 1 times out on the next step
    _, _, _, truncated, info = env.step(actions)
    assert info["done"].tolist() == [False, True, False] and truncated.tolist() == [False, True, False]
    assert {"episode", "final_obs", "final_state"} <= set(info)
    assert not {"_final_obs", "final_info", "_final_info"} & set(info)  # not gymnasium's SAME_STEP arrays
    rows = info["done"].nonzero().squeeze(-1)
    final = info["final_obs"]
    assert isinstance(final, Mapping) and not isinstance(final, np.ndarray)
    assert set(final) == set(env.single_observation_space.spaces)
    assert all(isinstance(v, torch.Tensor) and v.shape[0] == len(rows) for v in final.values())
    assert torch.equal(info["final_state"]["index"], rows)
    assert all(v.shape[0] == env.num_envs for v in info["episode"].values())  # [B], valid where done


# ------------------------------------------------------------------ docstrings
def test_make_env_docstring_names_every_scenario():
    scenarios = sorted(p.stem for p in (CONF_DIR / "scenario").glob("*.yaml"))
    assert "arena" in scenarios
    missing = [s for s in scenarios if s not in formation.make_env.__doc__]
    assert not missing, f"make_env's docstring omits scenarios {missing}"


def test_pettingzoo_docstring_does_not_deny_the_auto_reset():
    pytest.importorskip("pettingzoo")
    from formation.env import pettingzoo_env

    assert FormationEnv.metadata["autoreset_mode"].name == "SAME_STEP"
    assert "without auto-reset" not in pettingzoo_env.__doc__
    assert "auto-reset" in pettingzoo_env.__doc__


def test_contracts_say_final_obs_is_not_gymnasium_format_and_present_only_when_done():
    text = (Path(__file__).resolve().parents[1] / "docs" / "CONTRACTS.md").read_text()
    section = text.split("## Environment", 1)[1].split("\n## ", 1)[0]
    assert "NOT gymnasium" in section and "final_info" in section
    assert '"episode" in info' in section


def test_a_stopped_agents_heading_keeps_the_sign_of_its_commands_zeros() -> None:
    """docs/CONTRACTS.md: heading is atan2 of the velocity, so a stop action (speed 0) leaves 0 for directions
    0-2 and 7 and +-pi for 3-6 (signed zeros); the shipped policies were trained with it, so it is pinned."""
    import math

    import torch

    from formation import make_env

    env = make_env("empty", num_envs=1)
    obs, _ = env.reset(seed=0)
    assert torch.equal(obs["own"][0, :, 3], torch.zeros(3))  # still at the start: 0
    for direction in range(8):
        obs, *_ = env.step(torch.full((1, 3), direction))  # speed level 0, this direction
        heading = obs["own"][0, :, 3]
        assert torch.equal(obs["own"][0, :, 2], torch.zeros(3))  # still
        expected = math.pi if direction in (3, 4, 5, 6) else 0.0
        assert torch.allclose(heading.abs(), torch.full((3,), expected)), (direction, heading)
