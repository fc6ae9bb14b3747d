"""The cffi binding and the C API behind it; verify and its failure path."""

import json
import math
import shutil
import subprocess

import numpy as np
import pytest

from conftest import REPO, run_cli
from nhcodegen.bind import CController


@pytest.fixture(scope="module")
def short_build(tmp_path_factory):
    out = tmp_path_factory.mktemp("builds") / "short"
    run_cli("build", "--controller", "short", "--horizon", 8, "-o", out, check=True)
    return out


def test_two_controllers_in_one_process(nh_build, short_build, pendulum):
    with CController(nh_build) as a, CController(short_build) as b, CController(nh_build) as a2:
        assert a.module is a2.module and a.module is not b.module
        assert (a.name, a.tail, b.name, b.tail) == ("nh", 22, "short", 0)
        x = pendulum.x_init
        ua, ia = a(x)
        ub, ib = b(x)
        ua2, ia2 = a2(x)
        assert ia.success and ib.success and ia2.success
        np.testing.assert_array_equal(ua, ua2)  # independent handles, same problem, same answer
        assert ia.objective == ia2.objective and ia.objective != ib.objective  # different controllers
        states, inputs = a.predicted()
        assert states.shape == (8 + 1 + 22, 4) and inputs.shape == (8, 1)


def test_close_is_deterministic_and_idempotent(short_build):
    c = CController(short_build)
    c.close()
    c.close()
    with pytest.raises(Exception, match="closed"):
        c(np.zeros(4))


@pytest.mark.parametrize("x0, status", [
    ([math.nan, 0, 0, 0], "invalid_x0"),
    ([0, math.inf, 0, 0], "invalid_x0"),
    ([5.0, 0, 0, 0], "x0_out_of_bounds"),
    ([0, 0, 0, -1e300], "x0_out_of_bounds"),
])
def test_invalid_x0_gives_status_and_safe_input(short_build, pendulum, x0, status):
    with CController(short_build) as c:
        u, info = c(np.array(x0, dtype=float))
        assert not info.success and info.status == status and info.iterations == 0
        np.testing.assert_array_equal(u, [0.0])  # no plan yet: zero
        # after a successful solve the safe input is the next stage of the plan
        u_ok, ok = c(pendulum.x_init)
        assert ok.success
        plan = c.predicted()[1]
        u_safe, info = c(np.array(x0, dtype=float))
        assert info.status == status
        np.testing.assert_allclose(u_safe, np.clip(plan[1], -80, 80))
        u_safe2, _ = c(np.array(x0, dtype=float))
        np.testing.assert_allclose(u_safe2, np.clip(plan[2], -80, 80))


def test_status_passthrough_max_iter(short_build, pendulum):
    with CController(short_build) as c:
        assert c.set_option("max_iter", 2) == 0
        u, info = c(pendulum.x_init)
        assert info.status == "max_iter" and not info.success
        assert np.isfinite(u).all() and abs(u[0]) <= 80
        assert c.last_status() == (3, -1)  # NHMPC_MAX_ITER, IPOPT Maximum_Iterations_Exceeded


@pytest.mark.parametrize("name, value", [("max_iter", -1), ("max_iter", 2.5), ("tol", 0.0), ("tol", math.nan),
                                         ("no_such_option", 1.0), ("warm_start", 2), ("max_cpu_time", -1.0)])
def test_invalid_options_rejected(short_build, name, value):
    with CController(short_build) as c:
        assert c.set_option(name, value) == 23  # NHMPC_INVALID_OPTION


def test_dual_warm_start_same_loop_fewer_iterations(short_build, pendulum):
    from nhcodegen.simulate import run_closed_loop

    with CController(short_build) as c:
        dual = run_closed_loop(pendulum, c, steps=60)  # the default
        assert c.set_option("warm_start", 0) == 0
        primal = run_closed_loop(pendulum, c, steps=60)
    assert primal.feasible and dual.feasible
    assert abs(primal.cost - dual.cost) / primal.cost < 1e-6
    assert dual.iterations.sum() < primal.iterations.sum()


def test_simulate_backend_c_matches_python(nh_build):
    c = json.loads(run_cli("simulate", "--backend", "c", "--build", nh_build, "--json", check=True).stdout)
    py = json.loads(run_cli("simulate", "--controller", "nh", "--horizon", 8, "--tail", 22, "--json", check=True).stdout)
    assert c["backend"] == "c" and c["controller"] == "nh" and c["feasible"]
    assert abs(c["cost"] - py["cost"]) / py["cost"] < 1e-4
    assert 103.0 <= c["cost"] <= 108.0


def test_verify_passes_on_default_build(nh_build):
    proc = run_cli("verify", nh_build, "--json", check=True)
    r = json.loads(proc.stdout)
    for key in ("passed", "steps", "max_u0_diff", "max_objective_rel_diff", "max_state_diff_closed_loop", "cost_c",
                "cost_python", "iterations_equal_fraction"):
        assert key in r
    assert r["passed"] and r["steps"] == 250 and r["same_status_every_step"]
    assert r["max_u0_diff"] < 1e-6 and r["max_objective_rel_diff"] < 1e-8
    assert abs(r["cost_c"] - r["cost_python"]) / r["cost_python"] < 1e-4


def test_verify_catches_a_perturbed_build(short_build, tmp_path):
    """Change one weight in the generated objective, recompile: verify must fail (exit 3)."""
    bad = tmp_path / "perturbed"
    shutil.copytree(short_build, bad, ignore=shutil.ignore_patterns("_cffi"))
    src = bad / "nhmpc_functions.c"
    text = src.read_text()
    assert "1.0000000000000001e-05" in text  # R = 1e-5 appears as a literal
    src.write_text(text.replace("1.0000000000000001e-05", "2.0000000000000001e-05"))
    man = json.loads((bad / "manifest.json").read_text())
    man["input_hash"] = "f" * 64  # a new cffi module name for the altered library
    (bad / "manifest.json").write_text(json.dumps(man))
    cm = tmp_path / "cm"
    subprocess.run(["cmake", "-S", str(bad), "-B", str(cm)], check=True, capture_output=True)
    subprocess.run(["cmake", "--build", str(cm)], check=True, capture_output=True)
    shutil.copy2(cm / "libnhmpc.a", bad / "libnhmpc.a")
    proc = run_cli("verify", bad, "--steps", 40)
    assert proc.returncode == 3, proc.stdout + proc.stderr
    assert "FAILED" in proc.stdout and "max_objective_rel_diff" in proc.stdout


NARROW_TRACK = """import dataclasses
from nhcodegen.problems.pendulum import problem as pendulum


def problem():
    p = pendulum()
    return dataclasses.replace(p, name="narrow_track", x_lb=[-1.2, *list(p.x_lb)[1:]], x_ub=[1.2, *list(p.x_ub)[1:]])
"""


def _loop(problem, c, steps):
    from nhcodegen.bench import interleaved

    return interleaved(problem, {"c": c}, steps)["c"]


@pytest.mark.parametrize("narrow", [False, True])
def test_lazy_tail_bounds_same_closed_loop(nh_build, tmp_path, narrow):
    """Lazy tail bounds (the default) against the rows in every solve: the same closed loop, where the
    bounds never bind (the swing-up) and where they do (a track of |p| <= 1.2: without them the plant
    leaves the box, so the fallback to the rows must happen)."""
    from nhcodegen.problem import load_problem

    build_dir, problem = nh_build, load_problem("pendulum")
    if narrow:
        model = tmp_path / "narrow_track.py"
        model.write_text(NARROW_TRACK)
        build_dir = tmp_path / "nh_narrow"
        run_cli("build", "--problem", model, "--horizon", 8, "--tail", 22, "--model",
                REPO / "nhcodegen" / "data" / "pendulum_state_8_22.npz", "-o", build_dir, check=True)
        problem = load_problem(str(model))
    steps = 60
    with CController(build_dir) as lazy, CController(build_dir) as rows:
        assert rows.set_lazy_tail_rows(False) == 0
        a, b = _loop(problem, lazy, steps), _loop(problem, rows, steps)
    assert a["feasible"] and b["feasible"] and a["steps"] == b["steps"] == steps
    assert abs(a["cost"] - b["cost"]) <= 1e-6 * b["cost"], (a["cost"], b["cost"])


def test_lazy_tail_bounds_only_with_tail_rows(short_build):
    with CController(short_build) as c:
        assert c.set_lazy_tail_rows(True) == 23  # NHMPC_INVALID_OPTION: no tail rows
        assert c.set_lazy_tail_rows(False) == 0
