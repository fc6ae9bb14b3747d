import functools
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
NHCODEGEN = [sys.executable, "-m", "nhcodegen.cli"]


def run_cli(*args, check=False, cwd=None, timeout=900):
    proc = subprocess.run([*NHCODEGEN, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=timeout,
                          env={**os.environ, "PYTHONWARNINGS": "ignore"})
    if check and proc.returncode != 0:
        raise AssertionError(f"nhcodegen {' '.join(map(str, args))} failed ({proc.returncode}):\n{proc.stderr}")
    return proc


@pytest.fixture(scope="session")
def pendulum():
    from nhcodegen.problem import load_problem

    return load_problem("pendulum")


# ---- artefacts shared by the whole run -------------------------------------------------
# pytest-xdist gives each worker its own session, so a plain session fixture would build once
# per worker. These are made once per suite run, by whichever worker asks first, under a file
# lock in the directory all workers share (xdist's pattern: the parent of each worker's base
# temporary directory), and keyed on the arguments and the content of every source file they
# are made from, so that no artefact of other code is ever served.
SOURCES = ("nhcodegen", "templates", "c_runtime", "cmake")


@functools.lru_cache(maxsize=None)
def source_digest() -> str:
    h = hashlib.sha256()
    for top in SOURCES:
        for path in sorted((REPO / top).rglob("*")):
            if path.is_file() and "__pycache__" not in path.parts:
                h.update(str(path.relative_to(REPO)).encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def shared(tmp_path_factory, name: str, make, *args) -> Path:
    """``make(path)`` once per suite run for ``args`` and this source tree; the path it filled."""
    from filelock import FileLock

    base = tmp_path_factory.getbasetemp()
    root = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "shared"
    root.mkdir(exist_ok=True)
    key = hashlib.sha256(json.dumps([name, [str(a) for a in args], source_digest()]).encode()).hexdigest()[:16]
    path, done = root / f"{name}-{key}", root / f"{name}-{key}.done"
    with FileLock(str(root / f"{name}-{key}.lock")):
        if not done.exists():
            shutil.rmtree(path, ignore_errors=True)  # what a failed attempt left
            make(path)
            done.touch()
    return path


def _build(*args):
    def make(out):
        from nhcodegen.bind import compile_module

        run_cli("build", *args, "-o", out, check=True)
        compile_module(out)  # its cffi module too, now: no test compiles one into the shared directory
    return make


def _simulate_json(*args):
    def make(out):
        out.mkdir()
        (out / "summary.json").write_text(run_cli("simulate", *args, "--json", check=True).stdout)
    return make


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory):
    """A small Phi_gamma data set (the same code as the paper-size run)."""
    from nhcodegen.dataset import DataSpec, generate

    def make(out):
        out.mkdir()
        generate(DataSpec("pendulum", 8, 22, 0.25, 600, 200, 3), out / "small.npz", workers=2, progress=False)

    return shared(tmp_path_factory, "small_dataset", make) / "small.npz"


@pytest.fixture(scope="session")
def nh_build(tmp_path_factory):
    """The default (8, 22) neural horizon controller (nh-soft: its tail bounds as a penalty),
    built with the shipped network (read-only: copy it to change it)."""
    args = ("--horizon", 8, "--tail", 22)
    return shared(tmp_path_factory, "nh_build", _build(*args), *args)


@pytest.fixture(scope="session")
def nh_hard_build(tmp_path_factory):
    """The paper's (8, 22) neural horizon controller: hard tail-bound rows, solved lazily (read-only)."""
    args = ("--controller", "nh", "--horizon", 8, "--tail", 22)
    return shared(tmp_path_factory, "nh_hard_build", _build(*args), *args)


@pytest.fixture(scope="session")
def short_build(tmp_path_factory):
    """The short M = 8 controller: the cheapest build, with the same C API (read-only: copy it to change it)."""
    args = ("--controller", "short", "--horizon", 8)
    return shared(tmp_path_factory, "short_build", _build(*args), *args)


def _reference_loop(tmp_path_factory, name, *args):
    path = shared(tmp_path_factory, name, _simulate_json(*args), *args)
    return json.loads((path / "summary.json").read_text())


@pytest.fixture(scope="session")
def baseline_loop(tmp_path_factory):
    """The paper's baseline N = 30, pure Python, 250 steps: ``simulate --json``'s summary."""
    return _reference_loop(tmp_path_factory, "baseline_loop", "--controller", "baseline", "--horizon", 30,
                           "--backend", "python", "--steps", 250)


@pytest.fixture(scope="session")
def short_loop(tmp_path_factory):
    """The short horizon M = 8, pure Python, 250 steps (it fails at step 69)."""
    return _reference_loop(tmp_path_factory, "short_loop", "--controller", "short", "--horizon", 8,
                           "--backend", "python", "--steps", 250)


@pytest.fixture(scope="session")
def nh_python_loop(tmp_path_factory):
    """The default (8, 22) neural horizon controller with the shipped network, pure Python, the problem's steps."""
    from nhcodegen.variants import DEFAULT

    return _reference_loop(tmp_path_factory, "nh_python_loop", "--controller", DEFAULT, "--horizon", 8, "--tail", 22)


def pytest_report_header(config):
    return ("randomised tests use fixed seeds (in each test; the fuzz gate: tests/test_reliability.py FUZZ_SEED); "
            "no assertion depends on wall-clock time")


RESET_SEED = 23


def assert_reset_is_a_new_handle(build_dir, problem, steps: int = 40) -> None:
    """A closed loop after another one and a reset equals the same loop on a new handle, bit for
    bit: nothing an earlier run left in the handle (warm start, solver set-up, scaling) leaks."""
    import numpy as np

    from nhcodegen.bind import CController
    from nhcodegen.simulate import run_closed_loop

    rng = np.random.default_rng(RESET_SEED)
    print(f"seed {RESET_SEED}")
    lo, hi = problem.sample_center - problem.sample_halfwidth, problem.sample_center + problem.sample_halfwidth
    x_a, x_b = rng.uniform(lo, hi), rng.uniform(lo, hi)
    with CController(build_dir) as fresh:
        alone = run_closed_loop(problem, fresh, steps=steps, x_init=x_a, stop_on_failure=False)
    with CController(build_dir) as used:
        run_closed_loop(problem, used, steps=steps, x_init=x_b, stop_on_failure=False)
        again = run_closed_loop(problem, used, steps=steps, x_init=x_a, stop_on_failure=False)
    assert alone.iterations.sum() > 0
    np.testing.assert_array_equal(again.states, alone.states)
    np.testing.assert_array_equal(again.iterations, alone.iterations)


def assert_solve_max_iter_cuts_the_runs_as_python_does(c, make_twin, x0, params=None) -> None:
    """A first solve with cold_starts 4 and solve_max_iter ending inside its second run: the C
    controller and the Python twin (``make_twin(**options)``) both stop there, at exactly
    solve_max_iter iterations, and keep the first run's plan (the second cut short, the others
    not made)."""
    import numpy as np

    def twin(**options):
        t = make_twin(**options)
        if params is not None:
            t.set_parameters(params)
        return t

    free = twin(cold_starts=4, solve_max_iter=10**8)
    each = [free.solve(x0, free.ocp.cold_guess(x0, g, free.params), cold=True)[1] for g in range(2)]
    assert all(i.success for i in each) and each[1].iterations >= 4, each
    budget = each[0].iterations + each[1].iterations // 2
    print(f"runs of {[i.iterations for i in each]} iterations; solve_max_iter {budget}")
    c.reset()
    assert c.set_option("solve_max_iter", 0) == 23  # NHMPC_INVALID_OPTION: at least one iteration
    assert c.set_option("cold_starts", 4) == 0 and c.set_option("solve_max_iter", budget) == 0
    u, info = c(x0)
    u_py, info_py = twin(cold_starts=4, solve_max_iter=budget)(x0)
    assert info.success and info_py.success
    assert info.iterations == info_py.iterations == budget
    assert info_py.objective == pytest.approx(each[0].objective, rel=1e-12)
    assert info.objective == pytest.approx(info_py.objective, rel=1e-7)
    np.testing.assert_allclose(u, u_py, atol=1e-5)
    unbounded = free(x0)[1]
    assert unbounded.iterations > budget  # without the bound the solve makes all four runs


NARROW_TRACK = """import dataclasses
from nhcodegen.problems.pendulum import problem as pendulum


def problem():
    p = pendulum()
    return dataclasses.replace(p, name="narrow_track", x_lb=[-1.2, *list(p.x_lb)[1:]], x_ub=[1.2, *list(p.x_ub)[1:]])
"""


def narrow_track(directory):
    """The pendulum on a track of |p| <= 1.2 (its tail predictions leave the box, so tail bounds
    act), with the shipped pendulum network relabelled for it: the same dynamics, costs and
    horizons, only the box differs, so the network is the pendulum's own. Returns the model file
    and the network file."""
    from nhcodegen.network import load_network
    from nhcodegen.problem import load_problem

    model = directory / "narrow_track.py"
    model.write_text(NARROW_TRACK)
    problem = load_problem(str(model))
    net = load_network(REPO / "nhcodegen" / "data" / "pendulum_state_8_22.npz", kind="state")
    net.metadata.update(problem=problem.name, problem_digest=problem.digest(), problem_description=problem.describe())
    return model, net.save(directory / "narrow_track_state_8_22.npz")
