"""Tests for formation.robot: Mecanum kinematics (SPEC 11) and the PID wheel-speed loop (issue 7)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
import yaml

from formation.robot import (
    DEFAULT_CONFIG,
    MecanumDynamics,
    body_velocity,
    robot_config,
    wheel_speeds,
    wheel_step_response,
)

torch.set_num_threads(1)

# H != W so that a formula using only H or only W would fail the rotation cases.
H, W = 0.12, 0.10
L = H + W  # 0.22 m, the lever arm of omega


# --------------------------------------------------------------------------------------
# Kinematics, hand-computed from SPEC 11
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("vx", "vy", "omega", "expected"),
    [
        (1.0, 0.0, 0.0, (1.0, 1.0, 1.0, 1.0)),  # pure forward: all wheels roll forward
        (0.0, 0.5, 0.0, (-0.5, 0.5, 0.5, -0.5)),  # pure sideways: A and D backwards
        (0.0, 0.0, 2.0, (-0.44, 0.44, -0.44, 0.44)),  # pure rotation: omega (H + W) = 0.44
        (1.0, 0.5, 1.0, (0.28, 1.72, 1.28, 0.72)),  # combined: 1 -+ 0.5 -+ 0.22
    ],
)
def test_wheel_speeds_hand_computed(
    vx: float, vy: float, omega: float, expected: tuple[float, float, float, float]
) -> None:
    got = wheel_speeds(vx, vy, omega, H, W)
    assert len(got) == 4
    for g, e in zip(got, expected, strict=True):
        assert g == pytest.approx(e, abs=1e-12)
    # And the inverse recovers the body velocity exactly from these hand-computed speeds.
    assert body_velocity(*expected, H, W) == pytest.approx((vx, vy, omega), abs=1e-12)


def test_kinematics_batched_tensors_roundtrip() -> None:
    g = torch.Generator().manual_seed(0)
    vx, vy, om = (torch.randn(7, 3, 5, generator=g, dtype=torch.float64) for _ in range(3))
    wheels = wheel_speeds(vx, vy, om, H, W)
    assert all(w.shape == (7, 3, 5) for w in wheels)
    bx, by, bo = body_velocity(*wheels, H, W)
    torch.testing.assert_close(bx, vx)
    torch.testing.assert_close(by, vy)
    torch.testing.assert_close(bo, om)


def test_kinematics_broadcast_per_robot_geometry() -> None:
    """Chassis dimensions may themselves be tensors (e.g. per-robot geometry randomisation)."""
    half_len = torch.tensor([0.1, 0.2])
    va, vb, vc, vd = wheel_speeds(torch.zeros(2), torch.zeros(2), torch.ones(2), half_len, 0.1)
    torch.testing.assert_close(vb, torch.tensor([0.2, 0.3]))
    _, _, om = body_velocity(va, vb, vc, vd, half_len, 0.1)
    torch.testing.assert_close(om, torch.ones(2))


def test_body_velocity_is_least_squares_for_inconsistent_speeds() -> None:
    """For speeds no body motion explains, the residual must be orthogonal to the wheel-speed map."""
    g = torch.Generator().manual_seed(1)
    w = torch.randn(100, 4, generator=g, dtype=torch.float64)
    body = torch.stack(body_velocity(*w.unbind(-1), H, W), -1)
    fitted = torch.stack(wheel_speeds(*body.unbind(-1), H, W), -1)
    residual = w - fitted
    jac = torch.tensor(
        [[1.0, -1.0, -L], [1.0, 1.0, L], [1.0, 1.0, -L], [1.0, -1.0, L]], dtype=torch.float64
    )  # rows A..D, columns vx, vy, omega
    torch.testing.assert_close(residual @ jac, torch.zeros(100, 3, dtype=torch.float64))
    lstsq = torch.linalg.lstsq(jac, w.T).solution.T
    torch.testing.assert_close(body, lstsq)


# --------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------
def test_yaml_matches_defaults() -> None:
    path = Path(__file__).resolve().parents[1] / "conf" / "robot" / "mecanum.yaml"
    assert yaml.safe_load(path.read_text()) == DEFAULT_CONFIG


def test_unknown_config_key_rejected() -> None:
    with pytest.raises(KeyError, match="Kp"):
        robot_config({"Kp": 1.0})
    assert robot_config({"K_p": 0.01})["K_p"] == 0.01


# --------------------------------------------------------------------------------------
# PID wheel-speed loop
# --------------------------------------------------------------------------------------
STEPS = [(0.0, 0.25), (0.0, 0.5), (0.0, 1.0), (0.0, math.sqrt(2)), (1.0, -0.5), (-math.sqrt(2), math.sqrt(2))]


@pytest.mark.parametrize(("initial", "target"), STEPS)
def test_pid_step_steady_state_within_2_percent(initial: float, target: float) -> None:
    """Issue 7: with the default gains the wheel tracks a step to within 2 % in steady state."""
    # Exact encoder (no quantisation): the speed itself stays inside the 2 % band.
    exact = wheel_step_response(target, 0.5, {"quantize_encoder": False}, initial=initial)
    assert exact["max_tail_deviation"] <= 0.02 * abs(target)
    assert exact["steady_state_error"] <= 0.02
    # Every step up to a full reversal enters the 2 % band inside one 0.1 s decision period.
    assert exact["settling_time_s"] < 0.1
    assert exact["overshoot"] < 0.03
    # Default (integer counts): the mean stays within 2 %; the instantaneous speed jitters by
    # about one count (0.0195 m/s at 100 Hz) filtered by the motor.
    quant = wheel_step_response(target, 0.5, initial=initial)
    assert quant["steady_state_error"] <= 0.02
    assert quant["max_tail_deviation"] <= 0.015


def test_pid_linear_step_is_fast() -> None:
    """Documented response in the linear range (conf/robot/mecanum.yaml): settles in about 25 ms."""
    r = wheel_step_response(0.5, 0.3, {"quantize_encoder": False})
    assert r["rise_time_s"] < 0.03
    assert r["settling_time_s"] < 0.05


def test_saturation_respected() -> None:
    """A command beyond what full duty can reach settles at motor_gain * saturation, not beyond."""
    r = wheel_step_response(3.0, 1.0, {"quantize_encoder": False})
    cap = DEFAULT_CONFIG["motor_gain"] * DEFAULT_CONFIG["saturation"]
    assert float(r["v"].max()) <= cap + 1e-9
    assert float(r["v"][-1]) == pytest.approx(cap, rel=1e-3)


# --------------------------------------------------------------------------------------
# MecanumDynamics
# --------------------------------------------------------------------------------------
def _commands(dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """[5, 8, 2]: the policy's action set (speeds 0..1 m/s in 8 directions), plus 0.1 m/s."""
    speeds = torch.tensor([0.1, 0.25, 0.5, 0.75, 1.0], dtype=dtype)
    ang = torch.arange(8, dtype=dtype) * (math.pi / 4)
    return torch.stack([speeds[:, None] * torch.cos(ang), speeds[:, None] * torch.sin(ang)], -1)


def test_constant_command_converges() -> None:
    cmd = _commands()
    dyn = MecanumDynamics()
    first = dyn.step(cmd, 0.1)
    assert first.shape == cmd.shape and first.dtype == cmd.dtype
    # From rest the first period falls short of the command (the wheels are still spinning up).
    assert bool((first.norm(dim=-1) < cmd.norm(dim=-1)).all())
    for _ in range(4):
        dyn.step(cmd, 0.1)
    for _ in range(10):
        mean = dyn.step(cmd, 0.1)
        torch.testing.assert_close(mean, cmd, atol=2e-3, rtol=0.0)
        torch.testing.assert_close(dyn.velocity, cmd, atol=0.02, rtol=0.0)
    # omega is commanded 0 and the diagonal wheel pairs respond identically, so heading stays 0.
    assert dyn.wheel_vel is not None
    torch.testing.assert_close(dyn.wheel_vel[..., 0], dyn.wheel_vel[..., 3], atol=0.0, rtol=0.0)
    torch.testing.assert_close(dyn.wheel_vel[..., 1], dyn.wheel_vel[..., 2], atol=0.0, rtol=0.0)


def test_step_returns_mean_velocity_over_period() -> None:
    """The returned velocity times dt is the displacement the wheels produced in that period."""
    dyn = MecanumDynamics({"quantize_encoder": False}, dtype=torch.float64)
    cmd = torch.tensor([[[0.6, -0.3]]], dtype=torch.float64)
    mean = dyn.step(cmd, 0.1)
    fine = MecanumDynamics({"quantize_encoder": False}, dtype=torch.float64)
    ticks = torch.stack([fine.step(cmd, 0.01) for _ in range(10)])
    torch.testing.assert_close(mean, ticks.mean(0))


def test_one_tick_from_rest_is_the_motors_exact_mean_speed() -> None:
    """From rest, a tick holds duty u: the motor ends at G u (1 - e^(-Ts/tau)) and averages G u (1 - tau/Ts
    (1 - e^(-Ts/tau))) over the period, the closed form of tau dv/dt = G u - v (not the end speed, not a midpoint)."""
    import math

    dyn = MecanumDynamics({"quantize_encoder": False}, dtype=torch.float64)
    target = torch.full((1, 1, 4), 0.5, dtype=torch.float64)
    mean = dyn.wheel_tick(target)
    a = math.exp(-dyn.Ts / dyn.tau)
    drive = dyn.wheel_vel / (1 - a)  # G u, from the end speed
    torch.testing.assert_close(mean, drive * (1 - dyn.tau / dyn.Ts * (1 - a)))
    assert float(mean[0, 0, 0]) < float(dyn.wheel_vel[0, 0, 0])  # rising: the mean lags the end speed


def test_batched_shapes_and_reset_mask() -> None:
    B, N = 6, 3
    cmd = torch.zeros(B, N, 2)
    cmd[..., 0] = torch.linspace(-1.0, 1.0, B)[:, None]
    dyn = MecanumDynamics(num_envs=B, num_agents=N)
    assert dyn.wheel_vel is not None and dyn.wheel_vel.shape == (B, N, 4)
    for _ in range(3):
        out = dyn.step(cmd, 0.1)
    assert out.shape == (B, N, 2)
    assert dyn.velocity.shape == (B, N, 2)
    # Each world only depends on its own command: batching must not mix worlds.
    solo = MecanumDynamics()
    for _ in range(3):
        solo_out = solo.step(cmd[4:5], 0.1)
    torch.testing.assert_close(out[4:5], solo_out)

    before = [s.clone() for s in (dyn.wheel_vel, dyn.integral, dyn.prev_error, dyn.measured)]
    mask = torch.tensor([True, False, True, False, False, False])
    dyn.reset(mask)
    after = (dyn.wheel_vel, dyn.integral, dyn.prev_error, dyn.measured)
    for b, a in zip(before, after, strict=True):
        assert a is not None
        assert bool((a[mask] == 0).all())
        torch.testing.assert_close(a[~mask], b[~mask])
    # A reset world starts from rest again, exactly like a fresh model.
    fresh = MecanumDynamics().step(cmd[:1], 0.1)
    torch.testing.assert_close(dyn.step(cmd, 0.1)[:1], fresh)


def test_lazy_allocation_and_bad_dt() -> None:
    dyn = MecanumDynamics()
    dyn.reset(torch.ones(2, dtype=torch.bool))  # no state yet: a no-op, not an error
    out = dyn.step(torch.zeros(2, 4, 2, dtype=torch.float64), 0.1)
    assert out.shape == (2, 4, 2) and out.dtype == torch.float64
    assert dyn.inner_steps(0.1) == 10
    with pytest.raises(ValueError, match="whole number"):
        dyn.step(torch.zeros(2, 4, 2, dtype=torch.float64), 0.015)
    with pytest.raises(ValueError):
        dyn.step(torch.zeros(2, 4, 3, dtype=torch.float64), 0.1)
    with pytest.raises(ValueError, match="does not match"):  # a wrong batch must not wipe state
        dyn.step(torch.zeros(3, 4, 2, dtype=torch.float64), 0.1)


def test_impossible_gains_and_commands_are_refused() -> None:
    """A negative gain ran away (a stop step from 0.5 m/s ended at -2 m/s) and one NaN command poisoned the
    PID state until a reset; both are refused, naming the value."""
    for key, value in (("K_p", -0.025), ("T_D", -0.001)):
        with pytest.raises(ValueError, match=f"^{key}={value}: must be >= 0"):
            MecanumDynamics({key: value})
    with pytest.raises(ValueError, match="half_length=0.0, half_width=0.0"):
        MecanumDynamics({"half_length": 0.0, "half_width": 0.0})
    dyn = MecanumDynamics(num_envs=1, num_agents=1, dtype=torch.float64)
    with pytest.raises(ValueError, match="cmd_vel holds NaN or inf"):
        dyn.step(torch.tensor([[[float("nan"), 0.0]]], dtype=torch.float64), 0.1)
    out = dyn.step(torch.tensor([[[0.5, 0.0]]], dtype=torch.float64), 0.1)  # the state was not touched
    assert bool(torch.isfinite(out).all())
    assert MecanumDynamics({"K_p": 0.0}).K_p == 0.0  # zero is an open loop, not an error


def test_a_stop_step_reports_its_steady_state_error() -> None:
    """A step to 0 had no target to divide by and always reported 0 error; it is now a fraction of the step."""
    early = wheel_step_response(0.0, 0.02, {"quantize_encoder": False}, initial=0.5)  # 2 ticks: still turning
    assert early["steady_state_error"] == pytest.approx(abs(float(early["v"][-1])) / 0.5)
    assert early["steady_state_error"] > 0.02
    assert wheel_step_response(0.0, 0.5, initial=0.5)["steady_state_error"] <= 0.02  # the default gains do
