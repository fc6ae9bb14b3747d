"""Real-time faults: from an infeasible state the solve returns within its time limit
(plus at most one IPOPT iteration; the margin here is generous for a loaded CI machine)
with an honest status and the safe input."""

import time

import numpy as np
import pytest

from nhcodegen.bind import CController
from nhcodegen.ocp import DEFAULT_IPOPT_OPTIONS

INFEASIBLE = np.array([1.99, 3.14, 10.0, 0.0])  # at the rail's end, moving outward at full speed
MARGIN = 0.1  # s


def test_infeasible_state_without_limit_is_reported_honestly(nh_build):
    with CController(nh_build) as c:
        u, info = c(INFEASIBLE)
    # IPOPT needs about as many iterations to prove infeasibility as the default cap allows
    assert info.status in ("infeasible", "max_iter") and not info.success and info.iterations > 20
    if info.status == "max_iter":
        assert info.iterations == DEFAULT_IPOPT_OPTIONS["max_iter"]
    assert np.isfinite(u).all() and abs(u[0]) <= 80


@pytest.mark.parametrize("option", ["max_wall_time", "max_cpu_time"])
def test_time_limit_is_respected(nh_build, pendulum, option):
    limit = 0.03
    with CController(nh_build) as c:
        u_ok, ok = c(pendulum.x_init)   # a plan to fall back on (solved without a limit)
        assert ok.success
        plan = c.predicted()[1]
        assert c.set_option(option, limit) == 0
        t_cpu, t_wall = time.process_time(), time.perf_counter()
        u, info = c(INFEASIBLE)
        cpu, wall = time.process_time() - t_cpu, time.perf_counter() - t_wall
    assert info.status in ("max_cpu_time", "infeasible") and not info.success
    measured = wall if option == "max_wall_time" else cpu
    assert measured <= limit + MARGIN, (option, measured)
    assert info.solve_time <= wall + 1e-3
    np.testing.assert_allclose(u, np.clip(plan[1], -80, 80))  # the safe input: next stage of the plan
    assert np.isfinite(u).all() and abs(u[0]) <= 80


def test_limit_applies_to_each_solve_not_to_the_handle_lifetime(nh_build, pendulum):
    """IPOPT 3.11 measures max_cpu_time from the creation of its data; the adapter measures each solve."""
    with CController(nh_build) as c:
        assert c.set_option("max_cpu_time", 0.5) == 0
        busy = time.process_time()
        while time.process_time() - busy < 0.6:  # burn more CPU than the limit, outside any solve
            pass
        u, info = c(pendulum.x_init)
    assert info.success, info.status
