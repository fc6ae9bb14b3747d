"""A second model: swing-up of a torque-limited pendulum on a fixed pivot.

State x = [theta, omega] (theta = 0 upright), input u = torque. The torque limit
(4 N m) is below m g l (9.81 N m), so the controller has to pump energy over several
swings: a long horizon is needed, which is what the neural horizon is for.

Use it with any command: ``nhcodegen simulate --problem examples/models/torque_pendulum.py``.
"""

import math

import casadi as ca

from nhcodegen import Problem

MASS, LENGTH, GRAVITY, DAMPING = 1.0, 1.0, 9.81, 0.1


def dynamics(x, u):
    theta, omega = x[0], x[1]
    omega_dot = GRAVITY / LENGTH * ca.sin(theta) - DAMPING * omega + u[0] / (MASS * LENGTH**2)
    return ca.vertcat(omega, omega_dot)


def problem() -> Problem:
    return Problem(
        name="torque_pendulum",
        state_names=("theta", "omega"),
        input_names=("torque",),
        state_units=("rad", "rad/s"),
        input_units=("N m",),
        dynamics=dynamics,
        ts=0.05,
        substeps=2,
        Q=[1.0, 0.01],
        R=[0.001],
        x_lb=[-4 * math.pi, -8.0],
        x_ub=[4 * math.pi, 8.0],
        u_lb=[-4.0],
        u_ub=[4.0],
        x_init=[math.pi, 0.0],
        horizon=60,
        short_horizon=15,
        steps=120,
        sample_center=[math.pi, 0.0],
        sample_halfwidth=[math.pi, 2.0],
    )
