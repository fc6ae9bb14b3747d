"""``nhcodegen robustness``: closed loops from many random initial states.

Initial states are drawn (seeded) from the problem's sampling box, the distribution of
the data set's fresh draws. Each run continues after a failed solve with the safe input,
so the table shows both how often the controller stays feasible and what it applies
when it does not. Checked in every run: every applied input lies in the input box, and
the plant state after every successful solve lies in the state box (to the solver's
bound tolerance).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .simulate import BOUND_TOLERANCE, run_closed_loop


def initial_states(problem, starts: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo = problem.sample_center - problem.sample_halfwidth
    hi = problem.sample_center + problem.sample_halfwidth
    return rng.uniform(lo, hi, size=(starts, problem.nx))


def run(problem, controllers: dict[str, Any], starts: int = 100, seed: int = 0, steps: int | None = None,
        progress: bool = False) -> dict[str, Any]:
    x0s = initial_states(problem, starts, seed)
    steps = problem.steps if steps is None else steps
    per: dict[str, list[dict[str, Any]]] = {name: [] for name in controllers}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=starts * len(controllers), desc="robustness", unit="run")
    for i, x0 in enumerate(x0s):
        for name, ctrl in controllers.items():
            r = run_closed_loop(problem, ctrl, steps=steps, x_init=x0, stop_on_failure=False)
            ok = np.array([s in ("Solve_Succeeded", "Solved_To_Acceptable_Level", "ok", "ok_acceptable", "Evaluated")
                           for s in r.statuses])
            after_success = r.state_violation[1:][ok] if ok.any() else np.zeros(0)
            per[name].append({"start": i, "x0": x0.tolist(), "failures": int((~ok).sum()), "feasible": bool(ok.all()),
                              "first_failure_step": int(np.argmin(ok)) if not ok.all() else None,
                              "max_input_violation": float(r.input_violation.max(initial=0.0)),
                              "max_state_violation_after_success": float(after_success.max(initial=0.0)),
                              "final_state_norm": float(np.abs(r.states[-1]).max()), "cost": r.cost,
                              "max_solve_ms": float(r.solve_time.max(initial=0.0) * 1e3)})
            if bar:
                bar.update()
    if bar:
        bar.close()
    table = {}
    for name, runs in per.items():
        table[name] = {
            "runs": len(runs),
            "feasible_rate": float(np.mean([r["feasible"] for r in runs])),
            "stabilised_rate": float(np.mean([r["final_state_norm"] < 0.05 for r in runs])),
            "max_input_violation": max(r["max_input_violation"] for r in runs),
            "max_state_violation_after_success": max(r["max_state_violation_after_success"] for r in runs),
            "inputs_always_in_bounds": all(r["max_input_violation"] <= BOUND_TOLERANCE for r in runs),
            "states_in_bounds_after_success": all(r["max_state_violation_after_success"] <= BOUND_TOLERANCE for r in runs),
            "max_solve_ms": max(r["max_solve_ms"] for r in runs),
        }
    return {"starts": starts, "seed": seed, "steps": steps, "bound_tolerance": BOUND_TOLERANCE, "table": table, "runs": per}


def format_table(r: dict[str, Any]) -> str:
    lines = [f"{r['starts']} random initial states (seed {r['seed']}), {r['steps']} steps each",
             f"{'controller':<22}{'feasible':>10}{'stabilised':>12}{'max |u| viol':>14}{'max x viol*':>13}{'max ms':>9}  bounds held"]
    for name, t in r["table"].items():
        held = t["inputs_always_in_bounds"] and t["states_in_bounds_after_success"]
        lines.append(f"{name:<22}{100 * t['feasible_rate']:>9.0f}%{100 * t['stabilised_rate']:>11.0f}%"
                     f"{t['max_input_violation']:>14.2e}{t['max_state_violation_after_success']:>13.2e}{t['max_solve_ms']:>9.1f}  {held}")
    lines.append(f"* plant state after a successful solve; tolerance {r['bound_tolerance']:g}. "
                 "Stabilised: final |x|_inf < 0.05.")
    return "\n".join(lines)


def build_controllers(names: list[str], backend: str, out_dir: Path):
    from .bind import CController
    from .build import build
    from .controllers import make_python_controller
    from .codegen import BuildSettings
    from .problem import load_problem

    problem = load_problem("pendulum")
    horizons = {"baseline": (30, 0), "short": (8, 0), "nh": (8, 22), "nh-nobounds": (8, 22), "cost": (8, 22)}
    ctrls = {}
    for name in names:
        h, t = horizons[name]
        if backend == "c":
            build(BuildSettings(name, h, t, "pendulum", None), out_dir / f"{name}_{h}_{t}")
            ctrls[f"{name} [c]"] = CController(out_dir / f"{name}_{h}_{t}")
        else:
            ctrls[f"{name} [python]"] = make_python_controller(problem, name, h, t, None)[0]
    return problem, ctrls
