"""The inverted pendulum on a cart of the paper, with the physically correct equations.

State x = [p, theta, v, omega]; theta = 0 is upright and theta > 0 leans toward -p.
These are the physically correct equations; the paper's printed ones drop the
gravity term of omega' and misplace a cos.
"""

import math

import casadi as ca

from ..problem import Problem

CART_MASS = 1.0  # M [kg]
POLE_MASS = 0.1  # m [kg]
POLE_LENGTH = 0.8  # l [m]
GRAVITY = 9.81  # g [m/s^2]


def dynamics(x, u, pole_mass=POLE_MASS):
    """xdot; ``pole_mass`` may be a symbol (examples/models/pendulum_mass.py makes it a parameter)."""
    _, th, _, om = x[0], x[1], x[2], x[3]
    F = u[0]
    M, m, l, g = CART_MASS, pole_mass, POLE_LENGTH, GRAVITY
    mu2 = M + m - m * ca.cos(th) ** 2
    v_dot = (-l * m * ca.sin(th) * om**2 + F + g * m * ca.cos(th) * ca.sin(th)) / mu2
    om_dot = (-l * m * ca.cos(th) * ca.sin(th) * om**2 + F * ca.cos(th) + (M + m) * g * ca.sin(th)) / (l * mu2)
    return ca.vertcat(x[2], om, v_dot, om_dot)


def problem() -> Problem:
    x_bound = [2.0, 6 * math.pi, 10.0, 10.0]
    return Problem(
        name="pendulum",
        state_names=("p", "theta", "v", "omega"),
        input_names=("F",),
        state_units=("m", "rad", "m/s", "rad/s"),
        input_units=("N",),
        dynamics=dynamics,
        ts=0.02,
        substeps=4,
        Q=[1.0, 1.0, 1e-5, 1e-5],
        R=[1e-5],
        x_lb=[-b for b in x_bound],
        x_ub=x_bound,
        u_lb=[-80.0],
        u_ub=[80.0],
        x_init=[0.0, math.pi, 0.0, 0.0],
        horizon=30,
        short_horizon=8,
        steps=250,
        sample_center=[0.0, math.pi, 0.0, 0.0],
        sample_halfwidth=[0.75 * 2.0, 0.25 * 6 * math.pi, 0.25 * 10.0, 0.25 * 10.0],
    )
