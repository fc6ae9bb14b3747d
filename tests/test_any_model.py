"""A model that is not the pendulum, through the whole pipeline, from another directory.

The planar quadrotor (examples/models/planar_quadrotor.py) has 6 states, 2 inputs and a
non-zero equilibrium input (u_ref = m g / 2 per rotor). Every command after datagen runs
in an unrelated working directory without --problem: the problem travels inside the data
set, the network and the build. Small sizes (80 + 20 samples, 1 seed, 40 epochs, 30 steps).
"""

import json
import math
import pickle

import numpy as np
import pytest

from conftest import REPO, run_cli
from nhcodegen.dataset import load_dataset
from nhcodegen.network import load_network
from nhcodegen.problem import Problem, load_problem

QUAD = REPO / "examples" / "models" / "planar_quadrotor.py"
SEED = 5


@pytest.fixture(scope="module")
def quad():
    return load_problem(str(QUAD))


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory, quad):
    """datagen (problem defaults for M and N - M) -> train -> build, each from a different cwd."""
    work = tmp_path_factory.mktemp("quad")
    elsewhere = tmp_path_factory.mktemp("elsewhere")
    (work / "models").mkdir()
    print(f"seed {SEED}")
    # a relative --problem path: the artefacts must not depend on this working directory
    run_cli("datagen", "--problem", "examples/models/planar_quadrotor.py", "--samples", 80, "--val", 20,
            "--seed", SEED, "--workers", 2, "--gamma", 0.1, "-o", work / "quad.npz", "--json", check=True, cwd=REPO)
    train = json.loads(run_cli("train", "--data", work / "quad.npz", "--seeds", 1, "--keep", 1, "--epochs", 40,
                               "--workers", 1, "-o", work / "models", "--json", check=True, cwd=elsewhere).stdout)
    run_cli("build", "--problem", QUAD, "--model", train["best"], "-o", work / "nh", check=True, cwd=elsewhere)
    return work, elsewhere, train


def test_problem_travels_as_data(quad):
    again = Problem.from_description(json.loads(json.dumps(quad.describe())))
    assert again.digest() == quad.digest()
    assert pickle.loads(pickle.dumps(quad)).digest() == quad.digest()
    x, u = np.linspace(-0.5, 0.5, 6), np.array([2.0, 3.0])
    np.testing.assert_array_equal(np.asarray(again.dynamics(x, u)), np.asarray(quad.dynamics(x, u)))
    np.testing.assert_allclose(quad.u_ref, [0.5 * 9.81 / 2] * 2)


def test_artefacts_embed_the_problem(pipeline, quad):
    work, _, train = pipeline
    data = load_dataset(work / "quad.npz")
    assert (data.horizon, data.tail) == (quad.short_horizon, quad.horizon - quad.short_horizon)
    assert data.split("train")[0].shape[1:] == (quad.horizon + 1, 6)
    assert data.meta["problem"] == str(QUAD.resolve())  # not the relative spelling
    assert data.problem().digest() == quad.digest()
    net = load_network(train["best"])
    assert Problem.from_description(net.metadata["problem_description"]).digest() == quad.digest()
    man = json.loads((work / "nh" / "manifest.json").read_text())
    assert man["problem_digest"] == quad.digest() and man["settings"]["problem"] == str(QUAD.resolve())
    assert (work / "nh" / man["network"]["file"]).is_file()


def test_c_and_python_closed_loops_and_verify_without_problem(pipeline, quad):
    work, elsewhere, train = pipeline
    c = json.loads(run_cli("simulate", "--backend", "c", "--build", work / "nh", "--steps", 30, "--json",
                           check=True, cwd=elsewhere).stdout)
    py = json.loads(run_cli("simulate", "--controller", c["controller"], "--model", train["best"], "--steps", 30, "--json",
                            check=True, cwd=elsewhere).stdout)
    assert c["problem"] == py["problem"] == "planar_quadrotor" and c["controller"] == "nh-soft"  # build's default
    assert c["steps_taken"] == py["steps_taken"] > 0
    assert abs(c["cost"] - py["cost"]) <= 1e-4 * abs(py["cost"])
    proc = run_cli("verify", work / "nh", "--steps", 30, cwd=elsewhere)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "max |u0_C - u0_Py| / max(1, |u0|)" in proc.stdout and "[N]" not in proc.stdout and "PASSED" in proc.stdout


def test_an_artefact_for_another_problem_is_refused(pipeline, quad):
    work, elsewhere, _ = pipeline
    for argv in (["verify", work / "nh"], ["simulate", "--backend", "c", "--build", work / "nh"],
                 ["report", work / "nh", "-o", elsewhere / "r"], ["train", "--data", work / "quad.npz", "-o", elsewhere / "m"]):
        proc = run_cli(*argv, "--problem", "pendulum", cwd=elsewhere)
        assert proc.returncode == 1, proc.stderr
        err = proc.stderr.strip()
        assert len(err.splitlines()) == 1 and quad.digest()[:12] in err and load_problem().digest()[:12] in err, err
    assert not (elsewhere / "r").exists() and not (elsewhere / "m").exists()  # refused before writing anything


DRIFT = """
import casadi as ca
from nhcodegen import Problem

def problem():
    # the drift (10) beats the input (|u| <= 1): from x = 0.95 the next state leaves the box
    return Problem(name="drift", state_names=("x",), input_names=("u",), input_units=("V",),
                   dynamics=lambda x, u: ca.vertcat(10 + u[0]), ts=0.1, Q=[1], R=[1],
                   x_lb=[-1], x_ub=[1], u_lb=[-1], u_ub=[1], u_ref=[0.3], x_init=[0.95],
                   horizon=5, short_horizon=3, steps=20)
"""


@pytest.fixture(scope="module")
def drift_build(tmp_path_factory):
    work = tmp_path_factory.mktemp("drift")
    (work / "drift.py").write_text(DRIFT)
    run_cli("build", "--problem", work / "drift.py", "--controller", "short", "-o", work / "short", check=True)
    return work


def test_safe_input_is_u_ref_on_both_sides(drift_build):
    from nhcodegen.bind import CController
    from nhcodegen.controllers import make_python_controller

    with CController(drift_build / "short") as c:
        problem = c.problem()
        u_c, info_c = c(problem.x_init)
    py, _ = make_python_controller(problem, "short", 3, 0, None)
    u_py, info_py = py(problem.x_init)
    assert not info_c.success and not info_py.success
    np.testing.assert_array_equal(u_c, [0.3])
    np.testing.assert_array_equal(u_py, [0.3])


def test_nothing_solved_fails_verify_and_prints_no_cost(drift_build, tmp_path):
    proc = run_cli("verify", drift_build / "short", cwd=tmp_path)
    assert proc.returncode == 3, proc.stdout + proc.stderr
    assert "FAILED" in proc.stdout and "solved_fraction" in proc.stdout and "only 0 of 1 compared steps (20 requested)" in proc.stdout
    assert "[N]" not in proc.stdout  # no pendulum unit on another model (the u0 row is scaled, unitless)
    sim = run_cli("simulate", "--backend", "c", "--build", drift_build / "short", cwd=tmp_path)
    assert sim.returncode == 0 and "INFEASIBLE at step 0" in sim.stdout and "none (no step taken)" in sim.stdout, sim.stdout
    js = json.loads(run_cli("simulate", "--backend", "c", "--build", drift_build / "short", "--json", cwd=tmp_path).stdout)
    assert js["steps_taken"] == 0 and js["cost"] is None
    checked = run_cli("simulate", "--backend", "c", "--build", drift_build / "short", "--check", cwd=tmp_path)
    assert checked.returncode == 3


def test_a_network_for_another_problem_is_refused(pipeline, quad):
    work, elsewhere, train = pipeline
    for argv in (["simulate", "--problem", "pendulum", "--controller", "nh", "--horizon", 6, "--tail", 14],
                 ["build", "--horizon", 6, "--tail", 14, "-o", elsewhere / "never"]):  # the default problem: pendulum
        proc = run_cli(*argv, "--model", train["best"], cwd=elsewhere)
        assert proc.returncode == 1 and quad.digest()[:12] in proc.stderr and load_problem().digest()[:12] in proc.stderr, proc.stderr
    assert not (elsewhere / "never").exists()


def test_notebook_problem_object_goes_to_spawned_workers(tmp_path):
    """A Problem made in-process (lambda dynamics, no file) is pickled into datagen's workers."""
    import casadi as ca

    from nhcodegen.dataset import DataSpec, generate

    p = Problem(name="notebook", state_names=("q", "dq"), input_names=("tau",), ts=0.1, Q=[1, 0.1], R=[0.1],
                dynamics=lambda x, u: ca.vertcat(x[1], -ca.sin(x[0]) + u[0]), x_lb=[-3, -3], x_ub=[3, 3],
                u_lb=[-2], u_ub=[2], x_init=[1, 0], x_ref=[0.5, 0], u_ref=[math.sin(0.5)], horizon=6, short_horizon=2)
    generate(DataSpec(p, 2, 4, 0.1, 20, 6, SEED), tmp_path / "nb.npz", workers=2, progress=False)
    data = load_dataset(tmp_path / "nb.npz")
    assert data.meta["problem"] == "notebook" and data.problem().digest() == p.digest()
    assert data.split("train")[0].shape == (20, 7, 2)


APP = r"""
#include <stdio.h>
#include "nhmpc.h"
int main(void)
{
    static const double x0[NHMPC_NX] = {1.5, 0.0, 0.0, 0.0, 0.0, 0.0};
    double u[NHMPC_NU];
    nhmpc_solver *s;
    nhmpc_info info;
    int status;
    if (nhmpc_init(&s) != NHMPC_OK) return 2;
    status = nhmpc_solve(s, x0, u, &info);
    printf("%d %d %.6f %.6f\n", status, NHMPC_NU, u[0], u[1]);
    nhmpc_free(s);
    return 0;
}
"""


def test_link_line_from_the_build_and_cmake_route(pipeline, quad, tmp_path):
    """A firmware-style program links with nothing but the build's pkg-config file; the
    top-level CMake takes a non-pendulum build and leaves the cart-pole example out."""
    import subprocess

    import shutil

    work = pipeline[0]
    moved = shutil.copytree(work / "nh", tmp_path / "moved")  # the file's paths are relative to itself
    pc = moved / "nhmpc.pc"
    flags = subprocess.run(["pkg-config", "--cflags", "--libs", str(pc)], capture_output=True, text=True, check=True).stdout.split()
    (tmp_path / "app.c").write_text(APP)
    subprocess.run(["cc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", str(tmp_path / "app.c"), *flags,
                    "-o", str(tmp_path / "app")], check=True, capture_output=True)
    status, nu, *u = subprocess.run([str(tmp_path / "app")], capture_output=True, text=True, check=True).stdout.split()
    assert status == "0" and nu == "2" and all(quad.u_lb[0] <= float(v) <= quad.u_ub[0] for v in u)
    conf = subprocess.run(["cmake", "-S", str(REPO), "-B", str(tmp_path / "cm"), f"-DNHMPC_BUILD_DIR={work / 'nh'}"],
                          capture_output=True, text=True)
    assert conf.returncode == 0, conf.stderr
    assert "examples/firmware skipped" in conf.stdout and "planar_quadrotor" in conf.stdout
    targets = subprocess.run(["cmake", "--build", str(tmp_path / "cm"), "--target", "help"], capture_output=True, text=True).stdout
    assert "main_nhmpc" in targets and "firmware_pendulum" not in targets


def test_reset_leaves_nothing_of_the_run_before(pipeline, quad):
    from conftest import assert_reset_is_a_new_handle

    work, _, _ = pipeline
    assert_reset_is_a_new_handle(work / "nh", quad)
