"""Controllers behind one interface: ``controller(x) -> (u, SolveInfo)``.

The closed-loop harness, verification and benchmarks take any of them: the pure-Python
MPC (CasADi + IPOPT), the imitation network, and the compiled C controller
(:mod:`nhcodegen.bind`).
"""

from __future__ import annotations

import collections
import dataclasses
import time
from typing import Protocol

import numpy as np

from .network import MLP
from .ocp import OCP, OCPSpec, project_x0, x0_outside_box
from .options import check as check_option, defaults as option_defaults, ipopt_warm_start_options

SUCCESS_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
TIME_LIMIT_STATUSES = ("Maximum_CpuTime_Exceeded", "Maximum_WallTime_Exceeded")
IPOPT_MAX_ITER = 3000  # IPOPT's own default, where the OCP's options leave max_iter out
CAPPED_SOLVERS = 4  # IPOPT instances a PythonMPC keeps for runs capped below max_iter


@dataclasses.dataclass
class SolveInfo:
    success: bool
    status: str
    iterations: int
    solve_time: float  # seconds, wall clock of the solve alone
    objective: float = float("nan")
    # seconds of the solving thread's CPU time in the solve alone (the wall clock also counts the
    # time the machine held the thread)
    cpu_time: float = float("nan")


class Controller(Protocol):
    name: str
    backend: str

    def reset(self) -> None: ...

    # run-time parameters (problems with parameters): validated, used from the next call on
    def set_parameters(self, p) -> None: ...

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, SolveInfo]: ...


def no_parameters(problem, who: str):
    from .errors import NhError

    return NhError(f"{who}: problem {problem.name!r} has no run-time parameters; drop the parameter schedule (--param)")


def safe_input(problem, plan: np.ndarray | None, failures: int) -> np.ndarray:
    """The input applied when a solve fails or x is invalid (the C controller's policy):
    the next stage of the last successful plan (one further per consecutive failure),
    the reference input u_ref (the equilibrium input; zero by default) once that plan is
    used up, clipped to the input box."""
    k = 1 + failures
    u = plan[k] if plan is not None and k < len(plan) else problem.u_ref
    return np.clip(np.nan_to_num(u, nan=0.0), problem.u_lb, problem.u_ub)


def accepted(sol, info: SolveInfo) -> bool:
    """Whether a solve's solution is a plan to take: solved and finite."""
    return info.success and bool(np.isfinite(np.asarray(sol["x"])).all())


class PythonMPC:
    """Pure-Python MPC: ``casadi.nlpsol('ipopt')`` with a shifted warm start.

    ``warm_start="primal-dual"`` is the generated C controller's default: after a successful
    solve the next one starts from the shifted primal and dual solution, with the pushes and
    the barrier of the option table (:func:`options.ipopt_warm_start_options`); a solve with
    no previous solution is a cold start with IPOPT's own mu_init, as in C, from each of the
    first ``cold_starts`` starting points of :meth:`OCP.cold_guess` (the runtime option of the
    same name; the solution of lowest objective is kept). A warm solve after a successful one
    that fails (not for time) or whose objective rose by more than ``reseed_rise`` is re-seeded
    from the first ``reseed_starts`` of those points, as the C controller's (the runtime options
    of the same names; their defaults those of a controller with or without a network, as the OCP's).
    The runs of one solve take at most ``solve_max_iter`` IPOPT iterations together, each at most
    max_iter, as in C."""

    backend = "python"

    def __init__(self, ocp: OCP, *, warm_start: str = "primal", expand: bool = True, cold_starts: int | None = None,
                 reseed_starts: int | None = None, reseed_rise: float | None = None, solve_max_iter: int | None = None):
        if warm_start not in ("primal", "primal-dual"):
            raise ValueError(f"warm_start must be 'primal' or 'primal-dual', got {warm_start!r}")
        self.ocp, self.problem = ocp, ocp.problem
        self.name = ocp.spec.controller
        self.warm_start = warm_start
        for name, value in (("cold_starts", cold_starts), ("reseed_starts", reseed_starts), ("reseed_rise", reseed_rise),
                            ("solve_max_iter", solve_max_iter)):
            if value is not None:
                check_option(name, value)  # the C controller's own range
        defaults = option_defaults(network=ocp.network is not None)
        self.cold_starts = int(defaults["cold_starts"] if cold_starts is None else cold_starts)
        self.reseed_starts = int(defaults["reseed_starts"] if reseed_starts is None else reseed_starts)
        self.reseed_rise = float(defaults["reseed_rise"] if reseed_rise is None else reseed_rise)
        self.solve_max_iter = int(defaults["solve_max_iter"] if solve_max_iter is None else solve_max_iter)
        self.max_iter = int(ocp.ipopt_options.get("max_iter", IPOPT_MAX_ITER))
        self._expand = expand
        # (from the last duals, max_iter): nlpsol; those of max_iter kept, the capped ones the most recent few
        self._solvers: collections.OrderedDict[tuple[bool, int], object] = collections.OrderedDict()
        self._solver(False, self.max_iter)  # made here, so that the first solve's time is the solve's
        if warm_start == "primal-dual":
            self._solver(True, self.max_iter)
        self.params = None if not self.problem.n_p else self.problem.p_nominal.copy()
        self.reset()

    def _solver(self, from_duals: bool, max_iter: int):
        """The nlpsol of a run (from the last duals or not) capped at max_iter iterations. One is
        made per cap (about 0.2 s and 17 MB for the pendulum's), so of the runs that solve_max_iter
        cuts short only the last CAPPED_SOLVERS caps are kept."""
        key = (from_duals, max_iter)
        if key in self._solvers:
            self._solvers.move_to_end(key)
            return self._solvers[key]
        extra = {**(ipopt_warm_start_options() if from_duals else {}), "max_iter": max_iter}
        self._solvers[key] = self.ocp.nlpsol(expand=self._expand, extra=extra)
        capped = [k for k in self._solvers if k[1] != self.max_iter]
        for old in capped[:max(0, len(capped) - CAPPED_SOLVERS)]:
            del self._solvers[old]
        return self._solvers[key]

    def set_parameters(self, p) -> None:
        """The run-time parameters of the next solves (checked against their box; the warm
        start is kept: the same NLP with other data)."""
        if not self.problem.n_p:
            raise no_parameters(self.problem, "parameters")
        self.params = self.problem.check_parameters(p)

    def reset(self) -> None:
        self.lam_x: np.ndarray | None = None
        self.lam_g: np.ndarray | None = None
        self.w_opt: np.ndarray | None = None
        self.failures = 0  # consecutive failed solves since the last success
        self.last_objective: float | None = None  # of the last solve, if it succeeded

    def solve(self, x: np.ndarray, w_guess: np.ndarray | None = None, params: np.ndarray | None = None,
              cold: bool = False, max_iter: int | None = None):
        """One solve from state x (at the parameters ``params``, else the controller's; ``cold``:
        from w_guess without the last duals; ``max_iter``: fewer iterations than the controller's
        max_iter); returns the raw solution dict and SolveInfo (no state change)."""
        ocp = self.ocp
        w0 = ocp.initial_guess(x) if w_guess is None else w_guess
        p = ocp.nlp_parameter(x, self.params if params is None else params)
        args = dict(x0=w0, p=p, lbx=ocp.lbw, ubx=ocp.ubw, lbg=ocp.lbg, ubg=ocp.ubg)
        cap = self.max_iter if max_iter is None else min(self.max_iter, max_iter)
        solver = self._solver(False, cap)
        if self.warm_start == "primal-dual" and self.lam_x is not None and w_guess is not None and not cold:
            lam_g0, lam_x0 = ocp.shift_duals(self.lam_g, self.lam_x)
            args.update(lam_x0=lam_x0, lam_g0=lam_g0)
            solver = self._solver(True, cap)
        t0, cpu0 = time.perf_counter(), time.thread_time()
        sol = solver(**args)
        elapsed, cpu = time.perf_counter() - t0, time.thread_time() - cpu0
        stats = solver.stats()
        status = stats.get("return_status", "unknown")
        info = SolveInfo(success=status in SUCCESS_STATUSES, status=status,
                         iterations=int(stats.get("iter_count", 0)), solve_time=elapsed,
                         objective=float(sol["f"]), cpu_time=cpu)
        return sol, info

    def warm_start_guess(self, x: np.ndarray) -> np.ndarray | None:
        """Shifted last successful solution with x_0 replaced by x (None: cold start)."""
        if self.w_opt is None:
            return None
        guess = self.ocp.shift(self.w_opt)
        guess[self.ocp.x_index[0]] = x
        return guess

    def _fail(self, info: SolveInfo) -> tuple[np.ndarray, SolveInfo]:
        plan = None if self.w_opt is None else self.ocp.inputs(self.w_opt)
        u = safe_input(self.problem, plan, self.failures)
        if self.w_opt is not None:
            self.failures += 1
        return u, info

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, SolveInfo]:
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape != (self.problem.nx,) or not np.isfinite(x).all():
            return self._fail(SolveInfo(False, "Invalid_X0", 0, 0.0, cpu_time=0.0))
        if x0_outside_box(self.problem, x):
            return self._fail(SolveInfo(False, "X0_Out_Of_Bounds", 0, 0.0, cpu_time=0.0))
        x = project_x0(self.problem, x)
        if self.w_opt is None:
            sol, info = self._best_of(x, self.cold_starts)
        else:
            sol, info = self._warm_solve(x)
        if not accepted(sol, info):
            self.last_objective = None
            return self._fail(info)
        self.w_opt, self.failures, self.last_objective = np.asarray(sol["x"]).reshape(-1), 0, info.objective
        self.lam_x = np.asarray(sol["lam_x"]).reshape(-1)
        self.lam_g = np.asarray(sol["lam_g"]).reshape(-1)
        u0 = self.ocp.inputs(self.w_opt)[0]
        return np.clip(u0, self.problem.u_lb, self.problem.u_ub), info

    def _warm_solve(self, x: np.ndarray):
        """The solve from the shifted plan, re-seeded where it failed or its objective rose."""
        sol, info = self.solve(x, self.warm_start_guess(x), max_iter=self.solve_max_iter)
        if self.last_objective is None:
            return sol, info
        if accepted(sol, info):
            rose = info.objective > self.last_objective + self.reseed_rise
        else:
            rose = info.status not in TIME_LIMIT_STATUSES
        if not rose:
            return sol, info
        return self._best_of(x, self.reseed_starts, (sol, info), margin=self.reseed_rise)

    def _best_of(self, x: np.ndarray, count: int, warm=None, margin: float = 0.0):
        """The solves from the first ``count`` cold starting points (after the warm one, if
        given); the accepted one of lowest objective, a later one replacing it only where lower by
        more than ``margin`` (else the first's failure), with the iterations of all of them, at
        most ``solve_max_iter`` together. Each IPOPT run has its own time limits here (the C
        controller's max_wall_time holds for the whole solve)."""
        best, first = None, None
        runs = [] if warm is None else [warm]
        for g in range(count):
            left = self.solve_max_iter - sum(info.iterations for _, info in runs)
            if left <= 0:
                break
            guess = self.ocp.cold_guess(x, g, self.params)
            if guess is not None:
                runs.append(self.solve(x, guess, cold=True, max_iter=left))
                if runs[-1][1].status in TIME_LIMIT_STATUSES:  # a time limit ends the runs, as in C
                    break
        iterations, elapsed, cpu = 0, 0.0, 0.0
        for sol, info in runs:
            iterations, elapsed, cpu = iterations + info.iterations, elapsed + info.solve_time, cpu + info.cpu_time
            if accepted(sol, info) and (best is None or info.objective < best[1].objective - margin):
                best = (sol, info)
            first = first or (sol, info)
        sol, info = best or first
        return sol, dataclasses.replace(info, iterations=iterations, solve_time=elapsed, cpu_time=cpu)

    def predicted_states(self) -> np.ndarray | None:
        return None if self.w_opt is None else self.ocp.states(self.w_opt, self.params)


def tail_problem(problem, tail: int, gamma: float) -> "PythonMPC":
    """The tail problem: ``tail`` stages from a given x_M, every one tightened by gamma (Phi_gamma's
    last stages: Phi_gamma with M = 0, the problem that labels datagen's off-path samples). Its
    optimum from x_M is what a state network is trained to predict there."""
    return PythonMPC(OCP(problem, OCPSpec("phi_gamma", 0, tail, gamma)))


def make_python_controller(problem, ctrl: str, horizon: int, tail: int, model: str | None, warm_start: str = "primal",
                           reseed_starts: int | None = None):
    """Any controller of the paper with the pure-Python backend; returns (controller, network).
    ``reseed_starts``: the runtime option of that name (None: its default)."""
    from .models import controller_network

    network = controller_network(problem, ctrl, horizon, tail, model)
    if network is not None:
        from .problem import check_network_problem

        check_network_problem(network.metadata, problem, f"--model {model}")
    from .variants import get

    if not get(ctrl).optimising:
        return ImitationController(problem, network), network
    return (PythonMPC(OCP(problem, OCPSpec(ctrl, horizon, tail), network), warm_start=warm_start,
                      reseed_starts=reseed_starts), network)


class ImitationController:
    """u = f_imit(x): no optimisation and, as in the paper, no clipping to the input box."""

    backend = "python"
    name = "imitation"

    def __init__(self, problem, network: MLP):
        if network.kind != "imitation" or network.n_in != problem.nx or network.n_out != problem.nu:
            from .errors import NhError

            raise NhError(f"network: the imitation controller needs an imitation network {problem.nx} -> {problem.nu}, "
                          f"got a {network.kind} network {network.n_in} -> {network.n_out}")
        self.problem, self.network = problem, network

    def reset(self) -> None:
        pass

    def set_parameters(self, p) -> None:
        raise no_parameters(self.problem, "the imitation controller")

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, SolveInfo]:
        t0, cpu0 = time.perf_counter(), time.thread_time()
        u = self.network(np.asarray(x, dtype=float))
        elapsed, cpu = time.perf_counter() - t0, time.thread_time() - cpu0
        ok = bool(np.isfinite(u).all())
        return u, SolveInfo(ok, "Evaluated" if ok else "Invalid_Output", 0, elapsed, cpu_time=cpu)
