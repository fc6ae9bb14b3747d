"""Parameter schedules: the run-time parameters of a closed loop over time.

A schedule is a list of steps ``(time, name, value)``: each parameter keeps its nominal value
(``Problem.p_nominal``) until its first step, then the value of its latest step. The command
line spells it ``NAME=VALUE[@TIME],...`` (``p_ref=0.5@3``: 0.5 from t = 3 s on; no ``@TIME``:
from t = 0). Every value is checked against its box when the schedule is made.
"""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np

from .errors import NhError
from .problem import Problem

_ENTRY = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*=\s*([^@]+?)\s*(?:@\s*(.+?)\s*)?$")


@dataclasses.dataclass(frozen=True)
class Schedule:
    problem: Problem
    steps: tuple[tuple[float, str, float], ...] = ()  # (time [s], parameter name, value), sorted by time

    def __post_init__(self) -> None:
        p = self.problem
        steps = []
        for t, name, value in self.steps:
            if name not in p.parameters:
                known = ", ".join(p.parameters) if p.n_p else "none"
                raise NhError(f"--param {name}: problem {p.name!r} has no parameter {name!r} (its parameters: {known})")
            if not (isinstance(t, (int, float)) and math.isfinite(t) and t >= 0):
                raise NhError(f"--param {name}=...@{t}: the time must be a finite number of seconds >= 0")
            i = p.parameters.index(name)
            if not math.isfinite(value):
                raise NhError(f"--param {name}={value}: not a finite number; give a value in [{p.p_lb[i]:g}, {p.p_ub[i]:g}]")
            if not p.p_lb[i] <= value <= p.p_ub[i]:
                raise NhError(f"--param {name}={value}: outside its box [{p.p_lb[i]:g}, {p.p_ub[i]:g}]; choose a value inside it")
            steps.append((float(t), name, float(value)))
        # stable: two steps of one parameter at one time keep their order (the last one wins)
        object.__setattr__(self, "steps", tuple(sorted(steps, key=lambda s: s[0])))

    @property
    def empty(self) -> bool:
        return not self.steps

    def at(self, t: float) -> np.ndarray | None:
        """The parameters in force at time t (None for a problem without parameters)."""
        p = self.problem
        if not p.n_p:
            return None
        values = p.p_nominal.copy()
        for time, name, value in self.steps:
            if time <= t + 1e-9 * max(1.0, abs(t)):  # a step at 3 s applies to the sample at t = 3 s
                values[p.parameters.index(name)] = value
        return values

    def describe(self) -> list[dict]:
        return [{"time": t, "name": n, "value": v} for t, n, v in self.steps]


def parse_schedule(text: str | None, problem: Problem) -> Schedule:
    """``NAME=VALUE[@TIME],...`` as a Schedule (empty text: nominal values throughout)."""
    if text is None or not text.strip():
        return Schedule(problem)
    if not problem.n_p:
        raise NhError(f"--param {text}: problem {problem.name!r} has no run-time parameters; drop --param")
    steps = []
    for entry in text.split(","):
        m = _ENTRY.match(entry)
        if m is None:
            raise NhError(f"--param {entry.strip()!r}: expected NAME=VALUE or NAME=VALUE@TIME (e.g. "
                          f"{problem.parameters[0]}={problem.p_nominal[0]:g}@1), entries separated by commas")
        name, value, time = m.group(1), m.group(2), m.group(3)
        try:
            v = float(value)
        except ValueError:
            raise NhError(f"--param {entry.strip()}: {value!r} is not a number") from None
        try:
            t = 0.0 if time is None else float(time)
        except ValueError:
            raise NhError(f"--param {entry.strip()}: time {time!r} is not a number of seconds") from None
        steps.append((t, name, v))
    return Schedule(problem, tuple(steps))


def default_schedule(problem, steps: int):
    """Every parameter steps at half of the run, from its nominal value to halfway towards the
    farther bound of its box (pendulum_setpoint: p_ref 0 -> 0.5 m at 3 s): verify compares a
    change of parameters in a warm-started run, and training ranks its seeds by it."""
    if not problem.n_p:
        return Schedule(problem)
    t = (steps // 2) * problem.ts
    far = np.where(problem.p_ub - problem.p_nominal >= problem.p_nominal - problem.p_lb, problem.p_ub, problem.p_lb)
    return Schedule(problem, tuple((t, n, float(v)) for n, v in zip(problem.parameters, (problem.p_nominal + far) / 2)))
