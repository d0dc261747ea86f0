"""Known answers and invariances of the formation error, the consensus velocity and the reward shapes."""

import math

import pytest
import torch

from formation.env.geometry import (
    consensus_velocity,
    danger_penalty,
    distance_error,
    formation_error,
    normalized_laplacian,
    pair_penalty,
    regular_polygon_offsets,
)

TRI = regular_polygon_offsets(3, 2.0)
L_DES = normalized_laplacian(TRI)


def rot(theta: float) -> torch.Tensor:
    c, s = math.cos(theta), math.sin(theta)
    return torch.tensor([[c, -s], [s, c]], dtype=torch.float64)


def test_triangle_offsets_have_two_metre_sides_and_agent0_forward():
    d = (TRI[:, None] - TRI[None]).norm(dim=-1)
    assert torch.allclose(d[~torch.eye(3, dtype=torch.bool)], torch.full((6,), 2.0, dtype=torch.float64))
    assert TRI[0, 1].abs() < 1e-12 and TRI[0, 0] > 0
    assert torch.allclose(TRI.mean(0), torch.zeros(2, dtype=torch.float64), atol=1e-12)


def test_formation_error_zero_for_desired_shape():
    assert formation_error(TRI, L_DES).item() == pytest.approx(0.0, abs=1e-12)


def test_formation_error_hand_computed_right_triangle():
    # w01 = 1, w02 = 1, w12 = 2; D = diag(2, 3, 3): off-diagonals -1/sqrt(6), -1/sqrt(6), -2/3 vs -1/2.
    p = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
    expected = 4 * (0.5 - 1 / math.sqrt(6)) ** 2 + 2 * (2 / 3 - 0.5) ** 2
    assert formation_error(p, L_DES).item() == pytest.approx(expected, rel=1e-12)
    assert expected == pytest.approx(0.08923, abs=1e-5)


@pytest.mark.parametrize("theta", [0.3, 1.7, -2.9])
@pytest.mark.parametrize("scale", [0.2, 1.0, 7.5])
def test_formation_error_invariances(theta, scale):
    gen = torch.Generator().manual_seed(0)
    p = torch.randn(4, 3, 2, generator=gen, dtype=torch.float64) * 2
    base = formation_error(p, L_DES)
    moved = scale * p @ rot(theta).T + torch.tensor([3.0, -4.0], dtype=torch.float64)
    mirrored = p * torch.tensor([1.0, -1.0], dtype=torch.float64)
    assert torch.allclose(formation_error(moved, L_DES), base, atol=1e-10)
    assert torch.allclose(formation_error(mirrored, L_DES), base, atol=1e-10)


def test_formation_error_grows_with_distortion():
    errs = []
    for shift in (0.0, 0.1, 0.2, 0.5, 1.0):
        p = TRI.clone()
        p[0, 0] += shift
        errs.append(formation_error(p, L_DES).item())
    assert errs[0] < 1e-12 and all(b > a for a, b in zip(errs, errs[1:], strict=False))
    # SPEC 12: a vertex displaced by 0.2 m gives f ~ 0.005-0.006, by 0.5 m 0.027-0.046.
    assert 0.003 < errs[2] < 0.008 and 0.02 < errs[3] < 0.05


def test_pentagon_error_zero_and_invariant():
    pent = regular_polygon_offsets(5, 2.0)
    l5 = normalized_laplacian(pent)
    assert formation_error(pent, l5).item() == pytest.approx(0.0, abs=1e-12)
    assert formation_error(3 * pent @ rot(1.0).T, l5).item() == pytest.approx(0.0, abs=1e-10)


def test_distance_error_metres():
    p = TRI.clone()
    p[0, 0] += 1.0  # changes the two edges at agent 0
    d01 = (p[0] - p[1]).norm().item()
    expected = 2 * abs(d01 - 2.0) / 3
    assert distance_error(p, TRI).item() == pytest.approx(expected, rel=1e-9)


def test_consensus_velocity_restores_shape():
    assert consensus_velocity(TRI + 5.0, TRI, 0.5, 1.0).abs().max() < 1e-12  # translation is free
    p = TRI.clone()
    p[1] += torch.tensor([0.4, 0.0], dtype=torch.float64)
    v = consensus_velocity(p, TRI, 0.5, 10.0)
    # Hand value: e = p - d, v_i = -k N (e_i - mean e): agent 1 gets -0.5*3*(0.4 - 0.4/3) = -0.4 in x.
    assert v[1, 0].item() == pytest.approx(-0.4) and v[1, 1].item() == pytest.approx(0.0)
    assert torch.allclose(v.sum(0), torch.zeros(2, dtype=torch.float64), atol=1e-12)
    # Clipped to the maximum speed, direction kept.
    p[1] += torch.tensor([10.0, 0.0], dtype=torch.float64)
    assert consensus_velocity(p, TRI, 0.5, 1.0).norm(dim=-1).max().item() <= 1.0 + 1e-9


def test_danger_penalty_shape():
    delta, b, c, cap = 0.5, 0.5, 0.5, 2.5
    g = torch.linspace(0.001, 0.5, 200, dtype=torch.float64)
    r = danger_penalty(g, delta, b, c, cap)
    assert r[-1].item() == pytest.approx(0.0, abs=1e-12)  # zero at the danger boundary
    assert r.max().item() == pytest.approx(cap)  # capped at r_collision / 2
    assert (r[1:] <= r[:-1] + 1e-12).all()  # monotone: closer is worse
    assert danger_penalty(torch.tensor([0.6, 3.0], dtype=torch.float64), delta, b, c, cap).abs().max() == 0
    mid = 0.25
    expected = b * (1 / math.expm1(mid / c) - 1 / math.expm1(delta / c))
    assert danger_penalty(torch.tensor([mid], dtype=torch.float64), delta, b, c, cap).item() == pytest.approx(expected)


def test_pair_penalty_collision_and_danger():
    g = torch.tensor([-0.1, 0.0001, 0.3, 1.0], dtype=torch.float64)
    r = pair_penalty(g, 5.0, 0.5, 0.5, 0.5)
    assert r[0].item() == 5.0 and r[1].item() == pytest.approx(2.5) and 0 < r[2].item() < 2.5 and r[3].item() == 0
