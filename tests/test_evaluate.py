"""The evaluation protocol on hand-made episodes: known outcomes, times and errors; Wilson interval;
determinism (same seed, any num_envs)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import torch
from scipy.stats import binomtest

from formation import load_env_config, make_env
from formation.baselines.straight import StraightPolicy
from formation.env import FormationEnv
from formation.evaluate import evaluate, summarize, wilson_interval, write_results
from formation.policies.base import Policy

EMPTY = load_env_config("empty")
SPARSE = load_env_config("sparse")
Z95 = 1.959963984540054  # two-sided 95 % normal quantile


# --------------------------------------------------------------------------------------- fake policies
class Dash(Policy):
    """Full speed straight at the own slot, never overshooting: 12 m take ceil((12 - 0.25) / 0.1) steps."""

    name = "dash"

    def act(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        g = obs["own"][..., 0:2]
        dist = g.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        return g / dist * (dist / EMPTY.dt).clamp(max=EMPTY.max_speed)


class Still(Policy):
    name = "still"

    def act(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        return torch.zeros(*obs["own"].shape[:2], 2)


class East(Policy):
    """Everybody drives +x at full speed, into the +9.5 m bound."""

    name = "east"

    def act(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        v = torch.zeros(*obs["own"].shape[:2], 2)
        v[..., 0] = 1.0
        return v


class Squeeze(Policy):
    """Agents 0 and 1 drive at each other at SPEED each, agent 2 stands: an agent-agent collision."""

    name = "squeeze"
    SPEED = 0.75

    def __init__(self, env: FormationEnv):
        self.env = env

    def act(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        p = self.env.agent_pos
        u = p[:, 1] - p[:, 0]
        u = u / u.norm(dim=-1, keepdim=True)
        v = torch.zeros_like(p)
        v[:, 0], v[:, 1] = self.SPEED * u, -self.SPEED * u
        return v


# ---------------------------------------------------------------------------------- known episodes
def test_dash_to_goal_in_empty_world_succeeds_at_known_time():
    res = evaluate(Dash(), EMPTY, episodes=6, seed=0, num_envs=4, progress=False)
    df = res.episodes
    assert list(df.index) == list(range(6))
    assert df["success"].all() and not df["collision"].any() and not df["timeout"].any()
    # |G - S| = 12 m at 0.1 m per step; the goal tolerance 0.25 m is met after step 118 (0.2 m left).
    steps = math.ceil((EMPTY.goal_distance - EMPTY.goal_tolerance) / (EMPTY.max_speed * EMPTY.dt))
    assert steps == 118
    assert df["time_s"].to_numpy() == pytest.approx(steps * EMPTY.dt, abs=1e-5)
    assert df["path_length_m"].to_numpy() == pytest.approx(steps * EMPTY.max_speed * EMPTY.dt, abs=1e-4)
    assert df["formation_error"].max() < 1e-9  # rigid translation keeps the shape exactly
    assert df["distance_error_m"].max() < 1e-4
    # Constant 2 m sides, radius 0.5: the smallest body gap is 1 m throughout, no obstacles.
    assert df["min_separation_m"].to_numpy() == pytest.approx(1.0, abs=1e-4)
    s = summarize(df, "dash", "empty", 0)
    assert s["success_rate"] == 1.0 and s["collision_rate"] == 0.0 and s["timeout_rate"] == 0.0
    assert s["mean_time_s"] == pytest.approx(11.8, abs=1e-5)
    assert s["success_ci95"] == pytest.approx(list(wilson_interval(6, 6)))
    assert s["failure_causes"] == {"collision_agent": 0, "collision_dynamic": 0, "collision_static": 0,
                                   "out_of_bounds": 0, "timeout": 0}


def test_straight_baseline_time_in_empty_world():
    # Full speed for 11 m (110 steps), then v = g inside 1 m: the gap shrinks by 0.9 per step and needs
    # 14 more steps to drop under 0.25 m (0.9^13 = 0.254, 0.9^14 = 0.229): 124 steps, 12.4 s.
    assert 0.9 ** 13 > 0.25 > 0.9 ** 14
    res = evaluate(StraightPolicy(EMPTY.max_speed), EMPTY, episodes=3, seed=5, progress=False)
    assert res.episodes["success"].all()
    assert res.episodes["time_s"].to_numpy() == pytest.approx(12.4, abs=1e-5)
    assert res.episodes["path_length_m"].to_numpy() == pytest.approx(11 + 1 - 0.9 ** 14, abs=1e-4)


def test_standing_still_times_out():
    res = evaluate(Still(), EMPTY, episodes=4, seed=0, progress=False)
    df = res.episodes
    assert df["timeout"].all() and not df["success"].any() and not df["collision"].any()
    assert (df["cause"] == "timeout").all()
    assert df["time_s"].isna().all()  # time to goal: successes only
    assert (df["path_length_m"] == 0).all()
    s = summarize(df, "still", "empty", 0)
    assert s["success_rate"] == 0.0 and s["timeout_rate"] == 1.0 and s["mean_time_s"] is None
    assert s["failure_causes"]["timeout"] == 4
    assert s["success_ci95"][0] == 0.0
    assert s["success_ci95"][1] == pytest.approx(Z95 ** 2 / (4 + Z95 ** 2))  # Wilson upper bound at k = 0


def test_driving_east_leaves_the_field():
    s = summarize(evaluate(East(), EMPTY, episodes=4, seed=0, progress=False).episodes, "east", "empty", 0)
    assert s["out_of_bounds_rate"] == 1.0 and s["collision_rate"] == 0.0 and s["success_rate"] == 0.0
    assert s["failure_causes"]["out_of_bounds"] == 4


def test_edge_mask_keeps_an_eastbound_learned_policy_on_the_field():
    """method=ours_edge end to end: a learned actor that always wants full speed east leaves the field
    without the mask and never with it (its agents stop at the wall, where those behind run into them)."""
    from hydra import compose, initialize_config_dir

    from formation.methods import make_method
    from formation.policies.learned import LearnedPolicy

    conf = str(Path(__file__).resolve().parents[1] / "conf")
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        cfg = compose("config", overrides=["method=ours_edge", "scenario=empty"])
    policy = make_method(cfg, EMPTY)
    assert policy.name == "ours_edge" and policy.edge_mask is not None and policy.edge_mask.margin == 0.2
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        for name in ("ours", "mappo"):  # the paper's methods are untouched
            assert make_method(compose("config", overrides=[f"method={name}"]), EMPTY).edge_mask is None
        blind = compose("config", overrides=["method=ours_edge", "env.sense_walls=false"])
    with pytest.raises(ValueError, match="sense_walls"):
        make_method(blind, dataclasses.replace(EMPTY, sense_walls=False))
    actor = policy.actor
    actor.frame = "world"  # world-frame logits: action 32 is 1 m/s along +x
    last = actor.mlp[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(-10.0)
        last.bias[32] = 10.0
    plain = summarize(evaluate(LearnedPolicy(actor), EMPTY, episodes=4, seed=0, progress=False).episodes,
                      "east", "empty", 0)
    assert plain["out_of_bounds_rate"] == 1.0
    masked = summarize(evaluate(policy, EMPTY, episodes=4, seed=0, progress=False).episodes, "east", "empty", 0)
    assert masked["out_of_bounds_rate"] == 0.0 and masked["success_rate"] == 0.0
    assert masked["failure_causes"]["collision_agent"] + masked["failure_causes"]["timeout"] == 4


def _laplacian(p: np.ndarray) -> np.ndarray:
    """SPEC 2's normalised Laplacian with weights |p_i - p_j|^2, written out in numpy."""
    w = ((p[:, None] - p[None]) ** 2).sum(-1)
    d = w.sum(1)
    return np.eye(len(p)) - w / np.sqrt(np.outer(d, d))


def test_squeeze_collision_metrics_by_hand(tmp_path: Path):
    episodes = 3
    env = make_env("empty", num_envs=episodes, seed=0)
    res = evaluate(Squeeze(env), env.cfg, episodes=episodes, seed=0, num_envs=episodes, record=1,
                   progress=False, env=env)
    df = res.episodes
    # Centres 2 m apart close at 0.15 m per step; the bodies (1 m) overlap first after step 7 (0.95 m).
    k = np.arange(1, 8)
    d01 = 2.0 - 2 * Squeeze.SPEED * EMPTY.dt * k
    assert d01[5] > 1.0 > d01[6]
    assert (df["cause"] == "collision_agent").all() and df["collision"].all() and not df["success"].any()
    # Agent 2 stands at height sqrt(3) over the midpoint of 0-1.
    d02 = np.sqrt(3.0 + (d01 / 2) ** 2)
    derr = np.mean((2 - d01 + 2 * (2 - d02)) / 3)  # mean |d_ij - 2| over the 3 pairs, then over steps
    assert derr > 0.1
    assert df["distance_error_m"].to_numpy() == pytest.approx(derr, rel=1e-4)
    assert df["path_length_m"].to_numpy() == pytest.approx(7 * 2 * Squeeze.SPEED * EMPTY.dt / 3, rel=1e-5)
    assert df["min_separation_m"].to_numpy() == pytest.approx(d01[-1] - 2 * EMPTY.agent_radius, abs=1e-5)
    # Formation error: mean over the 7 steps of ||L(p_k) - L(p_des)||_F^2, in a frame of our own.
    des = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, math.sqrt(3.0)]])
    f = [((_laplacian(np.array([[-d / 2, 0], [d / 2, 0], [0, math.sqrt(3.0)]])) - _laplacian(des)) ** 2).sum()
         for d in d01]
    assert df["formation_error"].to_numpy() == pytest.approx(np.mean(f), rel=1e-4)

    summary = write_results(res, tmp_path, "squeeze", "empty", 0, env.cfg, figure=False)
    assert summary["failure_causes"]["collision_agent"] == episodes and summary["mean_time_s"] is None
    csv = pd.read_csv(tmp_path / "episodes.csv", index_col="episode")
    assert csv["time_s"].isna().all() and (csv["cause"] == "collision_agent").all()
    with np.load(tmp_path / "episodes" / "squeeze_empty_seed0_ep0000.npz", allow_pickle=False) as z:
        assert z["agent_pos"].shape == (8, 3, 2)  # initial state + 7 steps
        meta = json.loads(str(z["meta"]))
    assert meta["outcome"] == "collision_agent" and meta["time_s"] == pytest.approx(0.7, abs=1e-5)
    assert meta["collision"]["step"] == 7 and meta["collision"]["other_kind"] == "agent"
    assert {meta["collision"]["agent"], meta["collision"]["other"]} == {0, 1}


def test_summary_of_a_hand_made_table():
    df = pd.DataFrame({
        "success": [True, True, False, True, False],
        "collision": [False, False, True, False, False],
        "timeout": [False, False, False, False, True],
        "out_of_bounds": [False, False, True, False, False],  # the collision's step also left the field
        "time_s": [10.0, 12.0, math.nan, 14.0, math.nan],
        "formation_error": [0.1, 0.2, 0.3, 0.4, 0.5],
        "distance_error_m": [0.0, 0.1, 0.2, 0.3, 0.4],
        "path_length_m": [12.0] * 5,
        "min_separation_m": [0.5, 0.3, -0.1, 0.2, 0.9],
        "cause": ["success", "success", "collision_dynamic", "success", "timeout"],
    })
    s = summarize(df, "m", "s", 3)
    assert s["success_rate"] == 0.6 and s["collision_rate"] == 0.2 and s["timeout_rate"] == 0.2
    assert s["out_of_bounds_rate"] == 0.0  # one outcome per episode, by the event priority: the rates add up to 1
    assert s["mean_time_s"] == pytest.approx(12.0)
    assert s["formation_error"] == pytest.approx(0.3) and s["distance_error_m"] == pytest.approx(0.2)
    assert s["min_separation_m"] == pytest.approx(-0.1)
    assert s["failure_causes"] == {"collision_agent": 0, "collision_dynamic": 1, "collision_static": 0,
                                   "out_of_bounds": 0, "timeout": 1}
    assert s["success_ci95"] == pytest.approx(list(wilson_interval(3, 5)))


# ------------------------------------------------------------------------------------ Wilson interval
def _wilson_by_hand(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return centre - half, centre + half


@pytest.mark.parametrize(("k", "n"), [(0, 10), (7, 10), (10, 10), (97, 100), (53, 100), (1, 1), (0, 5)])
def test_wilson_interval_matches_formula_and_scipy(k: int, n: int):
    lo, hi = wilson_interval(k, n)
    assert (lo, hi) == pytest.approx(_wilson_by_hand(k, n), abs=1e-12)
    ci = binomtest(k, n).proportion_ci(0.95, method="wilson")
    assert (lo, hi) == pytest.approx((ci.low, ci.high), abs=1e-12)
    assert 0.0 <= lo <= k / n <= hi <= 1.0


def test_wilson_interval_known_values():
    # Four-decimal values as tabulated for the Wilson score interval (z = 1.96).
    assert wilson_interval(7, 10) == pytest.approx((0.3968, 0.8922), abs=5e-5)
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=5e-5)
    assert wilson_interval(97, 100) == pytest.approx((0.9155, 0.9897), abs=5e-5)
    assert wilson_interval(0, 0) == (0.0, 1.0)


# -------------------------------------------------------------------------------------- determinism
def _write(tmp: Path, seed: int, num_envs: int, episodes: int = 12, record: int = 2) -> dict:
    res = evaluate(StraightPolicy(SPARSE.max_speed), SPARSE, episodes=episodes, seed=seed, num_envs=num_envs,
                   record=record, progress=False)
    write_results(res, tmp, "straight", "sparse", seed, SPARSE, figure=False)
    return json.loads((tmp / "results.json").read_text())


def _recordings(folder: Path) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for p in sorted((folder / "episodes").glob("*.npz")):
        with np.load(p, allow_pickle=False) as z:
            out[p.name] = {k: z[k] for k in z.files}
    return out


def _assert_same_recordings(a: Path, b: Path) -> None:
    ra, rb = _recordings(a), _recordings(b)
    assert ra.keys() == rb.keys() and len(ra) == 2
    for name in ra:
        assert ra[name].keys() == rb[name].keys()
        for key in ra[name]:
            np.testing.assert_array_equal(ra[name][key], rb[name][key], err_msg=f"{name}:{key}")


def test_same_seed_same_results(tmp_path: Path):
    a = _write(tmp_path / "a", seed=3, num_envs=5)
    b = _write(tmp_path / "b", seed=3, num_envs=5)
    assert "wall_time_s" in a
    a.pop("wall_time_s"), b.pop("wall_time_s"), a.pop("finished_at"), b.pop("finished_at")
    assert a == b
    assert (tmp_path / "a" / "episodes.csv").read_bytes() == (tmp_path / "b" / "episodes.csv").read_bytes()
    _assert_same_recordings(tmp_path / "a", tmp_path / "b")
    # ... and another seed gives other episodes.
    _write(tmp_path / "c", seed=4, num_envs=5)
    assert (tmp_path / "a" / "episodes.csv").read_bytes() != (tmp_path / "c" / "episodes.csv").read_bytes()


def test_results_do_not_depend_on_num_envs(tmp_path: Path):
    # 20 episodes of sparse end at different steps, so 7 worlds hand out episode ids in another order
    # than 20 (100 is capped at the episode count) do: the per-episode table must not notice.
    _write(tmp_path / "n7", seed=0, num_envs=7, episodes=20)
    _write(tmp_path / "n100", seed=0, num_envs=100, episodes=20)
    csv7 = (tmp_path / "n7" / "episodes.csv").read_bytes()
    assert csv7 == (tmp_path / "n100" / "episodes.csv").read_bytes()
    assert pd.read_csv(tmp_path / "n7" / "episodes.csv")["time_s"].isna().all()  # straight hits everything
    _assert_same_recordings(tmp_path / "n7", tmp_path / "n100")


def test_bad_episode_count():
    with pytest.raises(ValueError, match="eval.episodes=0"):
        evaluate(Still(), EMPTY, episodes=0, progress=False)


def test_shield_keeps_a_goal_seeking_learned_policy_off_the_obstacles():
    """method=ours_shield end to end: a learned actor that always wants full speed towards its goal runs into
    an obstacle in every sparse episode without the shield; with it, never into a static one (it stops behind
    them instead) and at most once into a moving one."""
    from hydra import compose, initialize_config_dir

    from formation.methods import env_for_method, make_method
    from formation.policies.learned import LearnedPolicy

    conf = str(Path(__file__).resolve().parents[1] / "conf")
    sparse = make_env("sparse", num_envs=1).cfg
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        policy = make_method(compose("config", overrides=["method=ours_shield", "scenario=sparse"]), sparse)
        for name in ("ours", "ours_edge", "mappo"):
            assert make_method(compose("config", overrides=[f"method={name}"]), sparse).shield is None
        ablation = make_method(compose("config", overrides=["method=mappo_shield"]), sparse)
    assert policy.name == "ours_shield" and policy.edge_mask is not None
    assert (policy.shield.horizon, policy.shield.margin) == (0.5, 0.1)
    assert ablation.shield is not None and ablation.edge_mask is not None and ablation.actor.encoder_kind == "nearest"
    last = policy.actor.mlp[-1]
    with torch.no_grad():  # goal-frame action 32: 1 m/s towards the goal's octant
        last.weight.zero_()
        last.bias.fill_(-10.0)
        last.bias[32] = 10.0
    env_cfg = env_for_method(policy, sparse)
    plain = summarize(evaluate(LearnedPolicy(policy.actor), env_cfg, episodes=20, seed=0, progress=False).episodes,
                      "goal", "sparse", 0)
    assert plain["collision_rate"] == 1.0
    shielded = summarize(evaluate(policy, env_cfg, episodes=20, seed=0, progress=False).episodes, "goal", "sparse", 0)
    assert shielded["failure_causes"]["collision_static"] == 0 and shielded["failure_causes"]["collision_dynamic"] <= 1


def test_a_sampling_policy_repeats_with_the_seed() -> None:
    """eval.greedy=false: the draws come from a generator seeded with the episodes' seed, so the same evaluation
    gives the same episodes again (it gave other ones on every run before)."""
    from formation.methods import env_for_method
    from formation.policies.learned import REPO_ROOT, load_learned_policy

    path = REPO_ROOT / "formation/policies/shipped/ours.pt"
    runs = {}
    for name, greedy, seed in (("a", False, 0), ("b", False, 0), ("greedy", True, 0)):
        policy = load_learned_policy(path, greedy=greedy)
        env_cfg = env_for_method(policy, SPARSE)
        runs[name] = evaluate(policy, env_cfg, episodes=3, seed=seed, num_envs=3, progress=False).episodes
    cols = ["time_s", "formation_error", "path_length_m"]
    pd.testing.assert_frame_equal(runs["a"], runs["b"])
    assert not runs["a"][cols].equals(runs["greedy"][cols])  # it does sample


# -- one folder, one run: what the files say (session 32's audit) --
def _run_into(folder: Path, record: int, figure: bool = True) -> dict:
    res = evaluate(StraightPolicy(SPARSE.max_speed), SPARSE, episodes=6, seed=0, num_envs=6, record=record,
                   progress=False)
    return write_results(res, folder, "straight", "sparse", 0, SPARSE, figure=figure)


def test_a_rerun_into_the_same_folder_leaves_none_of_the_earlier_runs_recordings(tmp_path: Path) -> None:
    _run_into(tmp_path, record=4)
    assert len(list((tmp_path / "episodes").glob("*.npz"))) == 4 and (tmp_path / "trajectory.png").is_file()
    _run_into(tmp_path, record=2, figure=False)
    # the viewer shows every .npz of the folder: the first run's episodes 2 and 3 are not this run's
    assert sorted(p.name for p in (tmp_path / "episodes").glob("*.npz")) == [
        "straight_sparse_seed0_ep0000.npz", "straight_sparse_seed0_ep0001.npz"]
    assert not (tmp_path / "trajectory.png").exists()


def test_results_json_is_written_last(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A run that stops while it writes (a kill, a full disk) leaves no results.json that looks complete."""
    _run_into(tmp_path, record=2)
    import dashboards.recording as recording

    def fail(*args: Any, **kwargs: Any) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(recording, "write_recording", fail)
    with pytest.raises(OSError, match="disk full"):
        _run_into(tmp_path, record=2)
    assert not (tmp_path / "results.json").exists()
    assert not list(tmp_path.glob(".*tmp*"))


class BothEvents(FormationEnv):
    """The env, with every collision that ends an episode also leaving the field in that step (both events)."""

    def step(self, actions):  # noqa: ANN001, ANN201
        out = super().step(actions)
        info = out[-1]
        if "episode" in info:
            ep = info["episode"]
            ep["out_of_bounds"] = ep["out_of_bounds"] | ep["collision"]
        return out


def test_the_episode_flags_count_each_episode_once() -> None:
    dense = load_env_config("dense")
    env = BothEvents(dense, num_envs=8, seed=0)
    df = evaluate(StraightPolicy(dense.max_speed), dense, episodes=8, seed=0, num_envs=8, env=env,
                  progress=False).episodes
    assert df["collision"].any()  # straight runs into the obstacles
    flags = df[["success", "collision", "timeout", "out_of_bounds"]].astype(int)
    assert (flags.sum(axis=1) == 1).all()  # one outcome per episode, as results.json's rates count them
    s = summarize(df, "straight", "dense", 0)
    assert df["out_of_bounds"].mean() == s["out_of_bounds_rate"]
    assert df["collision"].mean() == s["collision_rate"]


def test_results_json_names_the_weights_it_evaluated(tmp_path: Path) -> None:
    """last.pt is rewritten while a run trains on: results.json keeps which iteration, and which bytes, it read."""
    import shutil

    from formation.policies.learned import load_learned_policy

    ckpt = tmp_path / "last.pt"
    shutil.copy(Path(__file__).resolve().parents[1] / "formation/policies/shipped/ours.pt", ckpt)
    policy = load_learned_policy(ckpt)
    assert policy.checkpoint_sha256 == hashlib.sha256(ckpt.read_bytes()).hexdigest()
    assert policy.checkpoint_iteration == int(torch.load(ckpt, weights_only=True)["iteration"])


def test_episodes_csv_reads_back_as_written(tmp_path: Path) -> None:
    _run_into(tmp_path, record=0, figure=False)
    df = pd.read_csv(tmp_path / "episodes.csv")
    assert list(df.columns[:5]) == ["episode", "success", "collision", "timeout", "out_of_bounds"]
    assert df["success"].dtype == bool and list(df["episode"]) == list(range(6))
