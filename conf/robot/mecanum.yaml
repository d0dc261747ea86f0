# Mecanum chassis and per-wheel PID speed loop (SPEC section 11, formation.robot.MecanumDynamics).
# The paper gives the structure but no numbers; these describe a small robot that fits the
# 0.15 m body radius, with a common 12 V geared DC motor (MG513-class: 13-line Hall encoder,
# 1:30 gearbox) and 97 mm Mecanum wheels. Keys and defaults mirror formation.robot.DEFAULT_CONFIG;
# an unknown key is an error, so a typo cannot silently leave a default in place.
#
# Measured step response of one wheel with these defaults (formation.robot.wheel_step_response;
# rise 10-90 %, settling = last exit from the 2 % band around the target, in % of the step):
#   0 -> 0.5 m/s (linear range):   rise 16 ms, settling 25 ms, overshoot 0.4 %
#                                  (45 ms and 1.6 % with encoder quantisation)
#   0 -> 1.0 m/s (duty saturates): rise 29 ms, settling 40 ms, overshoot 0.1-1.1 %
#   0 -> 1.41 m/s (diagonal, 1 m/s): rise 47 ms, settling 63 ms, overshoot 1.3-1.8 %
#   -1.41 -> +1.41 m/s (reversal): rise 64 ms, settling 85 ms (saturation-bound: full duty from
#                                  the start needs 83 ms to enter that band), within 2 % of the
#                                  target speed itself after 130-140 ms
#   steady state: mean error < 0.4 %; mean speed over a 0.1 s decision period within 1 mm/s.
# So every wheel step up to a full reversal enters the 2 % band inside one 0.1 s decision period
# (a reversal only just); still, in the first decision period after a step from rest a robot
# covers only 76-91 % of the commanded distance (the full-speed diagonals least: 2.4 cm short). Caveat on plausibility: the motor model has no
# traction limit, and a 1 m/s step in 40 ms is ~25 m/s^2, beyond what rollers grip (a few m/s^2);
# a real chassis would be slower on large steps, so these numbers flatter large steps. Integer encoder counts make the instantaneous speed jitter by about +-0.01 m/s
# (1 count per period at 100 Hz is 0.0195 m/s); the integrator removes it from the mean.

# Chassis: H and W of SPEC 11 (half the wheelbase and half the track), m. 0.2 m x 0.2 m between
# wheel contacts fits inside the 0.15 m radius body; H + W is the lever arm of omega.
half_length: 0.1
half_width: 0.1

# Encoder increments per sampling period N = K_m V (counts per period per m/s of wheel speed):
# 13 lines x 4 (quadrature) x 30 (gearbox) = 1560 counts/rev over a 0.3047 m circumference is
# 5120 counts/m, times T_s = 0.01 s. K_m is tied to inner_rate_hz: scale it with T_s if you change
# the rate (the PID gains below are in duty per count and assume this K_m).
K_m: 51.2

# Discrete PID on increments, u = K_p [e + (T_s / T_I) sum(e) + (T_D / T_s)(e - e_prev)], u a duty.
# T_I equal to the motor time constant cancels the motor pole, so the linear closed loop is close
# to first order; K_p sets its speed (loop gain K_p * K_m * motor_gain = 2.56). The four values
# (K_p, T_I, T_D, antiwindup_time) came from a grid search for the fastest 2 % settling over
# steps from 0.25 m/s to a full reversal with under 3 % overshoot; the one-period encoder lag is
# what stops a higher K_p. T_D is small because quantised increments make the difference term
# noisy; it still damps the overshoot (6.8 % without it).
K_p: 0.025
T_I: 0.05
T_D: 0.002

# Back-calculation anti-windup tracking time T_t, s (about T_I). While the duty is clipped the
# integrator is pulled towards the clipped value instead of winding up (17 % overshoot and
# 0.3 s settling on a wheel reversal without it) or freezing (the wheel then crawls the last
# 15 % to its target after a 1 m/s step, 0.16 s to settle).
antiwindup_time: 0.07

# First-order motor, tau dv/dt = motor_gain * u - v, with wheel speed v in m/s. tau is the loaded
# mechanical time constant (a quarter of a ~4-5 kg robot reflected through the gearbox onto
# each wheel), 0.05 s. motor_gain is the wheel speed that full duty reaches, 2.0 m/s (~390 rpm),
# comfortably above the largest wheel speed the policy asks for (sqrt(2) m/s on a diagonal at
# 1 m/s). This first-order model has no traction limit: from rest, full duty accelerates at
# motor_gain / tau.
motor_time_constant: 0.05
motor_gain: 2.0
# Command saturation, |u| <= saturation (normalised PWM duty).
saturation: 1.0

# Wheel-loop rate, Hz: 10 inner periods per 0.1 s decision, typical of a microcontroller speed loop
# and fast enough that the loop settles within a decision period for moderate steps.
inner_rate_hz: 100.0

# Deliver integer encoder counts (fractions carry over to the next period), as a real encoder does.
quantize_encoder: true
