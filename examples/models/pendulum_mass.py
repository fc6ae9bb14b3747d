"""The cart-pole of the paper with the pole mass as a run-time parameter (a payload estimated on line).

State x = [p, theta, v, omega] (theta = 0 upright), input F [N]; the pole mass m_pole in
[0.05, 0.2] kg (nominal 0.1 kg, the paper's) enters the dynamics. The tail network is trained
over the mass box and predicts the tail from (x_M, m_pole), so one controller serves every mass
in it: ``nhcodegen simulate --problem examples/models/pendulum_mass.py --controller nh --model NET
--param m_pole=0.2@2``. Everything else is the built-in pendulum's.
"""

import dataclasses

from nhcodegen.problems import pendulum


def problem():
    return dataclasses.replace(
        pendulum.problem(), name="pendulum_mass",
        parameters=("m_pole",), p_lb=[0.05], p_ub=[0.2], p_nominal=[pendulum.POLE_MASS], parameter_units=("kg",),
        dynamics=lambda x, u, p: pendulum.dynamics(x, u, p[0]))
