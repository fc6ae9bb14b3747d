"""The pure-C SQP / RTI controllers (nhcodegen build --solver rti|sqp; nhcodegen/sqp.py).

Builds are small and few (session fixtures); closed loops are the problem's own (deterministic:
no randomness, no wall-clock assertion)."""

import math
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO, run_cli
from nhcodegen.bind import CController
from nhcodegen.simulate import run_closed_loop


@pytest.fixture(scope="session")
def nh_rti(tmp_path_factory):
    out = tmp_path_factory.mktemp("sqp") / "nh_rti"
    run_cli("build", "--solver", "rti", "--controller", "nh", "-o", out, check=True)  # with tail-bound rows
    return out


def test_rti_closed_loop_stays_in_the_box(nh_rti, pendulum):
    with CController(nh_rti) as c:
        loop = run_closed_loop(pendulum, c)
    assert loop.feasible and set(loop.statuses) == {"ok"}
    size = pendulum.x_ub - pendulum.x_lb
    assert np.all(loop.states >= pendulum.x_lb - 1e-3 * size) and np.all(loop.states <= pendulum.x_ub + 1e-3 * size)
    # RTI: after the cold first solve one full step per solve, a further one (at most rti_max_iter = 5)
    # only where the model error asks for it: most solves take one
    warm = loop.iterations[1:]
    assert loop.iterations[0] > 5 and warm.min() == 1 and warm.max() <= 5 and np.mean(warm == 1) > 0.5


def test_rti_plan_tail_is_the_network_at_the_plans_x_M(nh_rti, pendulum):
    """get_trajectory's tail is the network at the plan's x_M: at each step, whether the solve
    ended where the network was last evaluated (the model error's point, reused) or not (one step
    at rti_max_iter 1: evaluated again)."""
    from nhcodegen.network import load_network

    net = load_network(nh_rti / "network.npz")
    for rti_max_iter in (5, 1):
        with CController(nh_rti) as c:
            assert c.set_option("rti_max_iter", rti_max_iter) == 0
            x = np.asarray(pendulum.x_init, dtype=float)
            for _ in range(30):
                u, _ = c(x)
                xs, _ = c.predicted()
                M = c.api.const("M")
                np.testing.assert_allclose(xs[M + 1:].ravel(), net(xs[M]), rtol=1e-12, atol=1e-12)
                x = np.asarray(pendulum.step_function()(x, u)).ravel()


def test_rti_with_one_step_per_solve_is_classic_rti(nh_rti, pendulum):
    """rti_max_iter 1: exactly one step per warm solve; the further steps of the default bring J
    closer to the IPOPT controller's (the swing-up's J is lower with one step, by the tail's
    optimism: -0.025 % against -0.006 %, docs/performance.md section 3)."""
    loops = {}
    for k in (1, 5):
        with CController(nh_rti) as c:
            assert c.set_option("rti_max_iter", k) == 0
            loops[k] = run_closed_loop(pendulum, c)
    assert set(loops[1].iterations[1:].tolist()) == {1} and loops[5].iterations[1:].max() > 1
    assert loops[1].feasible and loops[5].feasible
    assert abs(loops[1].cost - loops[5].cost) > 1e-4 * loops[5].cost  # the further steps change the loop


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


def test_rti_verify_every_qp_against_qpsol(nh_rti):
    from nhcodegen.sqp import verify_sqp

    r = verify_sqp(nh_rti)
    assert r["passed"], r["failed_checks"]
    assert r["qp_steps_compared"] == 249 and r["max_qp_objective_diff"] <= 1e-8 and r["cost_rel_diff"] <= 2e-3


def test_rti_far_tail_rows_left_out_give_the_same_steps(nh_rti, pendulum):
    # 0.5: every tail row in every QP; 0.25 (default) leaves the far ones out; 0.02 leaves out rows
    # the step then breaks, so those QPs are solved again with every row. Same plans either way.
    loops = {}
    for margin in (0.5, 0.25, 0.02):
        with CController(nh_rti) as c:
            assert c.set_option("tail_row_margin", margin) == 0
            loops[margin] = run_closed_loop(pendulum, c, steps=60)
    for margin in (0.25, 0.02):
        assert set(loops[margin].statuses) == {"ok"}
        assert np.max(np.abs(loops[margin].states - loops[0.5].states)) <= 1e-7
        assert abs(loops[margin].cost - loops[0.5].cost) <= 1e-7 * loops[0.5].cost


@pytest.fixture(scope="session")
def quad_rti(tmp_path_factory):
    out = tmp_path_factory.mktemp("sqp") / "quad_rti"
    run_cli("build", "--solver", "rti", "--controller", "baseline", "--problem", "examples/models/planar_quadrotor.py",
            "--name", "quad", "-o", out, check=True, cwd=str(Path(__file__).resolve().parents[1]))
    return out


def test_rti_on_several_inputs_and_nonzero_hover(quad_rti):
    """Planar quadrotor: 6 states, 2 inputs, hover at u_ref = m g / 2 per rotor; --name prefixes."""
    from nhcodegen.sqp import verify_sqp

    r = verify_sqp(quad_rti, steps=40)
    assert r["passed"], r["failed_checks"]
    assert r["qp_steps_compared"] > 0
    with CController(quad_rti) as c:
        assert c.nu == 2
        u, info = c(np.full(6, math.nan))  # no plan yet: the safe input is the hover thrust
        problem = c.problem()
        np.testing.assert_allclose(u, np.clip(problem.u_ref, problem.u_lb, problem.u_ub))
    syms = subprocess.run(["nm", "-g", "--defined-only", str(quad_rti / "libquad.a")], capture_output=True, text=True,
                          check=True).stdout.split()
    names = [s for s in syms if re.fullmatch(r"[A-Za-z_]\w*", s) and s not in ("T", "D", "R", "B")]
    assert names and all(n.startswith("quad_") for n in names), [n for n in names if not n.startswith("quad_")]


@pytest.mark.parametrize("model, steps, rti_tol, one_step_over", [
    ("torque_pendulum", None, 5e-4, 0.02),   # measured: 1.1e-4 (one step per solve: +4.3 %)
    ("planar_quadrotor", None, 2e-3, 0.01),  # measured: 9.3e-4 (one step per solve: +1.75 %)
])
def test_rti_nh_on_other_models_follows_the_ipopt_controller(tmp_path, model, steps, rti_tol, one_step_over):
    """The nh RTI controller with each model's shipped network: every QP against qpsol, the closed
    loop's J against the IPOPT nh controller's (verify_sqp), and the further steps are what brings it
    there: with one step per solve J is more than one_step_over above it."""
    from nhcodegen.sqp import verify_sqp

    out = tmp_path / f"{model}_rti"
    run_cli("build", "--solver", "rti", "--problem", f"examples/models/{model}.py", "-o", out, check=True,
            cwd=str(Path(__file__).resolve().parents[1]))
    r = verify_sqp(out, steps=steps)
    assert r["passed"], r["failed_checks"]
    assert r["cost_rel_diff"] <= rti_tol and not r["rti_stop_disagreements"]
    assert 1.0 < r["rti_steps_per_solve"] < 2.5
    with CController(out) as c:
        assert c.set_option("rti_max_iter", 1) == 0
        one = run_closed_loop(c.problem(), c, steps=steps)
    assert one.feasible and one.cost > (1 + one_step_over) * r["cost_ipopt"]


def test_sqp_to_convergence_matches_ipopt(tmp_path, pendulum):
    """SQP every solve (exact Hessian, Gauss-Newton where a QP is not convex): IPOPT's solutions
    and the IPOPT controller's J (the first 30 steps: the swing-up)."""
    from nhcodegen.sqp import verify_sqp

    out = tmp_path / "nh_sqp"
    run_cli("build", "--solver", "sqp", "-o", out, check=True)
    r = verify_sqp(out, steps=30)
    assert r["passed"], r["failed_checks"]
    assert r["converged_solves_compared"] == 30 and r["cost_rel_diff"] <= 1e-6
    # well below sqp_max_iter (50): the swing's hardest solve takes 22 with the shipped network (15
    # with the one before it, docs/robustness.md; with that one 32 before the exact Hessian was taken
    # where Gauss-Newton's full steps cycle between two points, GN_STALL)
    assert r["max_iterations"] <= 25


def test_sqp_on_the_torque_pendulum_takes_the_ipopt_controllers_local_solutions(tmp_path):
    """Torque pendulum nh (15, 45): several local solutions along the swing (docs/performance.md,
    section 3). Each warm solve's real-time-iteration phase (Gauss-Newton full steps while the model
    error is above 1e-5, at most 8) before converging is what keeps the SQP on the IPOPT controller's
    branches: J equal to its to 1e-6; without the phase (rti_max_iter 0) it is 538.27, +1.97 %."""
    from nhcodegen.sqp import verify_sqp

    out = tmp_path / "torque_sqp"
    run_cli("build", "--solver", "sqp", "--problem", "examples/models/torque_pendulum.py", "-o", out, check=True,
            cwd=str(Path(__file__).resolve().parents[1]))
    r = verify_sqp(out)
    assert r["passed"], r["failed_checks"]
    assert r["cost_rel_diff"] <= 1e-6 and r["converged_solves_compared"] == 120
    with CController(out) as c:
        assert c.set_option("rti_max_iter", 0) == 0
        without = run_closed_loop(c.problem(), c)
    assert without.feasible and without.cost > 1.01 * r["cost_ipopt"]


def test_sqp_baseline_on_the_torque_pendulum_matches_ipopt(tmp_path):
    """Torque pendulum baseline N = 60: at step 16 Gauss-Newton's steps grow for 20 iterations on
    the way to another branch (0.04 -> 4.6), where the exact Hessian's QP is not convex or its step
    is cut to nothing by the merit; the stall rule must leave such steps to Gauss-Newton (taking
    the exact Hessian there failed the solve at sqp_max_iter). Every solve against IPOPT's."""
    from nhcodegen.sqp import verify_sqp

    out = tmp_path / "torque_baseline_sqp"
    run_cli("build", "--solver", "sqp", "--controller", "baseline", "--horizon", "60", "--tail", "0",
            "--problem", "examples/models/torque_pendulum.py", "-o", out, check=True,
            cwd=str(Path(__file__).resolve().parents[1]))
    r = verify_sqp(out)
    assert r["passed"], r["failed_checks"]
    assert r["cost_rel_diff"] <= 1e-6 and r["converged_solves_compared"] == 120


def test_generated_sources_are_deterministic(tmp_path):
    from nhcodegen import build as build_mod
    from nhcodegen.codegen import BuildSettings, input_hash

    settings = BuildSettings("short", 5, 0, "pendulum", None, name="det", solver="rti")
    ocp, net = build_mod.resolve(settings)
    digest = input_hash(ocp, settings, net)
    texts = []
    for d in ("a", "b"):
        (tmp_path / d).mkdir()
        man = build_mod.generate_sources(ocp, net, settings, tmp_path / d, digest)
        texts.append({f: (tmp_path / d / f).read_bytes() for f in man["files"]})
    assert texts[0] == texts[1] and "det.c" in texts[0]


def test_static_workspace_build_needs_only_libm_and_string_functions(nh_rti, tmp_path):
    """With NHMPC_STATIC_WORKSPACE and the runtime's clock replaced, the objects reference no heap,
    no stdio and no clock: what a bare-metal newlib target provides (-std=c99 -pedantic -Werror)."""
    flags = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2", "-c"]
    undefined = set()
    for src, extra in (("nhmpc.c", ["-DNHMPC_STATIC_WORKSPACE"]), ("nhmpc_functions.c", []),
                       ("nhmpc_runtime.c", ["-DNHMPC_WALL_CLOCK=0.0"]), ("nhmpc_qp_riccati.c", [])):
        obj = tmp_path / (src + ".o")
        subprocess.run(["cc", *flags, *extra, "-I", str(nh_rti), str(nh_rti / src), "-o", str(obj)], check=True)
        nm = subprocess.run(["nm", str(obj)], capture_output=True, text=True, check=True).stdout
        undefined |= {line.split()[-1] for line in nm.splitlines() if line.split()[:1] == ["U"]}
    external = {u for u in undefined if not u.startswith("nhmpc_")}
    assert external <= {"memcpy", "memset", "memcmp", "strcmp", "sqrt", "sin", "cos", "sincos", "tanh", "fabs"}, external


def test_rti_reset_leaves_nothing_of_the_run_before(nh_rti, quad_rti, pendulum):
    from conftest import assert_reset_is_a_new_handle
    from nhcodegen.problem import load_problem

    assert_reset_is_a_new_handle(nh_rti, pendulum)
    assert_reset_is_a_new_handle(quad_rti, load_problem(str(REPO / "examples" / "models" / "planar_quadrotor.py")))
