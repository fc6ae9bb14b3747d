"""SQP and real-time iteration (RTI) of an OCP: the QP of each step, and its check against qpsol.

One SQP step at the iterate (w, lam_g) of the NLP ``min f(w) s.t. lbg <= g(w) <= ubg,
lbw <= w <= ubw`` (:class:`nhcodegen.ocp.OCP`) is the QP in the step d::

    min 0.5 d' H d + grad_f' d   s.t.  lbg - g <= A d <= ubg - g,  lbw - w <= d <= ubw - w

with A = dg/dw and H the Hessian of the Lagrangian (``exact``) or of the objective alone with
the network's own curvature dropped (``gauss-newton``: 2Q, 2R and J' d2cost J, always positive
semidefinite). The new iterate is w + d with the QP's multipliers (a full step: RTI takes one
such step per sampling instant, and a further one, at most rti_max_iter in all, only where
:func:`model_error` says the step's linearisation did not hold; SQP repeats it until the step
vanishes).

The generated C controller (``templates/nhmpc_sqp.c.j2``) evaluates the same functions
(``codegen.generated_functions``: with a network the split functions, whose y, J and
curvature the runtime's MLP kernel computes) and solves the same QP; :func:`verify_sqp` builds
each step's QP again from the same CasADi functions at the C controller's iterates and solves it
with a CasADi ``qpsol``, so every step's QP solution is compared.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import casadi as ca
import numpy as np

from .ocp import OCP, project_x0
from . import options
from .options import WARM_MU_INIT, WARM_PUSH

SOLVERS = ("ipopt", "rti", "sqp")  # nhcodegen build --solver
# SQP to convergence: a step whose infinity norm (scaled by max(1, |w|)) is below this ends the
# solve (the C controllers' default, from the one table of options, nhcodegen/options.py)
SQP_STEP_TOL = options.defaults(True, options.SOLVER_SQP)["sqp_tol"]


@dataclasses.dataclass
class QP:
    """The QP of one step (dense, for the Python check of each C step): H full symmetric."""
    H: np.ndarray
    g: np.ndarray
    A: np.ndarray
    lba: np.ndarray
    uba: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray


class StepFunctions:
    """The NLP's value, derivatives and Lagrangian Hessian at a point, through the functions the
    C controller calls (OCP.split_functions with a network, OCP.nlp_functions without)."""

    def __init__(self, ocp: OCP):
        self.ocp = ocp
        self.split = ocp.split_functions()
        if self.split is None:
            self.fns = ocp.nlp_functions()
        else:
            self.fns = self.split
            net = ocp.network.casadi_function("tail_net", symbolic=ca.SX)
            xm = ca.SX.sym("x", ocp.nx)
            y = net(xm)
            c = ca.SX.sym("c", y.shape[0])
            self.net = ca.Function("net", [xm], [y, ca.jacobian(y, xm)])
            self.curv = ca.Function("curv", [xm, c], [ca.hessian(ca.dot(c, y), xm)[0]])
            self.i_xM = ocp.x_index[ocp.M]

    def objective(self, w: np.ndarray, p: np.ndarray) -> float:
        if self.split is None:
            return float(self.fns["nlp_f"](w, p))
        y, _ = self.net(w[self.i_xM])
        return float(self.fns["nlp_f"](w, p, y))

    def constraints(self, w: np.ndarray, p: np.ndarray) -> np.ndarray:
        if self.split is None:
            return np.asarray(self.fns["nlp_jac_g"](w, p)[0]).reshape(-1)
        y, J = self.net(w[self.i_xM])
        return np.asarray(self.fns["nlp_g"](w, p, y)).reshape(-1)

    def qp(self, w: np.ndarray, p: np.ndarray, lam_g: np.ndarray, hessian: str = "exact") -> QP:
        ocp, fns = self.ocp, self.fns
        lam = lam_g if hessian == "exact" else np.zeros_like(lam_g)
        if self.split is None:
            _, grad = fns["nlp_grad_f"](w, p)
            g, A = fns["nlp_jac_g"](w, p)
            H = fns["nlp_hess_l"](w, p, 1.0, lam)
        else:
            y, J = self.net(w[self.i_xM])
            _, grad = fns["nlp_grad_f"](w, p, y, J)
            g, A = fns["nlp_jac_g"](w, p, y, J)
            if hessian == "exact":
                c = fns["tail_adjoint"](y, 1.0, lam)
                Hc = self.curv(w[self.i_xM], c)
            else:
                Hc = ca.DM.zeros(ocp.nx, ocp.nx)
            H = fns["nlp_hess_l"](w, p, 1.0, lam, y, J, Hc)
        H = np.asarray(ca.DM(H).full())
        H = H + np.triu(H, 1).T  # CasADi gives the upper triangle
        g = np.asarray(g).reshape(-1)
        return QP(H, np.asarray(grad).reshape(-1), np.asarray(ca.DM(A).full()), ocp.lbg - g, ocp.ubg - g,
                  ocp.lbw - w, ocp.ubw - w)


def qp_objective(qp: QP, d: np.ndarray) -> float:
    return float(qp.g @ d + 0.5 * d @ qp.H @ d)


def model_error(fns: "StepFunctions", ocp: OCP, qp: QP, lam_a: np.ndarray, w: np.ndarray, d: np.ndarray,
                p: np.ndarray) -> float:
    """How far the QP's model of the l1 merit missed it after the full step d from w (the generated
    controller's NAME_model_error): |phi(w + d) - f(w) - q(d)| / max(1, |f(w + d)|), phi = f + nu
    |viol|_1 with nu the QP's largest constraint multiplier, q the QP's objective."""
    nu = float(np.max(np.abs(lam_a), initial=0.0))
    wd = w + d
    f = fns.objective(wd, p)
    g = fns.constraints(wd, p)
    viol = float(np.sum(np.maximum(0, ocp.lbg - g) + np.maximum(0, g - ocp.ubg)))
    return abs(f + nu * viol - fns.objective(w, p) - qp_objective(qp, d)) / max(1.0, abs(f))


def qp_violation(qp: QP, d: np.ndarray) -> float:
    Ad = qp.A @ d
    return float(max(np.max(Ad - qp.uba), np.max(qp.lba - Ad), np.max(d - qp.ubx), np.max(qp.lbx - d), 0.0))


def solve_qp(qp: QP, solver: str = "qrqp") -> dict[str, np.ndarray]:
    """The QP by CasADi's qpsol (dense sparsity: a reference, not a fast path)."""
    H, A = ca.DM(qp.H), ca.DM(qp.A)
    opts: dict[str, Any] = {"error_on_fail": False}
    if solver == "qrqp":
        opts.update(print_iter=False, print_header=False, print_info=False)
    elif solver == "qpoases":  # its default feasibility tolerances leave ~1e-9 violations
        opts.update(printLevel="none", terminationTolerance=1e-13, boundTolerance=1e-13)
    elif solver == "osqp":
        opts.update(osqp={"verbose": False, "eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 100000, "polish": True})
    s = ca.conic("qp", solver, {"h": H.sparsity(), "a": A.sparsity()}, opts)
    r = s(h=H, g=qp.g, a=A, lba=qp.lba, uba=qp.uba, lbx=qp.lbx, ubx=qp.ubx)
    return {"x": np.asarray(r["x"]).reshape(-1), "lam_a": np.asarray(r["lam_a"]).reshape(-1),
            "lam_x": np.asarray(r["lam_x"]).reshape(-1), "success": bool(s.stats().get("success", False))}


def stage_blocks(ocp: OCP, qp: QP) -> dict[str, np.ndarray]:
    """The QP in the stage-wise form of the C solver (c_runtime/nhmpc_qp_riccati.h): Hessian
    blocks per stage, [A_k B_k], b_k, the fixed x_0, the tail rows C on x_M and the bounds."""
    nx, nu, M = ocp.nx, ocp.nu, ocp.M
    ns, nrow = nx + nu, nx * (M + 1)
    H = np.zeros((M + 1, ns, ns))
    for k in range(M + 1):
        idx = np.arange(k * ns, min((k + 1) * ns, ocp.n_w))
        H[k, :len(idx), :len(idx)] = qp.H[np.ix_(idx, idx)]
    AB = np.zeros((M, nx, ns))
    for k in range(M):
        rows = np.arange((k + 1) * nx, (k + 2) * nx)
        AB[k] = qp.A[np.ix_(rows, np.arange(k * ns, (k + 1) * ns))]
    b = np.array([-qp.lba[(k + 1) * nx:(k + 2) * nx] for k in range(M)])  # A x + B u - x+ = -g
    i_xM = ocp.x_index[M]
    return {"H": H, "g": qp.g, "AB": AB, "b": b, "x0": qp.lba[:nx], "C": qp.A[nrow:, i_xM[0]:i_xM[-1] + 1],
            "lb": qp.lbx, "ub": qp.ubx, "lg": qp.lba[nrow:], "ug": qp.uba[nrow:]}


def _stage_of(ocp: OCP, j: int) -> tuple[int, int]:
    ns = ocp.nx + ocp.nu
    k = min(j // ns, ocp.M)
    return k, j - k * ns


def qp_maps(ocp: OCP, exported: dict[str, Any]) -> dict[str, np.ndarray]:
    """Where each nonzero of the generated Jacobian and Hessian goes in the C QP's stage blocks
    (-1: a known constant entry the QP form carries itself, the -I of x_{k+1} and the I of x_0).
    Raises if the NLP is not stage-structured (a nonzero outside every block)."""
    nx, nu, M = ocp.nx, ocp.nu, ocp.M
    ns, nrow = nx + nu, nx * (M + 1)
    ng = ocp.n_g - nrow
    x_M = int(ocp.x_index[M][0])
    jac = []
    for r, c in zip(exported["jac_row"], exported["jac_col"]):
        if r < nx:
            dst = -1
        elif r < nrow:
            k, i = r // nx - 1, r % nx
            if k * ns <= c < (k + 1) * ns:
                dst = k * nx * ns + i + (c - k * ns) * nx
            elif c == (k + 1) * ns + i:
                dst = -1
            else:
                raise ValueError(f"Jacobian entry ({r}, {c}) outside the stage structure")
        elif x_M <= c < x_M + nx:  # C follows the M blocks [A_k B_k] in one array
            dst = M * nx * ns + (r - nrow) + (c - x_M) * ng
        else:
            raise ValueError(f"tail row {r} depends on variable {c}, not on x_M")
        jac.append(dst)
    h1, h2 = [], []
    for r, c in zip(exported["hess_row"], exported["hess_col"]):
        (k, i), (kc, j) = _stage_of(ocp, r), _stage_of(ocp, c)
        if k != kc:
            raise ValueError(f"Hessian entry ({r}, {c}) couples two stages")
        h1.append(k * ns * ns + i + j * ns)
        h2.append(k * ns * ns + j + i * ns)
    return {"jac": np.array(jac, dtype=int), "hess1": np.array(h1, dtype=int), "hess2": np.array(h2, dtype=int), "ng": ng}


def qp_work_size(nx: int, nu: int, N: int, ng: int) -> int:
    """nhmpc_ocpqp_work_size of c_runtime/nhmpc_qp_riccati.c (nhmpc_init checks the two agree)."""
    ns, nz = nx + nu, N * (nx + nu) + nx
    m = 2 * (nz + ng)
    return (10 * m + nz + ng * nx + 2 * ng + (N + 1) * ns * ns + 2 * nz + (N + 1) * nx * nx + (N + 1) * nx + N * nu * nu + N * nu * nx + N * nu
            + nx * ns + ns * ns + ns + 2 * ng)


def qp_iwork_size(nx: int, nu: int, N: int, ng: int) -> int:
    """nhmpc_ocpqp_iwork_size: an index per inequality, and one per row of C."""
    return 2 * (N * (nx + nu) + nx + ng) + ng


def sqp_context(ocp: OCP, exported: dict[str, Any], solver: str) -> dict[str, Any]:
    """The numbers templates/nhmpc_sqp.c.j2 needs beyond the IPOPT controller's."""
    from .codegen import c_int_array

    maps = qp_maps(ocp, exported)
    nx, nu, M, ng = ocp.nx, ocp.nu, ocp.M, maps["ng"]
    return {"sqp": {
        "rti": solver == "rti", "ng": ng, "ns": nx + nu,
        "jac_dst": c_int_array(maps["jac"]), "hess_dst1": c_int_array(maps["hess1"]), "hess_dst2": c_int_array(maps["hess2"]),
        "qp_work": qp_work_size(nx, nu, M, ng), "qp_iwork": qp_iwork_size(nx, nu, M, ng),
    }}


# ---- verify: the C controller's steps against the same QPs solved in Python -------------------
VERIFY_TOLERANCES = {
    # an RTI step's QP, C vs the same QP by qpsol: its objective (relative to max(1, |value|)), the
    # C step's constraint violation, and the step itself (scaled by max(1, |w|)); the looser bound on
    # the step because a QP can be flat along a direction: there two exact solvers agree on the
    # objective to 1e-14 and differ in the step by 7e-8 (1 of the 249 steps of the nh swing-up; the
    # baseline N = 30: objectives within 2.4e-10, steps up to 3.3e-6 apart in 6 of 249)
    "max_qp_objective_diff": 1e-8,
    "max_qp_violation": 1e-8,
    "max_qp_step_diff": 1e-5,
    # a converged SQP solve vs IPOPT's from the same state (same NLP): the objective relative to
    # max(1, |f|), and the NLP's constraint violation at the C solution; the solutions' distance
    # (scaled by max(1, |w|)) is reported, not checked: along a flat direction it reached 2e-4 on the
    # baseline N = 30 with J equal to 8.6e-9. The objectives: within 6.2e-9 (nh), 4.9e-9 (baseline N = 30),
    # 3.0e-8 (torque pendulum N = 60: IPOPT's own tol is 1e-8 on its scaled error)
    "max_converged_objective_diff": 1e-7,
    "max_converged_violation": 1e-8,
    "cost_rel_diff_rti": 2e-3,       # closed-loop J against the IPOPT controller's
    "cost_rel_diff_sqp": 1e-6,
    "max_state_box_excess": 1e-3,    # plant states outside the state box, relative to its size
}


# IPOPT as the IPOPT controller's warm solves start (options.WARM_MU_INIT, WARM_PUSH), primal only: the
# second reference of a converged solve whose objective is not the first one's
WARM_BARRIER = {"mu_init": WARM_MU_INIT, "bound_push": WARM_PUSH, "bound_frac": WARM_PUSH}


def verify_sqp(build_dir, steps: int | None = None, problem=None, qp_solver: str = "qpoases") -> dict[str, Any]:
    """The C SQP / RTI controller's closed loop, checked step by step: each RTI step's QP rebuilt
    in Python at the C controller's own linearisation point (its previous plan, shifted) and solved
    by CasADi's qpsol; each converged solve against IPOPT from the same state; J against the IPOPT
    controller's closed loop (without re-seeding, which the SQP family does not do). Gauss-Newton steps
    only (the build's default): the RTI check needs no multipliers, which the C API does not expose."""
    from pathlib import Path

    from .bind import CController
    from .simulate import run_closed_loop
    from .verify import python_twin

    build_dir = Path(build_dir)
    c = CController(build_dir)
    t0 = time.perf_counter()
    try:
        solver = c.manifest["ocp"]["solver"]
        problem, ipopt = python_twin(build_dir, c.manifest, problem)
        ocp, fns = ipopt.ocp, None
        steps = problem.steps if steps is None else steps
        defaults = c.manifest["ocp"]["runtime_defaults"]
        exact = defaults.get("exact_hessian", 0)
        rti_iters, rti_tol = int(defaults.get("rti_max_iter", 1)), float(defaults.get("rti_model_tol", 0.0))
        model_errors, stop_disagreements = [], []
        warm_ipopt, warm_barrier_refs, tol_obj = None, 0, VERIFY_TOLERANCES["max_converged_objective_diff"]
        fns = StepFunctions(ocp)
        plant = problem.step_function()
        x = problem.x_init.copy()
        qp_diff, qp_obj, qp_viol, conv_diff, conv_obj, conv_viol, statuses, iters = [], [], [], [], [], [], [], []
        w_prev = None
        states = [x.copy()]
        for t in range(steps):
            u, info = c(x)
            statuses.append(info.status)
            iters.append(info.iterations)
            if not info.success:
                break
            xs, us = c.predicted()
            w_c = ocp.decision_vector(xs, us)
            xp = project_x0(problem, x)
            # a warm RTI solve is Gauss-Newton steps whatever exact_hessian says; an SQP solve of one step too
            # unless that step was exact
            if w_prev is not None and (solver == "rti" or (info.iterations == 1 and not exact)):
                # the C solve's steps again (an RTI solve takes 1 to rti_max_iter), each QP by qpsol at
                # the Python iterate: the last one's solution against the C plan; and whether the
                # model error agrees with the C controller's choice to stop there
                w_lin = ocp.shift(w_prev)
                w_lin[ocp.x_index[0]] = xp
                for j in range(info.iterations):
                    if j:
                        err = model_error(fns, ocp, qp, sol["lam_a"], w_lin, sol["x"], xp)
                        model_errors.append(err)
                        if err <= rti_tol:  # the C controller took another step where Python would stop
                            stop_disagreements.append((t, j, err))
                        w_lin = w_lin + sol["x"]
                    qp = fns.qp(w_lin, xp, np.zeros(ocp.n_g), "gauss-newton")
                    qp.lbx[:ocp.nx], qp.ubx[:ocp.nx] = -np.inf, np.inf  # x_0 is fixed by its row (as in C)
                    sol = solve_qp(qp, qp_solver)
                if solver == "rti" and info.iterations < rti_iters:
                    err = model_error(fns, ocp, qp, sol["lam_a"], w_lin, sol["x"], xp)
                    model_errors.append(err)
                    if err > rti_tol and np.max(np.abs(sol["x"]) / np.maximum(1.0, np.abs(w_lin))) > SQP_STEP_TOL:
                        stop_disagreements.append((t, info.iterations, err))  # C stopped, Python would not
                w_py = w_lin + sol["x"]
                qp_diff.append(float(np.max(np.abs(w_c - w_py) / np.maximum(1.0, np.abs(w_py)))))
                d_c = w_c - w_lin
                obj_c, obj_py = qp_objective(qp, d_c), qp_objective(qp, sol["x"])
                qp_obj.append(abs(obj_c - obj_py) / max(1.0, abs(obj_py)))
                qp_viol.append(qp_violation(qp, d_c))
            else:  # a solve to convergence: the NLP's solution, as IPOPT finds it from the same start
                guess = ocp.initial_guess(xp) if w_prev is None else ocp.shift(w_prev)
                guess[ocp.x_index[0]] = xp
                ref, ref_info = ipopt.solve(xp, guess)
                if ref_info.success:
                    w_ref = np.asarray(ref["x"]).reshape(-1)
                    f_c, f_ref = fns.objective(w_c, xp), fns.objective(w_ref, xp)
                    if w_prev is not None and abs(f_c - f_ref) > tol_obj * max(1.0, abs(f_ref)):
                        # another local solution: IPOPT's path from a warm start depends on its barrier, and
                        # the IPOPT controller's warm solves start at warm_start_mu_init with small pushes
                        if warm_ipopt is None:
                            warm_ipopt = ocp.nlpsol(extra=WARM_BARRIER)
                        r2 = warm_ipopt(x0=guess, p=ocp.nlp_parameter(xp), lbx=ocp.lbw, ubx=ocp.ubw, lbg=ocp.lbg, ubg=ocp.ubg)
                        if warm_ipopt.stats().get("success", False):
                            w2 = np.asarray(r2["x"]).reshape(-1)
                            f2 = fns.objective(w2, xp)
                            if abs(f_c - f2) < abs(f_c - f_ref):
                                w_ref, f_ref = w2, f2
                                warm_barrier_refs += 1
                    conv_diff.append(float(np.max(np.abs(w_c - w_ref) / np.maximum(1.0, np.abs(w_ref)))))
                    conv_obj.append(abs(f_c - f_ref) / max(1.0, abs(f_ref)))
                    g_c = fns.constraints(w_c, xp)
                    conv_viol.append(float(max(np.max(ocp.lbg - g_c), np.max(g_c - ocp.ubg), 0.0)))
            w_prev = w_c
            x = np.asarray(plant(x, u)).reshape(-1)
            states.append(x.copy())
        ipopt.reset()
        loop_ipopt = run_closed_loop(problem, ipopt, steps=steps)
    finally:
        c.close()
    states = np.array(states)
    size = np.where(np.isfinite(problem.x_ub - problem.x_lb), problem.x_ub - problem.x_lb, 1.0)
    excess = np.maximum(0, np.maximum(problem.x_lb - states, states - problem.x_ub)) / size
    excess = np.where(np.isfinite(excess), excess, 0.0)
    loop_c_cost = _closed_loop_cost(problem, build_dir, steps)
    cost_rel = abs(loop_c_cost - loop_ipopt.cost) / max(1e-12, abs(loop_ipopt.cost))
    tol_cost = VERIFY_TOLERANCES["cost_rel_diff_rti" if solver == "rti" else "cost_rel_diff_sqp"]
    result = {
        "build": str(build_dir), "solver": solver, "problem": problem.name, "controller": ocp.spec.controller,
        "horizon": ocp.M, "tail": ocp.spec.tail, "steps": len(statuses), "steps_requested": steps,
        "all_ok": all(s == "ok" for s in statuses), "qp_steps_compared": len(qp_diff),
        "max_qp_step_diff": max(qp_diff, default=0.0), "qp_steps_over_1e-8": int(np.sum(np.array(qp_diff) > 1e-8)),
        "max_qp_objective_diff": max(qp_obj, default=0.0), "max_qp_violation": max(qp_viol, default=0.0),
        "converged_solves_compared": len(conv_diff),
        "max_converged_diff": max(conv_diff, default=0.0), "max_converged_objective_diff": max(conv_obj, default=0.0),
        "max_converged_violation": max(conv_viol, default=0.0),
        "converged_warm_barrier_refs": warm_barrier_refs,
        "rti_steps_per_solve": float(np.mean(iters[1:])) if solver == "rti" and len(iters) > 1 else None,
        "rti_stop_disagreements": stop_disagreements, "cost_c": loop_c_cost, "cost_ipopt": loop_ipopt.cost,
        "cost_rel_diff": cost_rel, "max_state_box_excess": float(excess.max()), "max_iterations": int(max(iters, default=0)),
        "qp_solver": qp_solver, "tolerances": VERIFY_TOLERANCES, "seconds": time.perf_counter() - t0,
    }
    failed = [k for k in ("max_qp_step_diff", "max_qp_objective_diff", "max_qp_violation", "max_converged_objective_diff",
                          "max_converged_violation", "max_state_box_excess") if not result[k] <= VERIFY_TOLERANCES[k]]
    if not cost_rel <= tol_cost:
        failed.append("cost_rel_diff")
    # a stop (or a further step) of the C controller where Python's model error is on the other side
    # of rti_model_tol by more than 1 % of it (within that the two evaluations' rounding may decide)
    if any(abs(err - rti_tol) > 0.01 * rti_tol for _, _, err in stop_disagreements):
        failed.append("rti_stop_disagreements")
    if not result["all_ok"] or len(statuses) < steps or not loop_ipopt.feasible:
        failed.append("feasibility")
    if solver == "rti" and not exact and not qp_diff:
        failed.append("no RTI step compared")
    result["failed_checks"], result["passed"] = failed, not failed
    return result


def _closed_loop_cost(problem, build_dir, steps: int) -> float:
    from .bind import CController
    from .simulate import run_closed_loop

    with CController(build_dir) as c:
        return run_closed_loop(problem, c, steps=steps).cost


def format_verify(r: dict[str, Any]) -> str:
    tol = r["tolerances"]
    cost_tol = tol["cost_rel_diff_rti" if r["solver"] == "rti" else "cost_rel_diff_sqp"]
    rows = [
        ("every solve ok", str(r["all_ok"]), "True"),
        (f"RTI QPs vs qpsol ({r['qp_steps_compared']}): objective", f"{r['max_qp_objective_diff']:.3e}", f"{tol['max_qp_objective_diff']:.0e}"),
        ("  C step's constraint violation", f"{r['max_qp_violation']:.3e}", f"{tol['max_qp_violation']:.0e}"),
        (f"  step ({r['qp_steps_over_1e-8']} over 1e-8)", f"{r['max_qp_step_diff']:.3e}", f"{tol['max_qp_step_diff']:.0e}"),
        (f"converged vs IPOPT ({r['converged_solves_compared']}; {r.get('converged_warm_barrier_refs', 0)} warm barrier): objective", f"{r['max_converged_objective_diff']:.3e}",
         f"{tol['max_converged_objective_diff']:.0e}"),
        ("  C solution's constraint violation", f"{r['max_converged_violation']:.3e}", f"{tol['max_converged_violation']:.0e}"),
        ("  solutions' distance (reported)", f"{r['max_converged_diff']:.3e}", ""),
        *([("RTI steps per warm solve (mean)", f"{r['rti_steps_per_solve']:.3f}", ""),
           ("  stops unlike Python's model error", str(len(r["rti_stop_disagreements"])), "0")]
          if r.get("rti_steps_per_solve") is not None else []),
        ("closed loop J (C / IPOPT)", f"{r['cost_c']:.6f} / {r['cost_ipopt']:.6f}", ""),
        ("closed loop J rel. diff", f"{r['cost_rel_diff']:.3e}", f"{cost_tol:.0e}"),
        ("state box excess / box size", f"{r['max_state_box_excess']:.3e}", f"{tol['max_state_box_excess']:.0e}"),
    ]
    lines = [f"verify {r['build']}: {r['controller']} (horizon {r['horizon']}, tail {r['tail']}), {r['solver']} solver, "
             f"{r['steps']} steps", f"{'check':<36}{'measured':>26}{'tolerance':>12}"]
    lines += [f"{a:<36}{b:>26}{c:>12}" for a, b, c in rows]
    lines.append("PASSED" if r["passed"] else f"FAILED: {', '.join(r['failed_checks'])}")
    return "\n".join(lines)
