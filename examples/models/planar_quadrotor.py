"""A model with several inputs and a non-zero equilibrium: a planar quadrotor that must fly to and hover at a point.

State x = [px, pz, theta, vx, vz, omega] (positions in m, pitch in rad, velocities),
inputs u = [thrust_left, thrust_right] in N. Hovering needs a non-zero input: each rotor
carries half the weight, u_ref = m g / 2. The costs weigh deviations from the hover point
x_ref (1 m above the origin) and from u_ref; the boxes bound the real thrusts (a rotor
cannot pull: 0 <= thrust <= 1.8 u_ref).

Use it with any command: ``nhcodegen simulate --problem examples/models/planar_quadrotor.py``.
"""

import casadi as ca

from nhcodegen import Problem

MASS, GRAVITY, ARM, INERTIA = 0.5, 9.81, 0.2, 0.01  # kg, m/s^2, m, kg m^2
HOVER = MASS * GRAVITY / 2  # thrust of each rotor at hover [N]


def dynamics(x, u):
    theta, vx, vz, omega = x[2], x[3], x[4], x[5]
    thrust = u[0] + u[1]
    return ca.vertcat(vx, vz, omega,
                      -thrust * ca.sin(theta) / MASS,
                      thrust * ca.cos(theta) / MASS - GRAVITY,
                      ARM * (u[1] - u[0]) / INERTIA)


def problem() -> Problem:
    return Problem(
        name="planar_quadrotor",
        state_names=("px", "pz", "theta", "vx", "vz", "omega"),
        input_names=("thrust_left", "thrust_right"),
        state_units=("m", "m", "rad", "m/s", "m/s", "rad/s"),
        input_units=("N", "N"),
        dynamics=dynamics,
        ts=0.05,
        substeps=2,
        Q=[1.0, 1.0, 0.1, 0.1, 0.1, 0.01],
        R=[0.05, 0.05],
        x_lb=[-3.0, -2.0, -1.0, -4.0, -4.0, -8.0],
        x_ub=[3.0, 4.0, 1.0, 4.0, 4.0, 8.0],
        u_lb=[0.0, 0.0],
        u_ub=[1.8 * HOVER, 1.8 * HOVER],
        x_ref=[0.0, 1.0, 0.0, 0.0, 0.0, 0.0],
        u_ref=[HOVER, HOVER],
        x_init=[1.5, 0.0, 0.0, 0.0, 0.0, 0.0],
        horizon=20,
        short_horizon=6,
        steps=80,
        sample_halfwidth=[1.5, 1.5, 0.3, 1.0, 1.0, 1.0],
    )
