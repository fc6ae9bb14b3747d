"""Closed-loop harness: the real plant (RK4 of the model) under any controller.

The plant is integrated with the problem's own discrete step, never taken from the
solver's predicted iterate. The trajectory cost is

    J = sum_{t < T} (x_t - x_ref)' Q (x_t - x_ref) + (u_t - u_ref)' R (u_t - u_ref)

over the steps taken; the run stops at the first failed solve, and J sums the
steps before it. With run-time parameters (a :class:`~nhcodegen.parameters.Schedule`), the
controller gets the parameters in force at each step before it solves, the plant runs with
them, and x_ref, u_ref are the references at them.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from .controllers import Controller
from .errors import NhError
from .ocp import X0_BOUND_TOL, outside_box
from .parallel import progress_bar
from .problem import Problem

# A value is in its box to the tolerance a controller accepts its x0 with: BOUND_TOLERANCE times
# max(1, |bound|) (ocp.outside_box). IPOPT meets bounds and dynamics to a relative accuracy, and a
# state that rides a bound keeps that small excess, since each solve starts from x0 projected onto
# the box (the pendulum's rate, bounded by 10, rode its bound 1.2e-6 outside): the solver's
# tolerance, not a controller crossing a bound.
BOUND_TOLERANCE = X0_BOUND_TOL
# The fields of ClosedLoop.summary: a closed loop cached with another format is run again.
SUMMARY_FORMAT = 2
# A closed loop is "stabilised" when its final state lies within this of the reference x_ref
# in every component (the paper's 5 s swing-up ends within 1e-3 of it).
STABILISED_TOL = 0.05


def solve_time_stats(ms) -> dict[str, Any]:
    """Statistics of per-step solve times [ms], the one definition every table and report uses.
    ``max_after_first``: step 0 is a cold start, which firmware can take before its first deadline."""
    ms = np.asarray(ms, dtype=float).reshape(-1)
    if ms.size == 0:
        return {"n": 0, **{k: None for k in ("mean", "std", "min", "median", "p95", "p99", "max", "max_after_first")}}
    return {"n": int(ms.size), "mean": float(ms.mean()), "std": float(ms.std()), "min": float(ms.min()),
            "median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)), "p99": float(np.percentile(ms, 99)),
            "max": float(ms.max()), "max_after_first": float(ms[1:].max()) if ms.size > 1 else None}


def final_deviation(problem: Problem, states: np.ndarray, params: np.ndarray | None = None) -> float:
    """max-norm of x_T - x_ref (at the parameters in force at the end): how far from the
    regulated point the closed loop ends."""
    return float(np.abs(np.asarray(states)[-1] - problem.reference_at(params)[0]).max())


@dataclasses.dataclass
class ClosedLoop:
    problem: Problem
    controller: str
    backend: str
    steps: int
    states: np.ndarray  # (steps_taken + 1, nx): x_0 .. x_T
    inputs: np.ndarray  # (steps_taken, nu)
    solve_time: np.ndarray  # (attempted,) seconds, including the failed solve if any
    iterations: np.ndarray
    statuses: list[str]
    first_failure_step: int | None
    parameters: np.ndarray | None = None  # (steps_taken + 1, n_p): in force at x_0 .. x_T (problems with parameters)
    # (attempted,) seconds of the solving thread's CPU time per solve (SolveInfo.cpu_time): the wall
    # clock of solve_time also counts the time the machine held the thread
    solve_cpu_time: np.ndarray | None = None

    @property
    def steps_taken(self) -> int:
        return len(self.inputs)

    @property
    def feasible(self) -> bool:
        return self.first_failure_step is None

    def references(self) -> tuple[np.ndarray, np.ndarray]:
        """x_ref and u_ref in force at each state x_0 .. x_T (constant without parameters)."""
        p, n = self.problem, len(self.states)
        if self.parameters is None:
            return np.tile(p.x_ref, (n, 1)), np.tile(p.u_ref, (n, 1))
        refs = [p.reference_at(q) for q in self.parameters]
        return np.array([r[0] for r in refs]), np.array([r[1] for r in refs])

    @property
    def final_parameters(self) -> np.ndarray | None:
        return None if self.parameters is None else self.parameters[-1]

    @property
    def cost(self) -> float:
        p = self.problem
        if self.parameters is None:
            x, u = self.states[: self.steps_taken] - p.x_ref, self.inputs - p.u_ref
        else:
            x_ref, u_ref = self.references()
            x, u = self.states[: self.steps_taken] - x_ref[: self.steps_taken], self.inputs - u_ref[: self.steps_taken]
        return float(np.einsum("ti,ij,tj->", x, p.Q, x) + np.einsum("ti,ij,tj->", u, p.R, u))

    @property
    def input_violation(self) -> np.ndarray:
        p = self.problem
        return np.maximum(0.0, np.maximum(self.inputs - p.u_ub, p.u_lb - self.inputs)).max(axis=1, initial=0.0) if self.steps_taken else np.zeros(0)

    @property
    def state_violation(self) -> np.ndarray:
        p = self.problem
        return np.maximum(0.0, np.maximum(self.states - p.x_ub, p.x_lb - self.states)).max(axis=1, initial=0.0)

    @property
    def inputs_in_bounds(self) -> bool:
        return not outside_box(self.inputs, self.problem.u_lb, self.problem.u_ub).any()

    @property
    def states_in_bounds(self) -> bool:
        return not outside_box(self.states, self.problem.x_lb, self.problem.x_ub).any()

    def summary(self, **extra: Any) -> dict[str, Any]:
        inputs_in, states_in = self.inputs_in_bounds, self.states_in_bounds
        return {
            "controller": self.controller,
            "backend": self.backend,
            **extra,
            "steps": self.steps,
            "steps_taken": self.steps_taken,
            "feasible": self.feasible,
            "first_failure_step": self.first_failure_step,
            "first_failure_time": None if self.feasible else self.first_failure_step * self.problem.ts,
            "cost": self.cost,
            "solve_ms": solve_time_stats(self.solve_time * 1e3),
            "iterations": {"total": int(self.iterations.sum()), "max": int(self.iterations.max(initial=0))},
            "max_input_violation": float(self.input_violation.max(initial=0.0)),
            "max_state_violation": float(self.state_violation.max(initial=0.0)),
            "max_bound_violation": float(max(self.input_violation.max(initial=0.0), self.state_violation.max(initial=0.0))),
            "bound_tolerance": BOUND_TOLERANCE,
            "inputs_in_bounds": inputs_in,
            "states_in_bounds": states_in,
            "bounds_respected": inputs_in and states_in,
            "final_state": self.states[-1].tolist(),
            "final_state_norm": final_deviation(self.problem, self.states, self.final_parameters),
            "stabilised": final_deviation(self.problem, self.states, self.final_parameters) < STABILISED_TOL,
            **({} if self.parameters is None else {"final_parameters": dict(zip(self.problem.parameters,
                                                                               self.final_parameters.tolist()))}),
        }


def run_closed_loop(problem: Problem, controller: Controller, *, steps: int | None = None,
                    x_init: np.ndarray | None = None, progress: bool = False,
                    stop_on_failure: bool = True, schedule=None) -> ClosedLoop:
    """``schedule``: the run-time parameters over time (a parameters.Schedule; None: nominal
    throughout); for a problem without parameters it must be None or empty."""
    from .parameters import Schedule

    steps = problem.steps if steps is None else steps
    x = np.array(problem.x_init if x_init is None else x_init, dtype=float)
    schedule = schedule or Schedule(problem)
    if not problem.n_p and not schedule.empty:
        raise NhError(f"parameter schedule: problem {problem.name!r} has no run-time parameters")
    plant = problem.plant()
    controller.reset()
    params = schedule.at(0.0)
    if params is not None:
        controller.set_parameters(params)
    states, inputs, times, cpu_times, iters, statuses = [x.copy()], [], [], [], [], []
    in_force = [params]
    failure = None
    with progress_bar(progress, steps, f"{controller.name} [{controller.backend}]", "step", leave=False) as bar:
        for t in range(steps):
            now = schedule.at(t * problem.ts)
            if params is not None and not np.array_equal(now, params):
                params = now
                controller.set_parameters(params)
            u, info = controller(x)
            cpu_times.append(info.cpu_time)
            times.append(info.solve_time)
            iters.append(info.iterations)
            statuses.append(info.status)
            if not info.success:
                failure = t
                if stop_on_failure:
                    break
            u = np.asarray(u, dtype=float).reshape(problem.nu)
            x = plant(x, u, params)
            in_force.append(None if params is None else schedule.at((t + 1) * problem.ts))  # at the time of x
            states.append(x.copy())
            inputs.append(u.copy())
            if bar:
                bar.update()
    return ClosedLoop(problem, controller.name, controller.backend, steps, np.array(states),
                      np.array(inputs).reshape(-1, problem.nu), np.array(times), np.array(iters, dtype=int),
                      statuses, failure, None if params is None else np.array(in_force), np.array(cpu_times))
