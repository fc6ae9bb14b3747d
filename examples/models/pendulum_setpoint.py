"""The cart-pole of the paper with a cart-position setpoint p_ref, set at run time.

State x = [p, theta, v, omega] (theta = 0 upright), input F [N]; the regulated point is
x_ref = [p_ref, 0, 0, 0] with p_ref in [-1, 1] m, a run-time parameter: the tail network is
trained over its box and predicts the tail from (x_M, p_ref), so one controller tracks any
setpoint in the box (``nhcodegen simulate --problem examples/models/pendulum_setpoint.py
--controller nh --param p_ref=0.5@3``). Everything else is the built-in pendulum's, with 300
steps (6 s: the swing-up, then a step of the setpoint at 3 s).
"""

import dataclasses

import casadi as ca

from nhcodegen.problems import pendulum


def problem():
    return dataclasses.replace(
        pendulum.problem(), name="pendulum_setpoint", steps=300,
        parameters=("p_ref",), p_lb=[-1.0], p_ub=[1.0], p_nominal=[0.0], parameter_units=("m",),
        dynamics=lambda x, u, p: pendulum.dynamics(x, u), x_ref=lambda p: ca.vertcat(p[0], 0, 0, 0))
