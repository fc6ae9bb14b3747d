"""The paper's reference figures with the pure-Python backend (baseline J 105.23, short horizon infeasible at step 69)."""

import numpy as np
import pytest

from nhcodegen.controllers import PythonMPC, SolveInfo
from nhcodegen.ocp import OCP, OCPSpec
from nhcodegen.simulate import run_closed_loop


def test_baseline_swings_up_with_paper_cost(baseline_loop):
    s = baseline_loop  # conftest: the closed loop of `simulate --controller baseline --horizon 30`
    assert s["feasible"] and s["steps_taken"] == 250
    assert abs(s["cost"] - 105.23) < 0.005  # the paper's two decimals (measured 105.2256)
    assert max(abs(v) for v in s["final_state"]) < 0.01
    assert s["max_input_violation"] == 0.0
    assert s["max_state_violation"] < 1e-6


def test_short_horizon_fails_at_step_69(short_loop):
    s = short_loop
    assert not s["feasible"]
    assert s["first_failure_step"] == 69 and s["steps_taken"] == 69
    assert abs(s["first_failure_time"] - 1.38) < 1e-9
    assert abs(s["cost"] - 203.67) < 0.005  # the paper's two decimals


class Scripted:
    """A fake controller: fixed inputs, fails at a chosen step."""

    name, backend = "scripted", "test"

    def __init__(self, inputs, fail_at=None):
        self.inputs, self.fail_at, self.t = inputs, fail_at, 0

    def reset(self):
        self.t = 0

    def __call__(self, x):
        t, self.t = self.t, self.t + 1
        return np.array([self.inputs[t]]), SolveInfo(t != self.fail_at, "x", 1, 0.001)


def test_cost_formula_counts_steps_before_failure(pendulum):
    r = run_closed_loop(pendulum, Scripted([1.0, -2.0, 3.0, 0.0], fail_at=3), steps=4)
    expected = sum(r.states[t] @ pendulum.Q @ r.states[t] + pendulum.R[0, 0] * r.inputs[t, 0] ** 2 for t in range(3))
    assert r.steps_taken == 3 and r.first_failure_step == 3
    assert r.cost == pytest.approx(expected, rel=1e-14)
    # x_0 is the hanging state: its cost pi^2 is part of J
    assert r.cost > np.pi**2


def test_plant_is_integrated_not_taken_from_solver(pendulum):
    r = run_closed_loop(pendulum, Scripted([5.0, 5.0]), steps=2)
    step = pendulum.step_function()
    x1 = np.asarray(step(pendulum.x_init, 5.0)).ravel()
    np.testing.assert_allclose(r.states[1], x1, rtol=0, atol=0)


def test_bound_violations_are_recorded(pendulum):
    r = run_closed_loop(pendulum, Scripted([100.0]), steps=1)
    assert r.input_violation[0] == pytest.approx(20.0)
    assert not r.inputs_in_bounds and not r.summary()["bounds_respected"]


def test_a_bound_holds_to_the_tolerance_relative_to_its_size():
    """The tolerance a controller accepts its x0 with: 1e-6 times max(1, |bound|), per component."""
    from nhcodegen.ocp import outside_box

    lb, ub = np.array([-1.0, -10.0, -0.5]), np.array([0.5, 10.0, np.inf])
    inside = [[0.5 + 0.9e-6, 10 + 9e-6, 1e300], [-1 - 0.9e-6, -10 - 9e-6, 0.0]]
    outside = [[0.5 + 1.1e-6, 0.0, 0.0], [0.0, 10 + 1.1e-5, 0.0], [0.0, 0.0, -0.5 - 1.1e-6]]
    assert not outside_box(inside, lb, ub).any()
    assert outside_box(outside, lb, ub).all()
    assert outside_box([[np.nan, 0.0, 0.0]], lb, ub).all()  # a NaN state is not in any box


def test_second_model_runs_through_the_same_code():
    from pathlib import Path

    from nhcodegen.problem import load_problem

    prob = load_problem(str(Path(__file__).resolve().parents[1] / "examples" / "models" / "torque_pendulum.py"))
    r = run_closed_loop(prob, PythonMPC(OCP(prob, OCPSpec("baseline", prob.horizon))))
    assert r.feasible
    assert np.abs(r.states[-1]).max() < 0.01  # N = 60 swings it up
