"""Closed-loop harness: the real plant (RK4 of the model) under any controller.

The plant is integrated with the problem's own discrete step, never taken from the
solver's predicted iterate. The trajectory cost is

    J = sum_{t < T} (x_t - x_ref)' Q (x_t - x_ref) + (u_t - u_ref)' R (u_t - u_ref)

over the steps taken; the run stops at the first failed solve, and J sums the
steps before it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from .controllers import Controller
from .problem import Problem

# Violations below this are the solver's own tolerance (IPOPT relaxes bounds by
# bound_relax_factor = 1e-8 relative), not a controller crossing a bound.
BOUND_TOLERANCE = 1e-6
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


def final_deviation(problem: Problem, states: np.ndarray) -> float:
    """max-norm of x_T - x_ref: how far from the regulated point the closed loop ends."""
    return float(np.abs(np.asarray(states)[-1] - problem.x_ref).max())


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

    @property
    def steps_taken(self) -> int:
        return len(self.inputs)

    @property
    def feasible(self) -> bool:
        return self.first_failure_step is None

    @property
    def cost(self) -> float:
        p = self.problem
        x, u = self.states[: self.steps_taken] - p.x_ref, self.inputs - p.u_ref
        return float(np.einsum("ti,ij,tj->", x, p.Q, x) + np.einsum("ti,ij,tj->", u, p.R, u))

    @property
    def input_violation(self) -> np.ndarray:
        p = self.problem
        return np.maximum(0.0, np.maximum(self.inputs - p.u_ub, p.u_lb - self.inputs)).max(axis=1, initial=0.0) if self.steps_taken else np.zeros(0)

    @property
    def state_violation(self) -> np.ndarray:
        p = self.problem
        return np.maximum(0.0, np.maximum(self.states - p.x_ub, p.x_lb - self.states)).max(axis=1, initial=0.0)

    def summary(self, **extra: Any) -> dict[str, Any]:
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
            "bounds_respected": bool(max(self.input_violation.max(initial=0.0), self.state_violation.max(initial=0.0)) <= BOUND_TOLERANCE),
            "final_state": self.states[-1].tolist(),
            "final_state_norm": final_deviation(self.problem, self.states),
            "stabilised": final_deviation(self.problem, self.states) < STABILISED_TOL,
        }


def run_closed_loop(problem: Problem, controller: Controller, *, steps: int | None = None,
                    x_init: np.ndarray | None = None, progress: bool = False,
                    stop_on_failure: bool = True) -> ClosedLoop:
    steps = problem.steps if steps is None else steps
    x = np.array(problem.x_init if x_init is None else x_init, dtype=float)
    plant = problem.step_function()
    controller.reset()
    states, inputs, times, iters, statuses = [x.copy()], [], [], [], []
    failure = None
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps, desc=f"{controller.name} [{controller.backend}]", unit="step", leave=False)
    try:
        for t in range(steps):
            u, info = controller(x)
            times.append(info.solve_time)
            iters.append(info.iterations)
            statuses.append(info.status)
            if not info.success:
                failure = t
                if stop_on_failure:
                    break
            u = np.asarray(u, dtype=float).reshape(problem.nu)
            x = np.asarray(plant(x, u)).reshape(-1)
            states.append(x.copy())
            inputs.append(u.copy())
            if bar:
                bar.update()
    finally:
        if bar:
            bar.close()
    return ClosedLoop(problem, controller.name, controller.backend, steps, np.array(states),
                      np.array(inputs).reshape(-1, problem.nu), np.array(times), np.array(iters, dtype=int),
                      statuses, failure)
