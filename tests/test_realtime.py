"""Real-time faults: from an infeasible state a time-limited solve stops early with an honest
status and the safe input.

No assertion here compares against a fixed wall-clock budget (a loaded machine would fail it).
The limit is derived from the same solve measured without a limit, in the same process, and
the checks are on behaviour: the solve stops before the unlimited one would, not before the
limit, and the CPU time it took exceeds the limit by at most a few of its own iterations.
"""

import resource
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import run_cli
from nhcodegen.bind import CController
from nhcodegen.ocp import DEFAULT_IPOPT_OPTIONS

INFEASIBLE = np.array([1.99, 3.14, 10.0, 0.0])  # at the rail's end, moving outward at full speed
ITERATIONS_OF_OVERRUN = 5  # the limit is checked at every iteration: allow a few iterations' cost


def _cpu_of_solve(c, x):
    t_cpu = time.process_time()
    u, info = c(x)
    return u, info, time.process_time() - t_cpu


def test_infeasible_state_without_limit_is_reported_honestly(nh_build):
    with CController(nh_build) as c:
        u, info = c(INFEASIBLE)
    # IPOPT needs about as many iterations to prove infeasibility as the default cap allows
    assert info.status in ("infeasible", "max_iter") and not info.success and info.iterations > 20
    if info.status == "max_iter":  # the cap holds for the whole solve (lazy tail bounds: both IPOPT runs)
        assert info.iterations == DEFAULT_IPOPT_OPTIONS["max_iter"]
    assert np.isfinite(u).all() and abs(u[0]) <= 80


@pytest.mark.parametrize("option", ["max_wall_time", "max_cpu_time"])
def test_time_limit_stops_the_solve_early(nh_build, pendulum, option):
    with CController(nh_build) as free:  # the reference: the same solve after the same history, no limit
        assert free(pendulum.x_init)[1].success
        _, full, cpu_full = _cpu_of_solve(free, INFEASIBLE)
    assert not full.success and full.iterations > 20, full
    per_iteration = cpu_full / full.iterations
    limit = cpu_full / 4  # binds on any machine: a quarter of what the solve needs
    with CController(nh_build) as c:
        assert c(pendulum.x_init)[1].success  # a plan to fall back on (solved without a limit)
        plan = c.predicted()[1]
        assert c.set_option(option, limit) == 0
        u, info, cpu = _cpu_of_solve(c, INFEASIBLE)
    print(f"{option}: limit {limit * 1e3:.2f} ms, unlimited solve {cpu_full * 1e3:.2f} ms CPU in {full.iterations} "
          f"iterations; limited: {info.iterations} iterations, {cpu * 1e3:.2f} ms CPU, {info.solve_time * 1e3:.2f} ms wall")
    assert info.status == "max_cpu_time" and not info.success
    assert info.iterations < full.iterations
    # it stops only once the limit has passed (in its own clock), and within a few iterations of it
    assert (info.solve_time if option == "max_wall_time" else cpu) >= limit
    assert cpu <= limit + ITERATIONS_OF_OVERRUN * per_iteration
    np.testing.assert_allclose(u, np.clip(plan[1], -80, 80))  # the safe input: next stage of the plan


def test_limit_applies_to_each_solve_not_to_the_handle_lifetime(nh_build, pendulum):
    """IPOPT 3.11 measures max_cpu_time from the creation of its data; the adapter measures each solve."""
    with CController(nh_build) as c:
        assert c.set_option("max_cpu_time", 0.5) == 0
        busy = time.process_time()
        while time.process_time() - busy < 0.6:  # burn more CPU than the limit, outside any solve
            pass
        u, info = c(pendulum.x_init)
    assert info.success, info.status


TIME_CHECK_SEED = 20261215
MAX_TIME_CHECK_SOLVES = 1500  # at most, on a machine so loaded that few solves keep the processor


@pytest.fixture(scope="module")
def quad_short_build(tmp_path_factory):
    """A model with two inputs and a non-zero equilibrium, without a network: the cheapest build."""
    out = tmp_path_factory.mktemp("builds") / "quad_short"
    quad = Path(__file__).resolve().parents[1] / "examples" / "models" / "planar_quadrotor.py"
    run_cli("build", "--problem", quad, "--controller", "short", "--horizon", 10, "-o", out, check=True)
    return out


@pytest.mark.parametrize("which", ["nh_build", "quad_short_build"])
def test_wall_limit_acts_at_the_first_check_past_it(which, request):
    """From random states in the box (many infeasible, some needing the restoration phase), every
    solve returns within L + 2 time-check gaps: the limit is enforced at each check, over both
    runs of a lazy tail-bound solve. An identity of the solve's own clock, not a time budget, for
    the solves that kept the processor: one the scheduler switched out (another test's compiler on
    the same cores) can lose a time slice after its last check, which no check inside it sees."""
    build = request.getfixturevalue(which)
    rng = np.random.default_rng(TIME_CHECK_SEED)
    print(f"seed {TIME_CHECK_SEED}")
    with CController(build) as c:
        p = c.problem()
        assert c(p.x_init)[1].success
        _, first, cpu = _cpu_of_solve(c, p.x_init)
        limit = max(cpu, 1e-4) * 2  # about two warm solves: cold, infeasible starts hit it
        assert c.set_option("max_wall_time", limit) == 0
        stopped = held = held_cut = solves = 0
        for k in range(MAX_TIME_CHECK_SOLVES):
            if solves >= 150 and held >= 30 and held_cut > 0:  # a loaded machine: more solves until enough kept it
                break
            if k % 25 == 0:
                c.reset()
            x = rng.uniform(p.x_lb, p.x_ub)
            switches = resource.getrusage(resource.RUSAGE_THREAD).ru_nivcsw
            u, info = c(x)
            solves += 1
            kept_processor = resource.getrusage(resource.RUSAGE_THREAD).ru_nivcsw == switches
            gap = c.time_check_gap()
            assert 0.0 < gap <= info.solve_time + 1e-12
            if kept_processor:
                assert info.solve_time <= limit + 2 * gap + 1e-9, (k, info, gap)
                held += 1
            assert np.isfinite(u).all()
            if info.status == "max_cpu_time":
                stopped += 1
                held_cut += kept_processor
                assert info.solve_time > limit
    print(f"{which}: limit {limit * 1e3:.3f} ms, {stopped} of {solves} solves stopped by it; the bound checked on the "
          f"{held} that kept the processor ({held_cut} of them stopped by the limit)")
    assert held_cut > 0 and held >= 30  # the bound was checked, on solves the limit cut among them
