"""``nhcodegen verify``: the compiled C controller against the pure-Python one.

(a) Lockstep: at every state of the Python closed loop, one Python solve and one C solve
    from that same state; each controller warm-starts from its own previous solution,
    which is the same solution up to round-off, so both start from the same point. The C
    controller runs as built (its runtime defaults: the shifted primal-dual warm start) and
    the Python twin warm-starts the same way (PythonMPC "primal-dual").
    Compared: status, iterations, u0, objective, predicted trajectory (incl. the tail).
(b) End to end: the C closed loop on its own against the Python closed loop.
Both run under one parameter schedule (problems with run-time parameters): by default every
parameter steps at half of the run, so the change of parameters in the middle of a warm-
started run is compared too.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from .bind import CController
from .errors import NhError
from .codegen import NETWORK_FILE
from .models import controller_network
from .network import load_network
from .ocp import OCP, OCPSpec
from . import options
from .parallel import progress_bar
from .variants import NETWORK_KIND
from .problem import check_same_problem, unit_suffix
from .simulate import run_closed_loop

# Documented tolerances: a verify run fails when a measured difference exceeds one.
TOLERANCES = {
    "max_u0_diff": 1e-6,                  # at the same state, scaled by max(1, |u0|)
    "max_objective_rel_diff": 1e-8,       # at the same state
    "max_trajectory_diff": 1e-6,          # predicted states and inputs, scaled by max(1, |value|)
    "max_state_diff_closed_loop": 1e-5,   # the two closed loops, states
    "cost_rel_diff": 1e-4,                # closed-loop J
    "min_iterations_equal_fraction": 0.95,  # IPOPT 3.11 (C) vs CasADi's IPOPT (Python) may differ by one now and then
    # share of the compared lockstep steps (up to and including the first failed Python solve)
    # solved successfully by both sides: equal results of failed solves prove nothing. 0.9
    # needs at least 9 successful steps before a closed loop that turns infeasible
    "min_solved_fraction": 0.9,
}


def python_twin(build_dir: Path, manifest: dict[str, Any], problem=None):
    """The pure-Python controller built from the same problem (stored in the manifest) and
    the same network (the build's copy); ``problem``, if given, must be that problem."""
    from .bind import build_problem
    from .controllers import PythonMPC

    s = manifest["settings"]
    made_for = build_problem(build_dir, manifest)
    if problem is not None:
        check_same_problem(made_for, problem, f"build {build_dir}")
    problem = made_for
    own = Path(build_dir) / NETWORK_FILE
    if s["controller"] in NETWORK_KIND and own.is_file():
        network = load_network(own, kind=NETWORK_KIND[s["controller"]])
    else:
        network = controller_network(problem, s["controller"], s["horizon"], s["tail"], s["model"])
    if network is not None:
        if network.digest() != manifest["network"]["digest"]:
            raise NhError(f"{build_dir}: the network file differs from the one the build used; rebuild it")
    ocp = OCP(problem, OCPSpec(s["controller"], s["horizon"], s["tail"], s.get("gamma", 0.0)), network)
    defaults = manifest["ocp"].get("runtime_defaults", {})
    # a build without the option (SQP, RTI, or one from before it) does not re-seed, nor bound a
    # solve's iterations over its runs
    return problem, PythonMPC(ocp, warm_start="primal-dual" if defaults.get("warm_start", 0) else "primal",
                              reseed_starts=int(defaults.get("reseed_starts", 0)), reseed_rise=defaults.get("reseed_rise"),
                              solve_max_iter=int(defaults.get("solve_max_iter", options.BY_NAME["solve_max_iter"].high)))


@dataclasses.dataclass
class Lockstep:
    states: np.ndarray
    c_time: np.ndarray
    py_time: np.ndarray
    c_iter: np.ndarray
    py_iter: np.ndarray
    same_status: np.ndarray
    u0_diff: np.ndarray
    objective_rel_diff: np.ndarray
    trajectory_diff: np.ndarray
    solved_both: np.ndarray  # both sides returned a successful solve at this step


def lockstep(problem, py, c: CController, steps: int, progress: bool = False, c_first_on_odd: bool = True,
             schedule=None) -> Lockstep:
    """Drive both controllers through the Python closed loop's states, interleaving them
    (C first on even steps, Python first on odd ones) so machine noise hits both alike;
    ``schedule``: the run-time parameters over time, given to both before each step's solves."""
    plant = problem.plant()
    py.reset()
    c.reset()
    x = problem.x_init.copy()
    params = None
    rec: dict[str, list] = {k: [] for k in ("states", "c_time", "py_time", "c_iter", "py_iter", "same", "du", "dobj", "dtraj", "ok")}
    with progress_bar(progress, steps, "verify lockstep", "step", leave=False) as bar:
        for t in range(steps):
            if schedule is not None and problem.n_p:
                now = schedule.at(t * problem.ts)
                if params is None or not np.array_equal(now, params):
                    params = now
                    py.set_parameters(params)
                    c.set_parameters(params)
            if c_first_on_odd and t % 2:
                u_py, i_py = py(x)
                u_c, i_c = c(x)
            else:
                u_c, i_c = c(x)
                u_py, i_py = py(x)
            rec["states"].append(x.copy())
            rec["c_time"].append(i_c.solve_time)
            rec["py_time"].append(i_py.solve_time)
            rec["c_iter"].append(i_c.iterations)
            rec["py_iter"].append(i_py.iterations)
            rec["same"].append(i_c.success == i_py.success)
            rec["ok"].append(i_c.success and i_py.success)
            rec["du"].append(float(np.max(np.abs(u_c - u_py) / np.maximum(1.0, np.abs(u_py)))))
            rec["dobj"].append(abs(i_c.objective - i_py.objective) / max(1.0, abs(i_py.objective)) if i_py.success else 0.0)
            pred_c = c.predicted()
            if i_py.success and pred_c is not None:
                xs_py = py.ocp.states(py.w_opt, py.params)
                us_py = py.ocp.inputs(py.w_opt)
                # scaled by max(1, |value|): an input on its bound (80 N) may differ by IPOPT's
                # bound relaxation (1e-8 relative) between IPOPT versions
                scaled = [np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b))) for a, b in ((pred_c[0], xs_py), (pred_c[1], us_py))]
                rec["dtraj"].append(float(max(scaled)))
            else:
                rec["dtraj"].append(0.0)
            if bar:
                bar.update()
            if not i_py.success:
                break
            x = plant(x, u_py, params)
    return Lockstep(np.array(rec["states"]), np.array(rec["c_time"]), np.array(rec["py_time"]), np.array(rec["c_iter"]),
                    np.array(rec["py_iter"]), np.array(rec["same"]), np.array(rec["du"]), np.array(rec["dobj"]),
                    np.array(rec["dtraj"]), np.array(rec["ok"], dtype=bool))


def verify(build_dir: str | Path, steps: int | None = None, progress: bool = False, problem=None,
           param: str | None = None) -> dict[str, Any]:
    """Lockstep and closed-loop comparison; ``problem`` (optional) must be the build's; ``param``:
    the parameter schedule (``NAME=VALUE[@TIME],...``; default :func:`default_schedule`)."""
    from .parameters import default_schedule, parse_schedule

    build_dir = Path(build_dir)
    c = CController(build_dir)
    if c.manifest["ocp"].get("solver", "ipopt") != "ipopt":  # rti / sqp: their own checks (sqp.py)
        from .sqp import verify_sqp

        c.close()
        return verify_sqp(build_dir, steps, problem)
    try:
        problem, py = python_twin(build_dir, c.manifest, problem)
        steps = problem.steps if steps is None else steps
        if steps < 1:
            raise NhError(f"--steps {steps}: must be a positive integer")
        schedule = parse_schedule(param, problem) if param else default_schedule(problem, steps)
        t0 = time.perf_counter()
        # the twin solves with the tail-bound rows every time: so does the lockstep (the lazy tail
        # bounds of the C controller as built give the same solutions, compared in the closed loops)
        lazy = c.manifest["ocp"].get("runtime_defaults", {}).get("lazy_tail_rows", 0)
        if lazy:
            c.set_option("lazy_tail_rows", 0)
        ls = lockstep(problem, py, c, steps, progress, schedule=schedule)
        if lazy:
            c.set_option("lazy_tail_rows", 1)
        loop_py = run_closed_loop(problem, py, steps=steps, schedule=schedule)
        loop_c = run_closed_loop(problem, c, steps=steps, schedule=schedule)
    finally:
        c.close()
    n = min(len(loop_py.states), len(loop_c.states))
    state_diff = float(np.max(np.abs(loop_py.states[:n] - loop_c.states[:n])))
    cost_rel = abs(loop_c.cost - loop_py.cost) / max(1e-12, abs(loop_py.cost))
    result = {
        "build": str(build_dir), "problem": problem.name, "input_unit": unit_suffix(problem.input_units).strip(" []"),
        "controller": c.name, "horizon": c.horizon, "tail": c.tail, "steps": len(ls.states), "steps_requested": steps,
        "solved_both_steps": int(ls.solved_both.sum()), "solved_fraction": float(ls.solved_both.mean()),
        "same_status_every_step": bool(ls.same_status.all()),
        "max_u0_diff": float(ls.u0_diff.max()), "max_objective_rel_diff": float(ls.objective_rel_diff.max()),
        "max_trajectory_diff": float(ls.trajectory_diff.max()),
        "iterations_equal_fraction": float(np.mean(ls.c_iter == ls.py_iter)),
        "max_state_diff_closed_loop": state_diff, "cost_c": loop_c.cost, "cost_python": loop_py.cost,
        "cost_rel_diff": cost_rel, "feasible_c": loop_c.feasible, "feasible_python": loop_py.feasible,
        "first_failure_step_c": loop_c.first_failure_step, "first_failure_step_python": loop_py.first_failure_step,
        "tolerances": TOLERANCES, "seconds": time.perf_counter() - t0,
        **({"parameter_schedule": schedule.describe()} if problem.n_p else {}),
    }
    failures = [k for k in ("max_u0_diff", "max_objective_rel_diff", "max_trajectory_diff", "max_state_diff_closed_loop", "cost_rel_diff")
                if not result[k] <= TOLERANCES[k]]
    if result["iterations_equal_fraction"] < TOLERANCES["min_iterations_equal_fraction"]:
        failures.append("iterations_equal_fraction")
    if not result["same_status_every_step"]:
        failures.append("same_status_every_step")
    if result["solved_fraction"] < TOLERANCES["min_solved_fraction"]:
        failures.append("solved_fraction")
        result["why"] = (f"only {result['solved_both_steps']} of {len(ls.states)} compared steps ({steps} requested) were solved "
                         f"successfully by both controllers (at least {TOLERANCES['min_solved_fraction']:.0%} needed): "
                         "equal results of failed solves prove nothing")
    if loop_c.feasible != loop_py.feasible or loop_c.first_failure_step != loop_py.first_failure_step:
        failures.append("feasibility")
    result["failed_checks"] = failures
    result["passed"] = not failures
    return result


def format_table(r: dict[str, Any]) -> str:
    if r.get("solver", "ipopt") != "ipopt":
        from .sqp import format_verify

        return format_verify(r)
    tol = r["tolerances"]
    rows = [
        ("steps solved by both (fraction)", f"{r['solved_fraction']:.3f}", f">= {tol['min_solved_fraction']}"),
        ("status equal every step", str(r["same_status_every_step"]), "True"),
        ("max |u0_C - u0_Py| / max(1, |u0|)", f"{r['max_u0_diff']:.3e}", f"{tol['max_u0_diff']:.0e}"),
        ("max objective rel. diff", f"{r['max_objective_rel_diff']:.3e}", f"{tol['max_objective_rel_diff']:.0e}"),
        ("max predicted traj. diff (scaled)", f"{r['max_trajectory_diff']:.3e}", f"{tol['max_trajectory_diff']:.0e}"),
        ("iterations equal (fraction)", f"{r['iterations_equal_fraction']:.3f}", f">= {tol['min_iterations_equal_fraction']}"),
        ("closed loop max state diff", f"{r['max_state_diff_closed_loop']:.3e}", f"{tol['max_state_diff_closed_loop']:.0e}"),
        ("closed loop J (C / Python)", f"{r['cost_c']:.6f} / {r['cost_python']:.6f}", ""),
        ("closed loop J rel. diff", f"{r['cost_rel_diff']:.3e}", f"{tol['cost_rel_diff']:.0e}"),
    ]
    lines = [f"verify {r['build']}: {r['controller']} (horizon {r['horizon']}, tail {r['tail']}), {r['steps']} steps"
             + ("" if "parameter_schedule" not in r else ", parameters "
                + ", ".join(f"{e['name']}={e['value']:g}@{e['time']:g}" for e in r["parameter_schedule"])),
             f"{'check':<32}{'measured':>26}{'tolerance':>12}"]
    lines += [f"{a:<32}{b:>26}{c:>12}" for a, b, c in rows]
    lines.append("PASSED" if r["passed"] else f"FAILED: {', '.join(r['failed_checks'])}")
    if r.get("why"):
        lines.append(r["why"])
    return "\n".join(lines)


def write_json(path: Path, data: dict[str, Any]) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
