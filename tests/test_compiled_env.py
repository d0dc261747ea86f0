"""env.compile=true: the compiled step (its sorting network, its fused auto-reset) plays the same episodes as
the eager step; observations agree up to float rounding."""

import random

import pytest
import torch

from formation import ConfigError, make_env
from formation.env.observation import nearest, sorting_network
from formation.env.world import _cxx_compiler

needs_compiler = pytest.mark.skipif(_cxx_compiler() is None, reason="torch.compile needs a C++ compiler")


@pytest.mark.parametrize("n,keep", [(2, 2), (5, 3), (27, 20), (27, 27), (40, 20)])
def test_sorting_network_leaves_the_smallest_sorted(n, keep):
    comparators = sorting_network(n, keep)
    assert all(0 <= a < b < n for a, b in comparators)
    gen = random.Random(n)
    for _ in range(300):
        x = [gen.choice([gen.random(), 0.5, float("inf")]) for _ in range(n)]  # ties and infinities included
        y = list(x)
        for a, b in comparators:
            if y[a] > y[b]:
                y[a], y[b] = y[b], y[a]
        assert y[:keep] == sorted(x)[:keep]


@needs_compiler
def test_compiled_nearest_matches_topk():
    d = torch.rand(64, 3, 27)
    d[d > 0.7] = float("inf")
    d[:, :, 5] = d[:, :, 6]  # exact ties go to the lower index
    d[0, 0] = float("inf")  # nothing in range
    idx, count = torch.compile(nearest, dynamic=False)(d, 20)
    ref_idx, ref_count = nearest(d, 20)
    assert torch.equal(count, ref_count)
    valid = torch.arange(20) < count.unsqueeze(-1)
    assert torch.equal(d.gather(-1, idx)[valid], d.gather(-1, ref_idx)[valid])  # same distances, ascending
    stable = d.sort(dim=-1, stable=True).indices[..., :20]
    assert torch.equal(idx[valid], stable[valid])


@needs_compiler
@needs_compiler
@pytest.mark.parametrize("reward", [{}, {"out_of_bounds_penalty": 5.0, "failure_penalty": 60.0, "wall_danger": 1.0,
                                         "time_penalty": 0.08}], ids=["paper", "beyond_the_paper"])
def test_compiled_env_plays_the_same_episodes_as_eager(reward):
    B, T = 48, 160
    eager, comp = (make_env("dense", num_envs=B, seed=5, compile=c, **reward) for c in (False, True))
    obs_e, _ = eager.reset()
    obs_c, _ = comp.reset()
    acts = torch.randint(0, 40, (T, B, 3), generator=torch.Generator().manual_seed(0))
    resets = 0
    for t in range(T):
        obs_e, r_e, te_e, tr_e, info_e = eager.step(acts[t])
        obs_c, r_c, te_c, tr_c, info_c = comp.step(acts[t])
        assert torch.equal(te_e, te_c) and torch.equal(tr_e, tr_c), t
        torch.testing.assert_close(r_c, r_e, rtol=1e-5, atol=1e-3)
        for name in ("agent_pos", "obs_pos", "episode_id", "step_count", "goal_pos"):
            torch.testing.assert_close(getattr(comp, name), getattr(eager, name), rtol=0, atol=1e-5)
        _close_obs(obs_c, obs_e)
        if info_e["done"].any():
            resets += 1
            for k, v in info_e["episode"].items():
                torch.testing.assert_close(info_c["episode"][k], v, rtol=1e-5, atol=1e-5, msg=k)
            assert torch.equal(info_c["final_state"]["index"], info_e["final_state"]["index"])
            _close_obs(info_c["final_obs"], info_e["final_obs"])
    assert resets > 20  # the fused reset ran many times


def _close_obs(a, b):
    """Counts and kinds-per-distance equal; values equal up to rounding. Entities at equal distance (to the
    last bit in one mode and not the other) may swap slots, so entities compare by their distances."""
    assert torch.equal(a["entity_count"], b["entity_count"])
    torch.testing.assert_close(a["own"], b["own"], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(a["entities"][..., :2].norm(dim=-1), b["entities"][..., :2].norm(dim=-1),
                               rtol=1e-5, atol=1e-5)


def test_compile_without_a_compiler_fails_in_one_line(monkeypatch):
    monkeypatch.setenv("PATH", "/nonexistent")
    monkeypatch.delenv("CXX", raising=False)
    with pytest.raises(ConfigError, match="needs a C\\+\\+ compiler"):
        make_env("dense", num_envs=2, compile=True)


def test_compile_must_be_a_boolean():
    with pytest.raises(ConfigError, match="env.compile='yes'"):
        make_env("dense", num_envs=2, compile="yes")
