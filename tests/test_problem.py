import math

import casadi as ca
import numpy as np
import pytest

from conftest import REPO
from nhcodegen.errors import ProblemError
from nhcodegen.problem import Problem, load_problem
from nhcodegen.problems.pendulum import problem as pendulum_problem


def numpy_cartpole(x, F, M=1.0, m=0.1, l=0.8, g=9.81):
    p, th, v, om = x
    mu2 = M + m - m * np.cos(th) ** 2
    return np.array([v, om, (-l * m * np.sin(th) * om**2 + F + g * m * np.cos(th) * np.sin(th)) / mu2,
                     (-l * m * np.cos(th) * np.sin(th) * om**2 + F * np.cos(th) + (M + m) * g * np.sin(th)) / (l * mu2)])


def numpy_rk4(x, F, ts=0.02, substeps=4):
    h = ts / substeps
    for _ in range(substeps):
        k1 = numpy_cartpole(x, F)
        k2 = numpy_cartpole(x + h / 2 * k1, F)
        k3 = numpy_cartpole(x + h / 2 * k2, F)
        k4 = numpy_cartpole(x + h * k3, F)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def test_pendulum_step_matches_independent_numpy_rk4(pendulum):
    step = pendulum.step_function()
    rng = np.random.default_rng(0)
    for _ in range(50):
        x = rng.uniform(pendulum.x_lb / 2, pendulum.x_ub / 2)
        F = rng.uniform(-80, 80)
        np.testing.assert_allclose(np.asarray(step(x, F)).ravel(), numpy_rk4(x, F), rtol=1e-12, atol=1e-12)


def _count_ops(fn: ca.Function, op: int) -> int:
    return sum(fn.instruction_id(k) == op for k in range(fn.n_instructions()))


@pytest.mark.parametrize("model", ["pendulum", "quadrotor"])
def test_step_evaluates_each_shared_term_once(pendulum, model):
    """The pendulum's equations write sin(theta) and cos(theta) four times each; the step
    evaluates each once per RK4 stage (16 in a step of 4 substeps, not 64), with the same values,
    bit for bit, as the equations written out. The same on the quadrotor (once each already)."""
    problem = pendulum if model == "pendulum" else load_problem(str(REPO / "examples/models/planar_quadrotor.py"))
    step = problem.step_function()
    evaluations = 4 * problem.substeps
    assert _count_ops(step, ca.OP_SIN) == evaluations and _count_ops(step, ca.OP_COS) == evaluations
    x, u = ca.SX.sym("x", problem.nx), ca.SX.sym("u", problem.nu)
    h, xk = problem.ts / problem.substeps, x
    for _ in range(problem.substeps):  # the RK4 of Problem.step_function, every term as written
        k1 = problem.dynamics(xk, u)
        k2 = problem.dynamics(xk + h / 2 * k1, u)
        k3 = problem.dynamics(xk + h / 2 * k2, u)
        k4 = problem.dynamics(xk + h * k3, u)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    written = ca.Function("written", [x, u], [xk])
    if model == "pendulum":
        assert _count_ops(written, ca.OP_SIN) == 4 * evaluations
    rng = np.random.default_rng(5)
    print("seed 5")
    for _ in range(20):
        xv, uv = rng.uniform(problem.x_lb / 2, problem.x_ub / 2), rng.uniform(problem.u_lb, problem.u_ub)
        np.testing.assert_array_equal(np.asarray(step(xv, uv)), np.asarray(written(xv, uv)))


def test_pendulum_defaults(pendulum):
    assert pendulum.nx == 4 and pendulum.nu == 1
    assert pendulum.ts == 0.02 and pendulum.substeps == 4
    np.testing.assert_array_equal(np.diag(pendulum.Q), [1, 1, 1e-5, 1e-5])
    np.testing.assert_array_equal(pendulum.x_ub, [2, 6 * math.pi, 10, 10])
    np.testing.assert_array_equal(pendulum.x_init, [0, math.pi, 0, 0])


def _kwargs(**changes):
    base = dict(name="toy", state_names=("a", "b"), input_names=("u",), dynamics=lambda x, u: ca.vertcat(x[1], u[0]),
                ts=0.1, Q=[1, 1], R=[1], x_lb=[-1, -1], x_ub=[1, 1], u_lb=[-1], u_ub=[1], x_init=[0.5, 0])
    base.update(changes)
    return base


@pytest.mark.parametrize("changes, field", [
    (dict(Q=[1, 1, 1]), "problem.Q"),
    (dict(Q=[1, -1]), "problem.Q"),
    (dict(R=[-1e-3]), "problem.R"),
    (dict(P=[[1, 2], [0, 1]]), "problem.P"),
    (dict(x_lb=[2, -1]), "problem.x_lb"),
    (dict(u_lb=[1], u_ub=[-1]), "problem.u_lb"),
    (dict(dynamics=42), "problem.dynamics"),
    (dict(dynamics=lambda x, u: ca.vertcat(x[0])), "problem.dynamics"),
    (dict(x_init=[float("nan"), 0]), "problem.x_init"),
    (dict(Q=[float("nan"), 1]), "problem.Q"),
    (dict(ts=-0.1), "problem.ts"),
    (dict(ts=float("nan")), "problem.ts"),
    (dict(substeps=0), "problem.substeps"),
    (dict(horizon=0), "problem.horizon"),
    (dict(name="my model"), "problem.name"),
    (dict(state_names=("a", "b-c")), "problem.state_names"),
    (dict(state_names=("a", "a")), "problem.state_names"),
    (dict(x_init=[0.5]), "problem.x_init"),
    (dict(u_lb=[-math.inf]), "problem.u_lb"),
    (dict(dynamics=lambda x, u: 1 / 0), "problem.dynamics"),
    (dict(x_init=[1.5, 0]), "problem.x_init"),
    (dict(x_ref=[0, float("nan")]), "problem.x_ref"),
    (dict(u_ref=[float("inf")]), "problem.u_ref"),
    (dict(input_units=("N", "m")), "problem.input_units"),
])
def test_invalid_definitions_name_the_field(changes, field):
    with pytest.raises(ProblemError) as exc:
        Problem(**_kwargs(**changes))
    message = str(exc.value)
    assert message.startswith(field), message
    assert "\n" not in message


def test_numeric_only_dynamics_say_use_casadi():
    """math.sin on a CasADi symbol does not raise: it yields NaN, which must be named as such."""
    for dyn in (lambda x, u: ca.vertcat(x[1], math.sin(x[0]) + u[0]), lambda x, u: ca.vertcat(x[1], np.float64(x[0]) + u[0])):
        with pytest.raises(ProblemError) as exc:
            Problem(**_kwargs(dynamics=dyn))
        assert "use CasADi functions" in str(exc.value) and "math" in str(exc.value), exc.value


@pytest.mark.parametrize("dyn, where", [
    (lambda x, u: ca.vertcat(x[1], ca.sqrt(x[0] + 0.5) + u[0]), "box"),         # NaN for a < -0.5: in both boxes
    (lambda x, u: ca.vertcat(x[1], ca.log(1 + 100 * x[0] ** 2) * u[0]), None),  # finite everywhere: passes
    (lambda x, u: ca.vertcat(x[1], ca.sqrt(x[0] ** 2 + x[1] ** 2) + u[0]), "derivative"),  # finite; derivative NaN at 0
])
def test_dynamics_probed_across_the_boxes(dyn, where):
    if where is None:
        Problem(**_kwargs(dynamics=dyn))
        return
    with pytest.raises(ProblemError) as exc:
        Problem(**_kwargs(dynamics=dyn, x_init=[0.0, 0.0]))
    assert str(exc.value).startswith("problem.dynamics") and where in str(exc.value), exc.value


def test_reference_defaults_and_deviation_cost():
    p = Problem(**_kwargs())
    np.testing.assert_array_equal(p.x_ref, [0, 0])
    np.testing.assert_array_equal(p.u_ref, [0])
    q = Problem(**_kwargs(x_ref=[0.2, 0], u_ref=[0.5], Q=[2, 1], R=[3]))
    np.testing.assert_array_equal(q.sample_center, [0.2, 0])  # data are drawn around the reference
    assert q.stage_cost(np.array([0.2, 0]), np.array([0.5])) == 0.0
    assert q.stage_cost(np.array([0.7, 1]), np.array([0.0])) == pytest.approx(2 * 0.25 + 1 + 3 * 0.25)


def test_description_round_trip_and_version(pendulum):
    import json
    import pickle

    d = json.loads(json.dumps(pendulum.describe()))
    assert Problem.from_description(d).digest() == pendulum.digest()
    assert pickle.loads(pickle.dumps(pendulum)).digest() == pendulum.digest()
    for bad, fragment in ((dict(d, format_version=99), "version 99"), ({"name": "x"}, "no nhcodegen problem"),
                          (dict(d, dynamics="garbage"), "cannot be read")):
        with pytest.raises(ProblemError, match=fragment):
            Problem.from_description(bad, source="data set d.npz")


def test_valid_toy_problem_and_digest():
    a, b = Problem(**_kwargs()), Problem(**_kwargs())
    assert a.digest() == b.digest()
    assert a.digest() != Problem(**_kwargs(ts=0.2)).digest()


def test_user_model_file_loads(tmp_path):
    from pathlib import Path

    example = Path(__file__).resolve().parents[1] / "examples" / "models" / "torque_pendulum.py"
    prob = load_problem(str(example))
    assert prob.name == "torque_pendulum" and prob.nx == 2


@pytest.mark.parametrize("body, fragment", [
    ("raise RuntimeError('boom')", "importing the model file raised RuntimeError: boom"),
    ("x = 1", "must define a function problem()"),
    ("def problem():\n    return 3", "returned int"),
    ("def problem():\n    raise ValueError('bad')", "problem() raised ValueError: bad"),
])
def test_bad_model_files(tmp_path, body, fragment):
    f = tmp_path / "model.py"
    f.write_text(body + "\n")
    with pytest.raises(ProblemError) as exc:
        load_problem(str(f))
    assert fragment in str(exc.value)


def test_missing_model_file():
    with pytest.raises(ProblemError, match="no such file"):
        load_problem("/nonexistent/model.py")


def test_builtin_is_same_as_module(pendulum):
    assert pendulum_problem().digest() == pendulum.digest()
