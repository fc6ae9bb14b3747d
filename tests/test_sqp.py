"""The pure-C SQP / RTI controllers (nhcodegen build --solver rti|sqp; nhcodegen/sqp.py).

Builds are small and few (session fixtures); closed loops are the problem's own (deterministic:
no randomness, no wall-clock assertion)."""

import math
import re

import numpy as np
import pytest

from conftest import run_cli
from nhcodegen.bind import CController
from nhcodegen.simulate import run_closed_loop


@pytest.fixture(scope="session")
def nh_rti(tmp_path_factory):
    out = tmp_path_factory.mktemp("sqp") / "nh_rti"
    run_cli("build", "--solver", "rti", "-o", out, check=True)
    return out


@pytest.fixture(scope="session")
def nh_ipopt_cost(nh_build, pendulum):
    with CController(nh_build) as c:
        loop = run_closed_loop(pendulum, c)
    assert loop.feasible
    return loop.cost


def test_rti_closed_loop_matches_ipopt(nh_rti, nh_ipopt_cost, pendulum):
    with CController(nh_rti) as c:
        loop = run_closed_loop(pendulum, c)
    assert loop.feasible and set(loop.statuses) == {"ok"}
    assert abs(loop.cost - nh_ipopt_cost) <= 2e-3 * nh_ipopt_cost, (loop.cost, nh_ipopt_cost)
    size = pendulum.x_ub - pendulum.x_lb
    assert np.all(loop.states >= pendulum.x_lb - 1e-3 * size) and np.all(loop.states <= pendulum.x_ub + 1e-3 * size)
    # RTI: one SQP step per solve after the cold first one
    assert loop.iterations[0] > 1 and set(loop.iterations[1:].tolist()) == {1}


def test_rti_build_is_pure_c_without_allocation_after_init(nh_rti):
    source = (nh_rti / "nhmpc.c").read_text()
    runtime = (nh_rti / "nhmpc_qp_riccati.c").read_text()
    assert "ipopt" not in (nh_rti / "CMakeLists.txt").read_text().lower()
    assert "-lipopt" not in (nh_rti / "nhmpc.pc").read_text() and "stdc++" not in (nh_rti / "nhmpc.pc").read_text()
    assert not (nh_rti / "nhmpc_ipopt.cpp").exists()
    for text in (source, runtime):
        assert "printf" not in text and "<stdio.h>" not in text
    # allocation: calloc in NAME_init and free in NAME_free only; the runtime's QP solver none at all
    assert not re.search(r"\b(malloc|calloc|realloc|free)\s*\(", runtime)
    bodies = re.split(r"\n(?=\w[^\n]*\)\n\{)", source)
    for body in bodies:
        calls = re.findall(r"\b(malloc|calloc|realloc|free)\s*\(", body)
        head = body.split("\n", 1)[0]
        if calls:
            assert head.startswith(("int nhmpc_init(", "int nhmpc_free(")), (head, calls)


@pytest.mark.parametrize("x0, status", [
    ([math.nan, 0, 0, 0], "invalid_x0"),
    ([0, math.inf, 0, 0], "invalid_x0"),
    ([5.0, 0, 0, 0], "x0_out_of_bounds"),
])
def test_rti_invalid_x0_gives_status_and_safe_input(nh_rti, pendulum, x0, status):
    with CController(nh_rti) as c:
        u, info = c(np.array(x0, dtype=float))
        assert not info.success and info.status == status and info.iterations == 0
        np.testing.assert_array_equal(u, [0.0])
        assert c(pendulum.x_init)[1].success
        plan = c.predicted()[1]
        u_safe, info = c(np.array(x0, dtype=float))
        assert info.status == status
        np.testing.assert_allclose(u_safe, np.clip(plan[1], -80, 80))


def test_rti_options_follow_the_table(nh_rti):
    from nhcodegen.options import for_controller

    names = {o.name for o in for_controller(True, "rti")}
    assert {"sqp_max_iter", "qp_tol", "exact_hessian", "max_wall_time", "warm_start"} <= names
    assert "mu_init" not in names and "linear_solver_mumps" not in names
    with CController(nh_rti) as c:
        for option in for_controller(True, "rti"):
            assert c.set_option(option.name, option.default if option.default is not None else option.high) == 0
            assert c.set_option(option.name, math.nan) == 23
        assert c.set_option("mu_init", 0.1) == 23  # an IPOPT option: not this controller's
