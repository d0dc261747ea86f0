"""ORCA core against the reference library RVO2 (../shared/oracle/rvo2_public.json, agents only).

The float32 mode performs every operation in IEEE float32 in RVO2's order and reproduces RVO2 to the
bit (except for ties between equidistant neighbours in the 20-agent circles, where RVO2's k-d tree
order differs from index order: at most 2.3e-10). The float64 mode is the default of ``orca_step``;
it matches within 1e-4 everywhere except three agent-steps where linearProgram3 works on nearly
antiparallel lines and RVO2's float32 round-off takes another branch (listed below).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from formation.baselines.orca import OrcaParams, _neighbors, orca_step, orca_velocities

ORACLE = Path(__file__).resolve().parents[2] / "shared" / "oracle" / "rvo2_public.json"
TOL = 1e-4

# (record, step or query id, agent) where float64 leaves RVO2's float32 branch. Query 67 agent 4: RVO2
# returns |v| = 1.42 > max_speed (float32 cancellation in lp3 on a bisector far from the origin); float64
# stays on the speed circle. Circle_8_jitter step 142: 6.7e-4, lp3 on nearly antiparallel lines.
FLOAT64_EXCEPTIONS = {("single_step", 67, 4), ("A_th5_circle_8_jitter", 142, 3),
                      ("A_th5_circle_8_jitter", 142, 4)}


@pytest.fixture(scope="module")
def oracle() -> dict:
    if not ORACLE.is_file():
        pytest.skip(f"RVO2 oracle not found at {ORACLE} (the shared/ folder next to the repository)")
    return json.loads(ORACLE.read_text())


def f32(x) -> np.ndarray:
    """Oracle numbers are float32 values: parse as float32 to get RVO2's exact bits."""
    return np.asarray(x, dtype=np.float32).astype(np.float64)


def step_kwargs(params: dict) -> dict:
    return dict(time_step=params["time_step_float32"], neighbor_dist=params["neighbor_dist"],
                max_neighbors=params["max_neighbors"], time_horizon=params["time_horizon"],
                radius=params["radius"], max_speed=params["max_speed"])


def query_inputs(q: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    agents = q["agents"]
    return (f32([a["position"] for a in agents]), f32([a["velocity"] for a in agents]),
            f32([a["pref_velocity"] for a in agents]))


def replay(scenario: dict, precision: str):
    """Per-step replay: state from steps[k-1], preferred velocities of steps[k]; yields (k, got, want)."""
    steps = scenario["steps"]
    for k in range(1, len(steps)):
        got = orca_step(f32(steps[k - 1]["positions"]), f32(steps[k - 1]["velocities"]),
                        f32(steps[k]["pref_velocities"]), precision=precision,
                        **step_kwargs(scenario["params"]))
        yield k, got, f32(steps[k]["velocities"])


@pytest.mark.parametrize("group", ["single_step", "single_step_overlapping"])
def test_single_step_float32_matches_rvo2(oracle: dict, group: str) -> None:
    for q in oracle[group]:
        got = orca_step(*query_inputs(q), precision="float32", **step_kwargs(q["params"]))
        np.testing.assert_allclose(got[0], f32(q["expected"]["new_velocity"]), atol=TOL, rtol=0,
                                   err_msg=f"{group} {q['id']} ({q['variant']}) agent 0")
        np.testing.assert_allclose(got, f32(q["expected"]["new_velocities_all"]), atol=TOL, rtol=0,
                                   err_msg=f"{group} {q['id']} ({q['variant']})")


@pytest.mark.parametrize("group", ["single_step", "single_step_overlapping"])
def test_single_step_neighbors_match_rvo2(oracle: dict, group: str) -> None:
    for q in oracle[group]:
        pos = query_inputs(q)[0].astype(np.float32)
        p = q["params"]
        range_sq = np.float32(p["neighbor_dist"]) * np.float32(p["neighbor_dist"])
        assert _neighbors(pos, 0, range_sq, p["max_neighbors"]) == q["expected"]["agent0_neighbors"], q["id"]


def test_scenarios_float32_replay_matches_rvo2(oracle: dict) -> None:
    scenarios = [s for s in oracle["scenarios"] if s["set"] == "A"]
    assert len(scenarios) == 16
    for s in scenarios:
        for k, got, want in replay(s, "float32"):
            np.testing.assert_allclose(got, want, atol=TOL, rtol=0, err_msg=f"{s['name']} step {k}")


def test_float64_matches_rvo2_except_listed_branch_flips(oracle: dict) -> None:
    off: set[tuple[str, int, int]] = set()
    for group in ("single_step", "single_step_overlapping"):
        for q in oracle[group]:
            got = orca_step(*query_inputs(q), **step_kwargs(q["params"]))
            err = np.abs(got - f32(q["expected"]["new_velocities_all"])).max(1)
            off |= {(group, q["id"], int(a)) for a in np.nonzero(err > TOL)[0]}
    for s in oracle["scenarios"]:
        for k, got, want in replay(s, "float64"):
            err = np.abs(got - want).max(1)
            assert err.max() < 1e-3, (s["name"], k)
            off |= {(s["name"], k, int(a)) for a in np.nonzero(err > TOL)[0]}
    assert off <= FLOAT64_EXCEPTIONS, off - FLOAT64_EXCEPTIONS


def test_batched_torch_orca_matches_on_oracle_queries(oracle: dict) -> None:
    """The environment's batched ORCA on the same single-step queries (agents only, float64)."""
    for q in oracle["single_step"] + oracle["single_step_overlapping"]:
        pos, vel, pref = query_inputs(q)
        p = q["params"]
        n = len(pos)
        params = OrcaParams(time_step=p["time_step_float32"], neighbor_dist=p["neighbor_dist"],
                            max_neighbors=p["max_neighbors"], time_horizon=p["time_horizon"],
                            radius=p["radius"], max_speed=p["max_speed"])
        rel = torch.tensor(pos[None, :, :] - pos[:, None, :])  # rel[i, j] = p_j - p_i
        other = torch.tensor(vel)[None].expand(n, n, 2)
        kind = 1 - torch.eye(n, dtype=torch.long)  # every other agent; self is padding
        got = orca_velocities(torch.tensor(vel), torch.tensor(pref), rel, other, kind, params).numpy()
        want = orca_step(pos, vel, pref, **step_kwargs(p))
        np.testing.assert_allclose(got, want, atol=1e-6, rtol=0, err_msg=f"query {q['id']}")
