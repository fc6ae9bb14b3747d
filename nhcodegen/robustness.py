"""``nhcodegen robustness``: closed loops from many random initial states.

Initial states are drawn (seeded) from the problem's sampling box, the distribution of
the data set's fresh draws; a problem with run-time parameters draws them too, uniformly
from their box, one constant value per start (or every start runs one given schedule). Each run continues after a failed solve with the safe input,
so the table shows both how often the controller stays feasible and what it applies
when it does not. Checked in every run: every applied input lies in the input box, and
the plant state after every successful solve lies in the state box (to the solver's
bound tolerance).

Starts are independent: they run on local worker processes or on a Dask cluster
(:mod:`nhcodegen.parallel`; each worker builds its own controllers from a
:class:`ControllerSpec`), and each start gives one record per controller. Failed solves are counted by cause (the statuses of both backends map onto
the same causes), so the table says whether a controller fails by infeasibility, by
the iteration or time limit, or by a numerical error.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .errors import NhError
from . import variants
from .options import BY_NAME as OPTIONS
from .ocp import outside_box
from .simulate import BOUND_TOLERANCE, STABILISED_TOL, final_deviation, run_closed_loop

STABLE_TOL = STABILISED_TOL  # stabilised: the final state within this of x_ref (simulate's one definition)

# Causes of a failed solve, and the statuses of both backends that mean each of them.
CAUSES = ("infeasible", "iter_limit", "time_limit", "numerical", "other", "x0_out")
_CAUSE = {
    "ok": None, "ok_acceptable": None, "Solve_Succeeded": None, "Solved_To_Acceptable_Level": None, "Evaluated": None,
    "infeasible": "infeasible", "Infeasible_Problem_Detected": "infeasible",
    "max_iter": "iter_limit", "Maximum_Iterations_Exceeded": "iter_limit",
    "max_cpu_time": "time_limit", "Maximum_CpuTime_Exceeded": "time_limit", "Maximum_WallTime_Exceeded": "time_limit",
    "numeric_error": "numerical", "Invalid_Number_Detected": "numerical", "Invalid_Output": "numerical",
    "x0_out_of_bounds": "x0_out", "X0_Out_Of_Bounds": "x0_out", "invalid_x0": "x0_out", "Invalid_X0": "x0_out",
}
CAUSE_LABEL = {"infeasible": "infeas", "iter_limit": "iters", "time_limit": "time", "numerical": "numer",
               "other": "other", "x0_out": "x0 out"}


def cause(status: str) -> str | None:
    """The cause of a failed solve (None: success). Restoration failures, tiny steps,
    diverging iterates and internal errors are 'other'."""
    return _CAUSE.get(status, "other")


@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    """How a worker makes one controller: a C build directory, or the Python backend."""

    controller: str
    horizon: int
    tail: int
    backend: str  # "c" or "python"
    build_dir: str | None = None  # C backend
    model: str | None = None  # network file (None: the shipped one)
    max_wall_time: float | None = None  # per-solve wall-clock limit [s]
    cold_starts: int | None = None  # starting points of a solve with no plan (None: the option's default)
    reseed_starts: int | None = None  # starting points of a re-seeded warm solve (None: the controller's default)
    solve_max_iter: int | None = None  # IPOPT iterations of one solve over all its runs (None: the option's default)

    @property
    def label(self) -> str:
        return f"{self.controller} ({self.horizon}, {self.tail}) [{self.backend}]"

    def make(self, problem):
        if self.backend == "c":
            from .bind import CController

            c = CController(self.build_dir)
            if self.max_wall_time is not None and c.set_option("max_wall_time", self.max_wall_time) != 0:
                raise NhError(f"--max-wall-time {self.max_wall_time}: must be a positive number of seconds")
            for name, value in (("cold_starts", self.cold_starts), ("reseed_starts", self.reseed_starts),
                                ("solve_max_iter", self.solve_max_iter)):
                if value is not None and c.set_option(name, value) != 0:
                    raise NhError(f"--{name.replace('_', '-')} {value}: must be an {OPTIONS[name].range_text()}")
            return c
        from .controllers import PythonMPC
        from .models import controller_network
        from .ocp import OCP, OCPSpec

        network = controller_network(problem, self.controller, self.horizon, self.tail, self.model)
        extra = {"max_wall_time": self.max_wall_time} if self.max_wall_time is not None else None
        # the C controller's warm start (its default): --backend both then compares one algorithm, whose
        # local solution where a solve is nearly infeasible depends on the duals it starts from
        return PythonMPC(OCP(problem, OCPSpec(self.controller, self.horizon, self.tail), network, ipopt_options=extra),
                         warm_start="primal-dual", cold_starts=self.cold_starts, reseed_starts=self.reseed_starts,
                         solve_max_iter=self.solve_max_iter)


def initial_states(problem, starts: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo = problem.sample_center - problem.sample_halfwidth
    hi = problem.sample_center + problem.sample_halfwidth
    return rng.uniform(lo, hi, size=(starts, problem.nx))


def initial_parameters(problem, starts: int, seed: int) -> np.ndarray | None:
    """One parameter vector per start, uniform in the box (its own stream: the initial states
    of a seed are the same with or without parameters)."""
    if not problem.n_p:
        return None
    rng = np.random.default_rng([seed, 1])
    return rng.uniform(problem.p_lb, problem.p_ub, size=(starts, problem.n_p))


def check_timing_runs(timing_runs) -> None:
    if isinstance(timing_runs, bool) or not isinstance(timing_runs, (int, np.integer)) or timing_runs < 1:
        raise NhError(f"--timing-runs {timing_runs}: must be a positive integer")


def run_start(problem, controller, x0: np.ndarray, steps: int, schedule=None, timing_runs: int = 1) -> dict[str, Any]:
    """One closed loop from x0 (continuing past failures) under the parameter schedule; its record.
    With ``timing_runs`` R > 1 the loop runs R times, which must make the same solves, and each
    solve is timed as its fastest run."""
    check_timing_runs(timing_runs)
    r = run_closed_loop(problem, controller, steps=steps, x_init=x0, stop_on_failure=False, schedule=schedule)
    for _ in range(timing_runs - 1):
        again = run_closed_loop(problem, controller, steps=steps, x_init=x0, stop_on_failure=False, schedule=schedule)
        if not (np.array_equal(again.states, r.states, equal_nan=True) and again.statuses == r.statuses
                and np.array_equal(again.iterations, r.iterations)):
            raise NhError(f"{controller.name} [{controller.backend}]: two closed loops from x0 = {x0.tolist()} made "
                          "different solves, so their times cannot be compared; run with --timing-runs 1")
        r = dataclasses.replace(r, solve_time=np.minimum(r.solve_time, again.solve_time),
                                solve_cpu_time=np.minimum(r.solve_cpu_time, again.solve_cpu_time))
    causes = [cause(s) for s in r.statuses]
    ok = np.array([c is None for c in causes])
    after_success = r.state_violation[1:][ok] if ok.any() else np.zeros(0)
    states_after_success = r.states[1:][ok] if ok.any() else np.zeros((0, problem.nx))
    counts = {c: int(sum(k == c for k in causes)) for c in CAUSES}
    final = final_deviation(problem, r.states, r.final_parameters)
    extra = {} if r.parameters is None else {"p0": r.parameters[0].tolist()}
    return {"x0": x0.tolist(), **extra, "failures": int((~ok).sum()), "feasible": bool(ok.all()),
            "failures_by_cause": counts, "first_failure_step": int(np.argmin(ok)) if not ok.all() else None,
            "first_failure_cause": causes[int(np.argmin(ok))] if not ok.all() else None,
            "max_input_violation": float(r.input_violation.max(initial=0.0)),
            "max_state_violation_after_success": float(after_success.max(initial=0.0)),
            "inputs_in_bounds": r.inputs_in_bounds,
            "states_in_bounds_after_success": not outside_box(states_after_success, problem.x_lb, problem.x_ub).any(),
            "final_state_norm": final, "stabilised": bool(final < STABLE_TOL), "cost": r.cost,
            "max_solve_ms": float(r.solve_time.max(initial=0.0) * 1e3),
            "max_solve_cpu_ms": float(r.solve_cpu_time.max(initial=0.0) * 1e3),
            "max_failed_solve_ms": float(r.solve_time[~ok].max(initial=0.0) * 1e3),
            "max_iterations_success": int(r.iterations[ok].max(initial=0)),
            "max_iterations_failed": int(r.iterations[~ok].max(initial=0)),
            "iterations_success_p99": float(np.percentile(r.iterations[ok], 99)) if ok.any() else 0.0}


_W: dict[str, Any] = {}


def _init(problem_spec: str, specs: Sequence[ControllerSpec], x0s: np.ndarray, steps: int, p0s, schedule_steps,
          timing_runs, queue) -> None:
    from .problem import load_problem

    problem = load_problem(problem_spec)
    _W.update(problem=problem, controllers=[s.make(problem) for s in specs], x0s=x0s, steps=steps, queue=queue,
              p0s=p0s, schedule_steps=schedule_steps, timing_runs=timing_runs)


def _schedule_of(i: int):
    """Start i's parameters: the given schedule, else its drawn constant values."""
    from .parameters import Schedule

    problem = _W["problem"]
    if _W["schedule_steps"] or _W["p0s"] is None:
        return Schedule(problem, _W["schedule_steps"])
    return Schedule(problem, tuple((0.0, n, float(v)) for n, v in zip(problem.parameters, _W["p0s"][i])))


def _run_job(i: int) -> list[dict[str, Any]]:
    out = []
    for ctrl in _W["controllers"]:
        out.append({"start": i, **run_start(_W["problem"], ctrl, _W["x0s"][i], _W["steps"], _schedule_of(i),
                                            _W["timing_runs"])})
        if _W["queue"] is not None:
            _W["queue"].put(1)
    return out


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    costs = [r["cost"] for r in runs]
    return {
        "runs": len(runs),
        "feasible_rate": float(np.mean([r["feasible"] for r in runs])),
        "stabilised_rate": float(np.mean([r["stabilised"] for r in runs])),
        "median_cost": float(np.median(costs)),
        "failed_solves": {c: sum(r["failures_by_cause"][c] for r in runs) for c in CAUSES},
        "starts_failing_by_cause": {c: sum(r["failures_by_cause"][c] > 0 for r in runs) for c in CAUSES},
        "max_input_violation": max(r["max_input_violation"] for r in runs),
        "max_state_violation_after_success": max(r["max_state_violation_after_success"] for r in runs),
        "inputs_always_in_bounds": all(r["inputs_in_bounds"] for r in runs),
        "states_in_bounds_after_success": all(r["states_in_bounds_after_success"] for r in runs),
        "max_solve_ms": max(r["max_solve_ms"] for r in runs),
        "max_solve_cpu_ms": max(r["max_solve_cpu_ms"] for r in runs),
        "max_failed_solve_ms": max(r["max_failed_solve_ms"] for r in runs),
        "max_iterations_success": max(r["max_iterations_success"] for r in runs),
        "max_iterations_failed": max(r["max_iterations_failed"] for r in runs),
        "stabilised_starts": [r["start"] for r in runs if r["stabilised"]],
    }


def run(problem, specs: dict[str, ControllerSpec], *, problem_spec: str = "pendulum", starts: int = 100, seed: int = 0,
        steps: int | None = None, workers: int | None = None, progress: bool = False,
        records: str | Path | None = None, scheduler: str | None = None, schedule=None,
        timing_runs: int = 1) -> dict[str, Any]:
    """Every controller from every start; ``records``: JSON lines file, one line per (start, controller);
    ``schedule``: one parameter schedule for every start (default: parameters drawn per start);
    ``timing_runs``: each loop's runs, each solve timed as its fastest (run_start).
    The starts run on ``workers`` local processes or on the Dask cluster at ``scheduler``."""
    from .parallel import open_runner, progress_bar

    check_timing_runs(timing_runs)
    x0s = initial_states(problem, starts, seed)
    schedule_steps = () if schedule is None else schedule.steps
    p0s = initial_parameters(problem, starts, seed) if not schedule_steps else None
    steps = problem.steps if steps is None else steps
    names = list(specs)
    workers = max(1, min(starts, workers or os.cpu_count() or 1))
    with progress_bar(progress, starts * len(names), "robustness", "run") as bar, open_runner(workers, scheduler) as runner:
        workers, where = runner.workers, runner.description
        results = runner.map(_run_job, range(starts), initializer=_init,
                             initargs=(problem_spec, [specs[n] for n in names], x0s, steps, p0s, schedule_steps, timing_runs),
                             on_message=bar.update if bar else None)
    per = {name: [res[j] for res in results] for j, name in enumerate(names)}
    if records is not None:
        from .files import write_text_atomic

        Path(records).parent.mkdir(parents=True, exist_ok=True)
        lines = [json.dumps({"label": n, **dataclasses.asdict(specs[n]), **r}, sort_keys=True)
                 for n in names for r in per[n]]
        write_text_atomic(Path(records), "\n".join(lines) + "\n")
    table = {name: summarise(runs) for name, runs in per.items()}
    return {"problem": problem.name, "starts": starts, "seed": seed, "steps": steps, "workers": workers, "runner": where,
            "timing_runs": timing_runs,
            **({} if not problem.n_p else {"parameters": "schedule " + ", ".join(f"{n}={v:g}@{t:g}" for t, n, v in schedule_steps)
                                           if schedule_steps else "drawn per start from the box"}),
            "bound_tolerance": BOUND_TOLERANCE, "stable_tol": STABLE_TOL, "table": table,
            "agreement": backend_agreement(specs, table), "records": None if records is None else str(records), "runs": per}


def backend_agreement(specs: dict[str, ControllerSpec], table: dict[str, Any]) -> dict[str, Any]:
    """For each controller run on both backends: do they stabilise the same starts?"""
    out = {}
    by_key: dict[tuple, dict[str, str]] = {}
    for name, s in specs.items():
        by_key.setdefault((s.controller, s.horizon, s.tail, s.model), {})[s.backend] = name
    for (ctrl, h, t, _), names in by_key.items():
        if {"c", "python"} <= set(names):
            c = set(table[names["c"]]["stabilised_starts"])
            p = set(table[names["python"]]["stabilised_starts"])
            out[f"{ctrl} ({h}, {t})"] = {"same_stabilised_set": c == p, "only_c": sorted(c - p), "only_python": sorted(p - c)}
    return out


def format_table(r: dict[str, Any]) -> str:
    causes = "".join(f"{CAUSE_LABEL[c]:>7}" for c in CAUSES)
    lines = [f"{r['problem']}: {r['starts']} random initial states (seed {r['seed']}), {r['steps']} steps each, "
             + (r["runner"] if r.get("runner", "").startswith("Dask") else f"{r['workers']} worker(s)")
             + (f"; parameters {r['parameters']}" if r.get("parameters") else ""),
             f"{'controller':<28}{'feasible':>9}{'stabilised':>11}{'median J':>10}  failed solves by cause:{causes}"
             f"{'max ms':>8}{'cpu ms':>8}{'fail ms':>8}{'it ok':>6}  bounds held"]
    for name, t in r["table"].items():
        held = t["inputs_always_in_bounds"] and t["states_in_bounds_after_success"]
        counts = "".join(f"{t['failed_solves'][c]:>7d}" for c in CAUSES)
        lines.append(f"{name:<28}{100 * t['feasible_rate']:>8.0f}%{100 * t['stabilised_rate']:>10.0f}%"
                     f"{t['median_cost']:>10.4g}  {'':23}{counts}{t['max_solve_ms']:>8.1f}{t['max_solve_cpu_ms']:>8.1f}"
                     f"{t['max_failed_solve_ms']:>8.1f}{t['max_iterations_success']:>6d}  {held}")
    for name, a in r["agreement"].items():
        lines.append(f"{name}: Python and C stabilise {'the same starts' if a['same_stabilised_set'] else 'different starts'}"
                     + ("" if a["same_stabilised_set"] else f" (only C: {a['only_c']}, only Python: {a['only_python']})"))
    lines.append(f"feasible: no failed solve in the run; stabilised: final |x|_inf < {r['stable_tol']:g}; "
                 f"J summed over all steps. Bounds held: inputs in the box always, the plant state after a "
                 f"successful solve in the state box (tolerance {r['bound_tolerance']:g} x max(1, |bound|)). "
                 "Failed solves are counted over all starts; 'it ok' is the most iterations of a successful solve. "
                 "'max ms' is the longest solve on the wall clock, 'cpu ms' the most CPU time the solving thread "
                 "used in one solve (the wall clock also counts the time the machine held the thread)"
                 + (f", each solve timed as its fastest of {r['timing_runs']} runs of the same loop."
                    if r.get("timing_runs", 1) > 1 else "."))
    if r.get("records"):
        lines.append(f"per-start records: {r['records']}")
    return "\n".join(lines)


def build_specs(problem, problem_spec: str, names: list[str], backends: list[str], out_dir: Path,
                model: str | None = None, max_wall_time: float | None = None,
                horizons: tuple[int, int] | None = None, cold_starts: int | None = None,
                reseed_starts: int | None = None, solve_max_iter: int | None = None) -> dict[str, ControllerSpec]:
    """A spec per (controller, backend), with the problem's horizons (``horizons``: the network
    controllers' (M, tail) instead, those of their network); C controllers are built here."""
    from .bind import compile_module
    from .build import build
    from .codegen import BuildSettings
    from .variants import NETWORK_KIND

    specs = {}
    for name in names:
        h, t = variants.default_horizons(name, problem)
        if horizons is not None and NETWORK_KIND.get(name):
            h, t = horizons
        net = model if NETWORK_KIND.get(name) == "state" else None
        for backend in backends:
            build_dir = None
            if backend == "c":
                build_dir = out_dir / f"{problem.name}_{name}_{h}_{t}"
                build(BuildSettings(name, h, t, problem_spec, net), build_dir)
                compile_module(build_dir)  # once here, not in every worker
                build_dir = str(build_dir.absolute())  # workers (a cluster's too) may run elsewhere
            s = ControllerSpec(name, h, t, backend, build_dir, net, max_wall_time, cold_starts, reseed_starts, solve_max_iter)
            specs[s.label] = s
    return specs
