"""Table II, Table III (both backends) and the horizon sweep, computed from the study's records
alone; the number formats of ``report.md``."""

from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np

from ..simulate import STABILISED_TOL, solve_time_stats
from .study import CONTROLLER_ROWS, KIND_LABEL, KINDS, OPTIMISING, PAPER, UPRIGHT_TOL


# ============================================================================ classification
def stabilised(summary: dict) -> bool:
    return bool(summary["feasible"]) and float(summary["final_state_norm"]) < STABILISED_TOL  # final_state_norm: |x_T - x_ref|


def upright(summary: dict, problem) -> bool:
    """Pole upright at the end (angle and angular velocity), whatever the cart does."""
    names = list(problem.state_names)
    if "theta" not in names or "omega" not in names:
        return stabilised(summary)
    x = summary["final_state"]
    return bool(summary["feasible"]) and abs(x[names.index("theta")]) < UPRIGHT_TOL and abs(x[names.index("omega")]) < UPRIGHT_TOL


# ============================================================================ tables
def pooled_ms(runs: Iterable[dict]) -> np.ndarray:
    arrays = [np.asarray(r["solve_ms"], dtype=float) for r in runs]
    return np.concatenate(arrays) if arrays else np.zeros(0)


def flat_runs(closed: Sequence[dict]) -> list[dict]:
    """One record per closed loop (the report's ``closed_loops``): summary and per-step ms."""
    out = []
    for task in closed:
        for run in task["runs"]:
            rid = f"{task['id']}/{run['backend']}/{run['repeat']}"
            out.append({"id": rid, "task": task["id"], "controller": task["controller"], "network": task["network"],
                        "backend": run["backend"], "repeat": run["repeat"], "position": run["position"],
                        "horizon": task["horizon"], "tail": task["tail"], "order": task["order"],
                        "summary": run["summary"], "stabilised": stabilised(run["summary"]),
                        "solve_ms": [t * 1e3 for t in run["solve_time"]]})
    return out


def table3(runs: Sequence[dict]) -> list[dict]:
    """Table III per controller and backend, from the closed-loop records alone."""
    rows = []
    for ctrl, kind, label in CONTROLLER_ROWS:
        for backend in ("python", "c"):
            sel = [r for r in runs if r["controller"] == ctrl and r["backend"] == backend]
            if not sel:
                continue
            first = [r for r in sel if r["repeat"] == 0]  # repeats give the same trajectory; J from repeat 0
            J = [r["summary"]["cost"] for r in first]
            failures = sorted({r["summary"]["first_failure_step"] for r in first if not r["summary"]["feasible"]})
            spread = 0.0
            for r in sel:
                ref = next(f for f in first if f["task"] == r["task"])
                spread = max(spread, abs(r["summary"]["cost"] - ref["summary"]["cost"]))
            rows.append({"controller": ctrl, "label": label, "backend": backend, "runs": [r["id"] for r in sel],
                         "networks": len(first), "time_ms": solve_time_stats(pooled_ms(sel)),
                         "J_min": min(J), "J_max": max(J), "J_repeat_spread": spread,
                         "feasible": sum(r["summary"]["feasible"] for r in first),
                         "stabilised": sum(stabilised(r["summary"]) for r in first),
                         "failure_steps": failures,
                         "max_input_violation": max(r["summary"]["max_input_violation"] for r in sel),
                         "max_state_violation": max(r["summary"]["max_state_violation"] for r in sel),
                         "bounds_respected": sum(bool(r["summary"]["bounds_respected"]) for r in first),
                         "input_violating": sum(not r["summary"]["inputs_in_bounds"] for r in first),
                         "state_violating": sum(not r["summary"]["states_in_bounds"] for r in first)})
    return rows


def backend_comparison(runs: Sequence[dict]) -> list[dict]:
    """C against Python for every optimisation-based controller, pairs from the same task."""
    rows = []
    for ctrl, _, label in CONTROLLER_ROWS:
        if ctrl not in OPTIMISING:
            continue
        sel = [r for r in runs if r["controller"] == ctrl]
        ratios, j_rel, same_feas, pairs = [], 0.0, True, []
        for c in (r for r in sel if r["backend"] == "c"):
            py = next((r for r in sel if r["backend"] == "python" and r["task"] == c["task"] and r["repeat"] == c["repeat"]), None)
            if py is None:
                continue
            pairs.append([c["id"], py["id"]])
            k = min(len(c["solve_ms"]), len(py["solve_ms"]))
            a, b = np.asarray(py["solve_ms"][:k]), np.asarray(c["solve_ms"][:k])
            ratios.append(a / b)
            j_rel = max(j_rel, abs(c["summary"]["cost"] - py["summary"]["cost"]) / max(1e-12, abs(py["summary"]["cost"])))
            same_feas &= (c["summary"]["feasible"] == py["summary"]["feasible"]
                          and c["summary"]["first_failure_step"] == py["summary"]["first_failure_step"])
        if not pairs:
            continue
        c_ms = pooled_ms(r for r in sel if r["backend"] == "c")
        p_ms = pooled_ms(r for r in sel if r["backend"] == "python")
        rows.append({"controller": ctrl, "label": label, "pairs": pairs, "c_ms": solve_time_stats(c_ms), "python_ms": solve_time_stats(p_ms),
                     "ratio_median_per_step": float(np.median(np.concatenate(ratios))),
                     "ratio_of_means": float(p_ms.mean() / c_ms.mean()),
                     "J_max_rel_diff": j_rel, "same_feasibility": bool(same_feas)})
    return rows


def table2(training: dict[str, dict]) -> list[dict]:
    rows = []
    for kind in KINDS:
        if kind not in training:
            continue
        t = training[kind]
        r2 = [k["metrics"]["r2_val"] for k in t["kept"]]
        r2t = [k["metrics"]["r2_train"] for k in t["kept"]]
        row = {"kind": kind, "label": KIND_LABEL[kind], "outputs": None, "kept_seeds": [k["seed"] for k in t["kept"]],
               "r2_val_min": min(r2), "r2_val_max": max(r2), "r2_train_min": min(r2t), "r2_train_max": max(r2t),
               "paper_r2": PAPER["r2"][kind], "seeds": len(t["seeds"]),
               "seeds_feasible": sum(bool(s["closed_loop"]["feasible"]) for s in t["seeds"]),
               "kept_feasible": sum(bool(k["closed_loop"]["feasible"]) for k in t["kept"])}
        if kind == "state":
            e = [k["metrics"]["assumption1_max_inf_error"] for k in t["kept"]]
            f = [k["metrics"]["assumption1_fraction_within_gamma"] for k in t["kept"]]
            row.update(a1_max_err_min=min(e), a1_max_err_max=max(e), a1_within_min=min(f), a1_within_max=max(f),
                       a1_gamma=t["kept"][0]["metrics"]["assumption1_gamma"],
                       a1_holds=sum(bool(k["metrics"]["assumption1_holds_on_val"]) for k in t["kept"]))
        rows.append(row)
    return rows


def sweep_rows(sweep: Sequence[dict], problem) -> list[dict]:
    return [{"horizon": r["horizon"], "feasible": r["summary"]["feasible"], "first_failure_step": r["summary"]["first_failure_step"],
             "cost": r["summary"]["cost"], "final_state_norm": r["summary"]["final_state_norm"],
             "stabilised": stabilised(r["summary"]), "upright": upright(r["summary"], problem),
             "mean_ms": solve_time_stats(np.asarray(r["solve_time"]) * 1e3)["mean"]} for r in sweep]


# ============================================================================ formatting
def fmt(v: float | None, digits: int = 5) -> str:
    """Numbers in report.md: 5 significant digits (the test parses them back)."""
    if v is None:
        return "n/a"
    if v == 0:
        return "0"
    if abs(v) < 1e-3 or abs(v) >= 1e6:
        return f"{v:.{digits - 1}e}"
    return f"{v:.{digits}g}" if abs(v) < 10 ** digits else f"{v:.0f}"


def fmt_range(a: float, b: float) -> str:
    return fmt(a) if fmt(a) == fmt(b) else f"[{fmt(a)}, {fmt(b)}]"


def fmt_ms(st: dict) -> str:
    if not st["n"]:
        return "n/a"
    return f"{fmt(st['mean'])} ± {fmt(st['std'])} (median {fmt(st['median'])})"


def md_table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(str(c).replace("|", "/") for c in row) + " |" for row in rows]
    return lines


def feasibility_cell(row: dict) -> str:
    n, k = row["networks"], row["feasible"]
    if k == n:
        return f"feasible {k}/{n}"
    return f"infeasible {n - k}/{n} (steps {', '.join(str(s) for s in row['failure_steps'])})"
