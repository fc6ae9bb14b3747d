"""A model that is not the pendulum, through the whole pipeline, from another directory.

The planar quadrotor (examples/models/planar_quadrotor.py) has 6 states, 2 inputs and a
non-zero equilibrium input (u_ref = m g / 2 per rotor). Every command after datagen runs
in an unrelated working directory without --problem: the problem travels inside the data
set, the network and the build. Small sizes (80 + 20 samples, 1 seed, 40 epochs, 30 steps).
"""

import json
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
    py = json.loads(run_cli("simulate", "--controller", "nh", "--model", train["best"], "--steps", 30, "--json",
                            check=True, cwd=elsewhere).stdout)
    assert c["problem"] == py["problem"] == "planar_quadrotor"
    assert c["steps_taken"] == py["steps_taken"] > 0
    assert abs(c["cost"] - py["cost"]) <= 1e-4 * abs(py["cost"])
    proc = run_cli("verify", work / "nh", "--steps", 30, cwd=elsewhere)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "max |u0_C - u0_Py| [N]" in proc.stdout and "PASSED" in proc.stdout


def test_an_artefact_for_another_problem_is_refused(pipeline, quad):
    work, elsewhere, _ = pipeline
    for argv in (["verify", work / "nh"], ["simulate", "--backend", "c", "--build", work / "nh"],
                 ["train", "--data", work / "quad.npz", "-o", elsewhere / "m"]):
        proc = run_cli(*argv, "--problem", "pendulum", cwd=elsewhere)
        assert proc.returncode == 1, proc.stderr
        err = proc.stderr.strip()
        assert len(err.splitlines()) == 1 and quad.digest()[:12] in err and load_problem().digest()[:12] in err, err
