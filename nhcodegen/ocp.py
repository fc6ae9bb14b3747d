"""OCP builder: one multiple-shooting NLP for every controller variant.

Decision vector (interleaved, which keeps the KKT matrix banded)::

    w = [x_0, u_0, x_1, u_1, ..., x_{M-1}, u_{M-1}, x_M]

Constraints ``g = [x_0 - x_init, x_{k+1} - F(x_k, u_k) (k < M), tail bounds]``; the
initial state is the parameter ``p = x_init``, so one NLP serves every solve. A problem
with run-time parameters appends them: ``p = [x_init; params]`` (fixed data of each solve:
the dynamics, the references and the network's input (x_M, params) depend on them).

Variants (``controller``; the table is :mod:`nhcodegen.variants`, and the terms below are
composed from its properties, never from a variant's name). Costs weigh deviations from the
problem's reference (x - x_ref, u - u_ref; zero by default).

* ``baseline`` / ``short``: the plain OCP with horizon N or M (terminal weight P).
* ``nh``: x~_{M+1..N} = f_s(x_M) closes the problem with the cost sum x~'Q x~ (the last
  one weighted by P) and hard bounds x~ in X; ``nh-nobounds`` drops the bounds;
  ``nh-soft`` replaces them by a penalty on their violation (scaled by the box's
  half-widths), so a wrong prediction costs but never makes the problem infeasible.
* ``cost``: f_c(x_M) = [tail state cost, tail input cost] is added to the objective.
* ``phi_gamma``: the data-generation OCP of horizon M + tail whose stages after M use
  the box tightened by gamma (infinity-norm ball).

The same CasADi expressions feed the pure-Python solver (``casadi.nlpsol``) and the
C code generator, so the two backends solve the same problem by construction.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import casadi as ca
import numpy as np

from . import variants
from .errors import NhError
from .network import MLP
from .problem import Problem, check_network_parameters
from .variants import NETWORK_KIND, OPTIMISING
# nh-soft: weight of the penalty per unit of violation relative to the box half-width,
# rho * (sqrt(v^2 + eps^2) - eps) for v = max(0, violation): an L1 penalty rounded off within
# eps, so IPOPT sees a C1 objective (a bare max(0, v) kink makes it stall for thousands of
# iterations). The tail is a prediction whose labels keep gamma inside the box, so what the
# penalty mostly prices is the network's error: at 1e3 a small error near a bound made the
# network pessimistic about the better plan and the closed loop swung once more; 50 keeps the
# predicted tails in the box on the nominal swing-up and follows the baseline's median J over
# random starts (docs/robustness.md, "The soft tail penalty's weight").
SOFT_TAIL_PENALTY = 50.0
SOFT_TAIL_EPS = 1e-2
# A network of several heads (candidate tails, say one per swing direction) is costed by the
# soft minimum -T log sum exp(-c_k / T) of its heads' tail terms c_k: within T of the cheapest
# head's, and smooth where two heads cost the same, so IPOPT's derivatives stay defined.
HEADS_TEMPERATURE = 1.0

# IPOPT settings shared by both backends (the C side passes the same strings).
# max_iter bounds the work of a failed solve: with IPOPT's 3000 a solve that never
# converges ran for 7-10 s (C backend). Successful solves of 100 random closed loops
# (pendulum, docs/robustness.md) need a median of 3 iterations and 99.9 % need at most
# 100; one that needs more is, in those runs, almost always on its way to failing anyway.
DEFAULT_IPOPT_OPTIONS: dict[str, Any] = {
    "tol": 1e-8,
    "max_iter": 100,
    # refine a KKT solve only when its residual asks for it (IPOPT still checks it): the default
    # 1 always spends a second back-solve and residual. Same iterates on the swing-up, -6 % of
    # the instructions of the nh (8, 22) closed loop (callgrind).
    "min_refinement_steps": 0,
}


# x_init outside the state box by more than this (times max(1, |bound|)) is rejected
# without a solve; closer it is projected (project_x0) onto the box widened by
# X0_SOLVER_MARGIN, half of IPOPT's bound relaxation (bound_relax_factor 1e-8): further out
# the NLP is infeasible and ends after a long solve, closer the excess stays visible.
X0_BOUND_TOL = 1e-6
X0_SOLVER_MARGIN = 5e-9
IPOPT_INFINITY = 1e19  # IPOPT's nlp_lower/upper_bound_inf: a bound beyond it is no bound


def outside_box(values: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
    """Per row of ``values``: does any component lie outside [lb, ub] by more than
    X0_BOUND_TOL * max(1, |bound|), or is it NaN?"""
    values = np.asarray(values, dtype=float).reshape(-1, np.size(lb))
    tol_lb = X0_BOUND_TOL * np.maximum(1.0, np.abs(lb))
    tol_ub = X0_BOUND_TOL * np.maximum(1.0, np.abs(ub))
    return np.any((values < lb - tol_lb) | (values > ub + tol_ub) | np.isnan(values), axis=1)


def x0_outside_box(problem: Problem, x: np.ndarray) -> bool:
    return bool(outside_box(x, problem.x_lb, problem.x_ub)[0])


def project_x0(problem: Problem, x: np.ndarray) -> np.ndarray:
    """An accepted x0 clipped to the box widened by X0_SOLVER_MARGIN * max(1, |bound|): what
    is solved (as nhmpc_solve does)."""
    lb = problem.x_lb - X0_SOLVER_MARGIN * np.maximum(1.0, np.abs(problem.x_lb))
    ub = problem.x_ub + X0_SOLVER_MARGIN * np.maximum(1.0, np.abs(problem.x_ub))
    return np.minimum(np.maximum(x, lb), ub)


@dataclasses.dataclass(frozen=True)
class OCPSpec:
    controller: str
    horizon: int  # shooting intervals with the real model (N for baseline, M otherwise)
    tail: int = 0  # stages given by the network (nh, nh-nobounds, cost) or tightened (phi_gamma)
    gamma: float = 0.0  # tightening of the tail stages (phi_gamma only)

    def __post_init__(self) -> None:
        variant = variants.BY_NAME.get(self.controller)
        if variant is None or not variant.optimising:
            raise NhError(f"controller {self.controller!r}: not an optimisation-based controller; choose one of {', '.join(OPTIMISING)}")
        # phi_gamma with M = 0 is the tail's own problem (every stage tightened): it labels off-path states
        least = 0 if self.controller == "phi_gamma" else 1
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, (int, np.integer)) or self.horizon < least:
            raise NhError(f"horizon {self.horizon}: must be an integer >= {least}", args_named=("horizon",))
        if isinstance(self.tail, bool) or not isinstance(self.tail, (int, np.integer)) or self.tail < 0:
            raise NhError(f"tail {self.tail}: must be a non-negative integer", args_named=("tail",))
        needs_tail = variant.needs_tail
        if needs_tail and self.tail < 1:
            raise NhError(f"tail {self.tail}: the {self.controller} controller needs a tail of at least 1 stage",
                          args_named=("tail",))
        if not needs_tail and self.tail != 0:
            raise NhError(f"tail {self.tail}: the {self.controller} controller has no network stages; it takes 0",
                          args_named=("tail",))
        if not np.isfinite(self.gamma) or self.gamma < 0:
            raise NhError(f"gamma {self.gamma}: must be a non-negative number", args_named=("gamma",))

    @property
    def total_horizon(self) -> int:
        return self.horizon + self.tail

    @property
    def variant(self) -> variants.Variant:
        return variants.get(self.controller)


def within_sparsity(expr: ca.MX, sparsity: ca.Sparsity, what: str = "the Gauss-Newton Hessian") -> ca.MX:
    """expr in the given (larger) sparsity pattern; raises if expr has a nonzero outside it."""
    if not expr.sparsity().is_subset(sparsity):
        raise RuntimeError(f"{what} has a nonzero outside the pattern of CasADi's own derivative")
    return ca.project(expr, sparsity)


def stage_derivatives(problem: Problem) -> tuple[ca.Function, ca.Function]:
    """One stage's dynamics Jacobian d x_next / d(x, u) and Lagrangian Hessian
    triu(d2 (lam' x_next) / d(x, u)2), as SX functions with common subexpressions eliminated.
    CasADi's AD of the MX NLP calls the step's forward and forward-over-adjoint derivatives
    instead, which are 1.3-4x as many operations (sin and cos of the same angle recomputed in
    every direction); the NLP's stage derivatives are these blocks (OCP.stage_jacobian_hessian)."""
    x, u, lam = ca.SX.sym("x", problem.nx), ca.SX.sym("u", problem.nu), ca.SX.sym("lam", problem.nx)
    extra = [ca.SX.sym("p", problem.n_p)] if problem.n_p else []
    z, x_next = ca.vertcat(x, u), problem.step_function()(x, u, *extra)
    names = ["x", "u", "p"][:2 + len(extra)]
    jac = ca.Function("stage_jac", [x, u, *extra], [ca.jacobian(x_next, z)], names, ["jac"], {"cse": True})
    hess = ca.Function("stage_hess", [x, u, lam, *extra], [ca.triu(ca.hessian(ca.dot(lam, x_next), z)[0])],
                       [*names[:2], "lam", *names[2:]], ["triu_hess"], {"cse": True})
    return jac, hess


class OCP:
    """The NLP of one controller, built once; solves differ only in ``p`` and the start."""

    def __init__(self, problem: Problem, spec: OCPSpec, network: MLP | None = None,
                 ipopt_options: dict[str, Any] | None = None):
        self.problem, self.spec, self.network = problem, spec, network
        self.ipopt_options = {**DEFAULT_IPOPT_OPTIONS, **(ipopt_options or {})}
        variant = spec.variant
        nx, nu, M = problem.nx, problem.nu, spec.horizon
        if variant.tail == variants.TAIL_TIGHTENED:  # the tail stages are real ones
            M = spec.total_horizon
        self.nx, self.nu, self.M = nx, nu, M
        self._check_network()

        # index maps into w
        self.x_index = [np.arange(k * (nx + nu), k * (nx + nu) + nx) for k in range(M + 1)]
        self.u_index = [np.arange(k * (nx + nu) + nx, (k + 1) * (nx + nu)) for k in range(M)]
        self.n_w = M * (nx + nu) + nx

        w = ca.MX.sym("w", self.n_w)
        n_p = problem.n_p
        p = ca.MX.sym("x_init", nx) if not n_p else ca.MX.sym("p", nx + n_p)
        x_init = p if not n_p else p[:nx]
        self.params = [] if not n_p else [p[nx:]]  # extra argument of the step, reference and network
        xs = [w[int(i[0]): int(i[-1]) + 1] for i in self.x_index]
        us = [w[int(i[0]): int(i[-1]) + 1] for i in self.u_index]
        step = problem.step_function()
        # sparse: structural zeros of the weights are skipped in every product and derivative
        Q, R, P = (ca.sparsify(ca.DM(a)) for a in (problem.Q, problem.R, problem.P))
        # every cost weighs the deviation from the reference; the boxes bound the real values
        if n_p:
            x_ref, u_ref = problem.reference(*self.params)
            dxs, dus = [x - x_ref for x in xs], [u - u_ref for u in us]
        else:
            x_ref, u_ref = ca.DM(problem.x_ref), ca.DM(problem.u_ref)
            dxs = [x - x_ref if problem.x_ref.any() else x for x in xs]
            dus = [u - u_ref if problem.u_ref.any() else u for u in us]

        f = 0
        g = [xs[0] - x_init]
        for k in range(M):
            f += ca.bilin(Q, dxs[k], dxs[k]) + ca.bilin(R, dus[k], dus[k])
            g.append(step(xs[k], us[k], *self.params) - xs[k + 1])
        lbw = np.tile(np.concatenate([problem.x_lb, problem.u_lb]), M)
        ubw = np.tile(np.concatenate([problem.x_ub, problem.u_ub]), M)
        lbw, ubw = np.concatenate([lbw, problem.x_lb]), np.concatenate([ubw, problem.x_ub])
        lbg, ubg = [np.zeros(nx * (M + 1))], [np.zeros(nx * (M + 1))]

        self.tail_function: ca.Function | None = None
        self.tail_choice: ca.Function | None = None
        # the network's terms through its output y = net(x_M): the objective adds cost(y),
        # g adds y itself if the tail is bounded (split_functions)
        self._net_cost: ca.Function | None = None
        self._net_rows = False
        f += ca.bilin(P if variant.terminal_weight == "P" else Q, dxs[M], dxs[M])
        self._stage_nlp = (f, ca.vertcat(*g))
        # the objective without the network's terms (the M real stages and x_M's)
        self.stage_objective = ca.Function("stage_objective", [w, p], [f])
        if variant.tail == variants.TAIL_TIGHTENED:
            for k in range(spec.horizon + 1, M + 1):
                lbw[self.x_index[k]] = problem.x_lb + spec.gamma
                ubw[self.x_index[k]] = problem.x_ub - spec.gamma
        # the network's input: x_M, then the parameters (a network trained over their box)
        net_in = xs[M] if not n_p else ca.vertcat(xs[M], *self.params)
        # the functions of the network's value get the NLP's p too when the costs depend on it
        cost_args = [] if not n_p else [p]
        if variant.tail == variants.TAIL_STATES:
            out = self.network.casadi_function("tail_net")(net_in)
            y = ca.MX.sym("y", nx * spec.tail * self.heads)
            tail = self._chosen_tail(out, variant.tail_bounds)
            self.tail_function = ca.Function("tail_states", [w, *cost_args], [tail])
            # the plan's tail from the network's output (the C runtime's MLP kernel gives y)
            self.tail_choice = ca.Function("tail_choice", [y, *cost_args], [self._chosen_tail(y, variant.tail_bounds)])
            f += self._heads_terms(out, variant.tail_bounds)
            self._net_cost = ca.Function("net_cost", [y, *cost_args], [self._heads_terms(y, variant.tail_bounds)])
            one = ca.MX.sym("tail", nx * spec.tail)
            self._tail_cost = ca.Function("tail_cost", [one, *cost_args], [self._tail_terms(one, variant.tail_bounds)])
            self._net_rows = variant.tail_bounds == variants.BOUNDS_HARD
            if self._net_rows:
                g.append(tail)
                lbg.append(np.tile(problem.x_lb, spec.tail))
                ubg.append(np.tile(problem.x_ub, spec.tail))
        elif variant.network == "cost":
            c = self.network.casadi_function("tail_cost_net")(net_in)
            f += c[0] + c[1]
            y = ca.MX.sym("y", 2)
            self._net_cost = ca.Function("net_cost", [y, *cost_args], [y[0] + y[1]])

        self.w, self.p, self.f, self.g = w, p, f, ca.vertcat(*g)
        self.lbw, self.ubw = lbw, ubw
        self.lbg, self.ubg = np.concatenate(lbg), np.concatenate(ubg)
        self.n_g = self.g.shape[0]
        self.nlp = {"x": w, "p": p, "f": f, "g": self.g}

    @property
    def heads(self) -> int:
        return self.network.heads if self.network is not None else 1

    def _head_costs(self, out: ca.MX, bounds: str) -> list[ca.MX]:
        n = self.nx * self.spec.tail
        return [self._tail_terms(out[k * n:(k + 1) * n], bounds) for k in range(self.heads)]

    def _heads_terms(self, out: ca.MX, bounds: str) -> ca.MX:
        """The objective's terms of the network's output: its one tail's, or its heads' soft minimum."""
        costs = self._head_costs(out, bounds)
        if len(costs) == 1:
            return costs[0]
        c = ca.vertcat(*costs)
        lowest = ca.mmin(c)
        return lowest - HEADS_TEMPERATURE * ca.log(ca.sum1(ca.exp(-(c - lowest) / HEADS_TEMPERATURE)))

    def _chosen_tail(self, out: ca.MX, bounds: str) -> ca.MX:
        """The plan's tail: the head whose terms are lowest (the first of equals)."""
        if self.heads == 1:
            return out
        costs = self._head_costs(out, bounds)
        n = self.nx * self.spec.tail
        chosen, best = out[:n], costs[0]
        for k in range(1, len(costs)):
            better = costs[k] < best
            chosen = ca.if_else(better, out[k * n:(k + 1) * n], chosen)
            best = ca.if_else(better, costs[k], best)
        return chosen

    def _tail_terms(self, tail: ca.MX, bounds: str) -> ca.MX:
        """The objective's terms of a predicted tail: sum x~'Q x~ on its deviations (the last
        stage weighted by P), plus, for soft tail bounds, the penalty on their violation."""
        p, nx, n = self.problem, self.nx, self.spec.tail
        Q, P = (ca.sparsify(ca.DM(a)) for a in (p.Q, p.P))
        x_ref = ca.DM(p.x_ref) if not p.n_p else p.reference(*self.params)[0]
        cost = 0
        for j in range(n):
            xt = tail[j * nx:(j + 1) * nx]
            xt = xt - x_ref if p.n_p or p.x_ref.any() else xt
            cost += ca.bilin(P if j == n - 1 else Q, xt, xt)
        if bounds == variants.BOUNDS_SOFT:
            lo, hi = np.tile(p.x_lb, n), np.tile(p.x_ub, n)
            finite = np.isfinite(lo) & np.isfinite(hi)
            scale = np.where(finite, np.maximum((hi - lo) / 2, 1e-12), 1.0)
            lo, hi = np.where(np.isfinite(lo), lo, -IPOPT_INFINITY), np.where(np.isfinite(hi), hi, IPOPT_INFINITY)
            v = (ca.fmax(0, tail - ca.DM(hi)) + ca.fmax(0, ca.DM(lo) - tail)) / ca.DM(scale)
            cost += SOFT_TAIL_PENALTY * ca.sum1(ca.sqrt(v**2 + SOFT_TAIL_EPS**2) - SOFT_TAIL_EPS)
        return cost

    def tail_objective(self, tail: np.ndarray, p: np.ndarray) -> float:
        """The objective's terms of a tail of states (x_{M+1}..x_N stage by stage, any source: the
        network's or a solved tail problem's) at the NLP's parameter ``p``."""
        if self._net_cost is None or self.tail_function is None:
            raise NhError(f"the {self.spec.controller} controller has no tail of predicted states")
        args = [] if not self.problem.n_p else [np.asarray(p, dtype=float)]
        return float(self._tail_cost(np.asarray(tail, dtype=float).reshape(-1), *args))

    def _check_network(self) -> None:
        kind = NETWORK_KIND.get(self.spec.controller)
        if kind is None:
            return
        if self.network is None:
            raise NhError(f"controller {self.spec.controller!r} needs a {kind} network: pass --model FILE")
        n_out = {"state": self.nx * self.spec.tail * self.heads, "cost": 2}[kind]
        if self.network.kind != kind:
            raise NhError(f"network: is a {self.network.kind!r} network, controller {self.spec.controller!r} needs {kind!r}")
        check_network_parameters(self.network.metadata, self.problem)
        if self.heads > 1 and self.spec.variant.tail_bounds == variants.BOUNDS_HARD:
            raise NhError(f"network: has {self.heads} heads, which the hard tail bounds of {self.spec.controller!r} cannot take; use nh-soft")
        n_in = self.nx + self.problem.n_p
        if self.network.n_in != n_in or self.network.n_out != n_out:
            raise NhError(f"network: maps {self.network.n_in} -> {self.network.n_out}, the {self.spec.controller} controller with tail {self.spec.tail} needs {n_in} -> {n_out}")

    # ---- solver construction ------------------------------------------------
    def nlpsol(self, *, expand: bool = True, extra: dict[str, Any] | None = None) -> ca.Function:
        # option_file_name "": a stray ipopt.opt in the working directory must not change the solver
        ipopt = {"print_level": 0, "sb": "yes", "option_file_name": "", **self.ipopt_options, **(extra or {})}
        opts = {"ipopt": ipopt, "print_time": False, "expand": expand, "error_on_fail": False}
        return ca.nlpsol(f"nhmpc_{self.spec.controller.replace('-', '_')}", "ipopt", self.nlp, opts)

    @property
    def has_tail_rows(self) -> bool:
        """Whether g has rows after the stages' (the nh controller's tail bounds)."""
        return self.n_g > self.nx * (self.M + 1)

    def relaxed(self) -> "OCP | None":
        """The nh problem without its tail-bound rows (nh-nobounds, same network), or None.

        A solution of it whose tail satisfies the bounds is a KKT point of the bounded problem
        (the rows inactive, multipliers zero): the C controller can solve it first and keep the
        hard bounds exactly (the runtime option lazy_tail_rows)."""
        if self.spec.controller != "nh":
            return None
        return OCP(self.problem, dataclasses.replace(self.spec, controller="nh-nobounds"), self.network,
                   ipopt_options=self.ipopt_options)

    def split_functions(self) -> dict[str, ca.Function] | None:
        """The NLP functions with the network's value y, Jacobian J = dy/dx_M and curvature
        Hc = sum_i c_i d2y_i/dx_M2 as inputs (computed once per point by the C runtime's MLP
        kernel), or None without a network. Same names, outputs and sparsity as nlpsol's
        nlp_f, nlp_g, nlp_grad_f, nlp_jac_g, nlp_hess_l; ``tail_adjoint`` gives the c of Hc:
        lam_f * dcost/dy plus the multipliers of the tail rows.

        CasADi's AD of the whole NLP pushes every colour of the Jacobian and Hessian through
        the network's matrix products; this way the network is differentiated in its nx
        inputs only, and once per point for all five callbacks. Same values up to rounding.
        """
        if self._net_cost is None:
            return None
        w, p, nx, n_w = self.w, self.p, self.nx, self.n_w
        i_xM = [int(i) for i in self.x_index[self.M]]
        f_stage, g_stage = self._stage_nlp
        n_stage, n_y = g_stage.shape[0], self._net_cost.sparsity_in(0).nnz()
        y, J, Hc = ca.MX.sym("y", n_y), ca.MX.sym("J", n_y, nx), ca.MX.sym("Hc", nx, nx)
        J_in, Hc_in, cost_args = J, Hc, []
        if self.problem.n_p:
            # the kernel differentiates in all of the network's inputs (x_M, params); only the
            # x_M block enters the NLP (the parameters are data)
            n_in = nx + self.problem.n_p
            J_in, Hc_in, cost_args = ca.MX.sym("J", n_y, n_in), ca.MX.sym("Hc", n_in, n_in), [p]
            J, Hc = J_in[:, :nx], Hc_in[:nx, :nx]
        sigma, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", self.n_g)
        cost = self._net_cost(y, *cost_args)
        dcost = ca.gradient(cost, y)

        def at_xM(block: ca.MX, rows: int) -> ca.MX:  # block in the x_M columns of a rows x n_w matrix
            out = ca.MX(rows, n_w)
            out[:, i_xM] = block
            return out

        grad_f = ca.gradient(f_stage, w) + at_xM(ca.mtimes(J.T, dcost).T, 1).T
        jac_stage, hess_stage = self.stage_jacobian_hessian(sigma, lam_g[:n_stage])
        g, jac_g = g_stage, jac_stage
        c = sigma * dcost
        if self._net_rows:
            g, jac_g = ca.vertcat(g_stage, y), ca.vertcat(jac_g, at_xM(J, n_y))
            c += lam_g[n_stage:]
        if self.heads == 1:
            jhj = ca.mtimes([J.T, sigma * ca.hessian(cost, y)[0], J])
        else:
            # J' d2cost J as the Hessian of cost(y + J z) at z = 0: nx directions, never the
            # dense (K n_y)^2 Hessian of the heads' soft minimum
            z, Jz = ca.MX.sym("z", nx), ca.MX.sym("Jz", n_y, nx)
            lin = ca.Function("jhj", [z, y, Jz, sigma, *cost_args],
                              [ca.hessian(sigma * self._net_cost(y + ca.mtimes(Jz, z), *cost_args), z)[0]])
            jhj = lin(ca.DM.zeros(nx), y, J, sigma, *cost_args)
        h_net = at_xM(jhj + Hc, nx)
        h_net = ca.vertcat(ca.MX(int(i_xM[0]), n_w), h_net, ca.MX(n_w - int(i_xM[-1]) - 1, n_w))
        hess = hess_stage + ca.triu(h_net)
        hess_gn = within_sparsity(ca.triu(ca.hessian(sigma * f_stage, w)[0] + h_net), hess.sparsity())
        xy = ["x", "p", "y"]
        return {
            "nlp_f": ca.Function("nlp_f", [w, p, y], [f_stage + cost], xy, ["f"]),
            "nlp_g": ca.Function("nlp_g", [w, p, y], [g], xy, ["g"]),
            "nlp_grad_f": ca.Function("nlp_grad_f", [w, p, y, J_in], [f_stage + cost, grad_f], [*xy, "J"], ["f", "grad_f_x"]),
            "nlp_jac_g": ca.Function("nlp_jac_g", [w, p, y, J_in], [g, jac_g], [*xy, "J"], ["g", "jac_g_x"]),
            "nlp_hess_l": ca.Function("nlp_hess_l", [w, p, sigma, lam_g, y, J_in, Hc_in], [hess],
                                      ["x", "p", "lam_f", "lam_g", "y", "J", "Hc"], ["triu_hess_gamma_x_x"]),
            "nlp_hess_gn": ca.Function("nlp_hess_gn", [w, p, sigma, lam_g, y, J_in, Hc_in], [hess_gn],
                                       ["x", "p", "lam_f", "lam_g", "y", "J", "Hc"], ["triu_hess_gamma_x_x"]),
            "tail_adjoint": ca.Function("tail_adjoint", [y, sigma, lam_g, *cost_args], [c],
                                        ["y", "lam_f", "lam_g", "p"][:3 + len(cost_args)], ["c"]),
        }

    def stage_jacobian_hessian(self, sigma: ca.MX, lam_stage: ca.MX) -> tuple[ca.MX, ca.MX]:
        """The stage rows' Jacobian d g_stage / dw and the triu Hessian of sigma f_stage +
        lam_stage' g_stage, assembled from one stage's SX derivatives (stage_derivatives) and put
        in the patterns of CasADi's own AD of the same expressions (the same values up to rounding)."""
        nx, nu, M, w = self.nx, self.nu, self.M, self.w
        n_w, n_z = self.n_w, self.nx + self.nu
        f_stage, g_stage = self._stage_nlp
        jac_f, hess_f = stage_derivatives(self.problem)
        eye = ca.MX.eye(nx)
        rows, blocks = [ca.horzcat(eye, ca.MX(nx, n_w - nx))], []
        for k in range(M):
            x, u = w[k * n_z: k * n_z + nx], w[k * n_z + nx: (k + 1) * n_z]
            rows.append(ca.horzcat(ca.MX(nx, k * n_z), jac_f(x, u, *self.params), -eye,
                                   ca.MX(nx, n_w - (k + 1) * n_z - nx)))
            blocks.append(hess_f(x, u, lam_stage[(k + 1) * nx: (k + 2) * nx], *self.params))
        jac = within_sparsity(ca.vertcat(*rows), ca.jacobian(g_stage, w).sparsity(), "the dynamics' Jacobian")
        pattern = ca.triu(ca.hessian(sigma * f_stage + ca.dot(lam_stage, g_stage), w)[0]).sparsity()
        hess = ca.diagcat(*blocks, ca.MX(nx, nx)) + ca.triu(ca.hessian(sigma * f_stage, w)[0])
        return jac, within_sparsity(hess, pattern, "the NLP's Hessian")

    def nlp_functions(self) -> dict[str, ca.Function]:
        """The five NLP functions of an NLP without a network (split_functions has them with one):
        nlpsol's objective, gradient and constraints, and nlp_jac_g and nlp_hess_l from the stage
        blocks, with the same inputs, outputs and sparsity as nlpsol's."""
        if self._net_cost is not None:
            raise RuntimeError("an NLP with a network has its functions in split_functions")
        solver = self.nlpsol(expand=False)
        sigma, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", self.n_g)
        jac, hess = self.stage_jacobian_hessian(sigma, lam_g)
        return {**{n: solver.get_function(n) for n in ("nlp_f", "nlp_g", "nlp_grad_f")},
                "nlp_jac_g": ca.Function("nlp_jac_g", [self.w, self.p], [self.g, jac], ["x", "p"], ["g", "jac_g_x"]),
                "nlp_hess_l": ca.Function("nlp_hess_l", [self.w, self.p, sigma, lam_g], [hess],
                                          ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])}

    def gauss_newton_hessian(self) -> ca.Function:
        """nlp_hess_l at lam_g = 0 (with a network, the caller passes Hc = 0): the objective's
        Hessian, the Gauss-Newton matrix of the SQP controllers. Same inputs and output sparsity as
        nlp_hess_l (split_functions' or nlpsol's), so it fills the same places; without the
        constraints' second derivatives, which nlp_hess_l evaluates even when they are multiplied
        by zero (the dynamics' Hessians: most of its cost)."""
        if self.heads > 1:  # the soft minimum's curvature across heads is not positive semi-definite
            raise NhError(f"network: has {self.heads} heads, which the Gauss-Newton controllers (rti, sqp) cannot take; "
                          "build it with --solver ipopt", args_named=("solver",))
        split = self.split_functions()
        if split is not None:
            return split["nlp_hess_gn"]
        full = self.nlpsol(expand=False).get_function("nlp_hess_l")
        sigma, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", self.n_g)
        hess = within_sparsity(ca.triu(ca.hessian(sigma * self.f, self.w)[0]), full.sparsity_out(0))
        return ca.Function("nlp_hess_gn", [self.w, self.p, sigma, lam_g], [hess],
                           ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])

    # ---- structure ---------------------------------------------------------------
    def kkt_elimination_order(self) -> np.ndarray:
        """A pivot order for IPOPT's KKT matrix of this NLP: the Riccati order.

        IPOPT's augmented system has rows [free variables | slacks of the inequalities |
        equality multipliers | inequality multipliers]. Eliminating the tail's inequality
        rows first (each slack, then its multiplier), then stage by stage backwards (u_k,
        x_k, then the rows of the constraint that defines x_k) never pivots on a multiplier
        before the variables that fill its zero diagonal, and keeps the factor banded: the
        factorisation is a Riccati recursion, stable when the stage Hessians are positive.
        Empty when IPOPT would drop fixed variables (then the runtime orders by itself).
        """
        if np.any(self.lbw == self.ubw):
            return np.zeros(0, dtype=int)
        n_x = self.n_w
        equality = self.lbg == self.ubg
        rank = np.where(equality, np.cumsum(equality) - 1, np.cumsum(~equality) - 1)
        n_c = int(equality.sum())
        n_d = self.n_g - n_c

        def rows(j: int) -> list[int]:  # the KKT rows of constraint j
            if equality[j]:
                return [n_x + n_d + int(rank[j])]
            return [n_x + int(rank[j]), n_x + n_d + n_c + int(rank[j])]

        stage_rows = self.nx * (self.M + 1)  # x_0 - p, then the dynamics of each stage
        tail = range(stage_rows, self.n_g)
        # a row with both bounds infinite has a slack without barrier (zero diagonal): it waits
        # for x_M, then its multiplier (filled by x_M) goes before its slack
        free = (self.lbg <= -IPOPT_INFINITY) & (self.ubg >= IPOPT_INFINITY) & ~equality
        order = [r for j in tail if not equality[j] and not free[j] for r in rows(j)]
        for k in range(self.M, -1, -1):
            if k < self.M:
                order += [int(i) for i in self.u_index[k]]
            order += [int(i) for i in self.x_index[k]]
            if k == self.M:
                order += [r for j in tail if equality[j] for r in rows(j)]
                order += [r for j in tail if free[j] for r in reversed(rows(j))]
            order += [r for j in range(self.nx * k, self.nx * (k + 1)) for r in rows(j)]
        order = np.array(order, dtype=int)
        assert sorted(order) == list(range(n_x + n_c + 2 * n_d)), "KKT order is not a permutation"
        return order

    # ---- trajectories ----------------------------------------------------------
    def initial_guess(self, x_init: np.ndarray) -> np.ndarray:
        w0 = np.zeros(self.n_w)
        for idx in self.x_index:
            w0[idx] = x_init
        return w0

    def cold_guess(self, x_init: np.ndarray, g: int, params: np.ndarray | None = None) -> np.ndarray | None:
        """Starting point ``g`` of a solve with no plan to shift (the runtime option cold_starts;
        the C controller's NAME_cold_guess makes the same): 0, :meth:`initial_guess`; 1-3, the
        model rolled out from x_init under the constant input u_lb, u_ub or their midpoint (input
        bounds are finite: Problem checks), each state clipped into its box and the rollout going
        on from there. None where the model's step is not finite."""
        if g == 0:
            return self.initial_guess(x_init)
        lo, hi = self.problem.u_lb, self.problem.u_ub
        u = (lo, hi, 0.5 * (lo + hi))[g - 1]
        step, extra = self.problem.step_function(), ([] if params is None else [params])
        w = np.zeros(self.n_w)
        w[self.x_index[0]] = x = np.asarray(x_init, dtype=float)
        for k in range(self.M):
            w[self.u_index[k]] = u
            x = np.asarray(step(x, u, *extra), dtype=float).reshape(-1)
            if not np.isfinite(x).all():
                return None
            x = np.clip(x, self.lbw[self.x_index[k + 1]], self.ubw[self.x_index[k + 1]])
            w[self.x_index[k + 1]] = x
        return w

    def shift(self, w_opt: np.ndarray) -> np.ndarray:
        """Shift the primal solution one stage forward; the last stage is repeated."""
        w = np.empty_like(w_opt)
        for k in range(self.M + 1):
            w[self.x_index[k]] = w_opt[self.x_index[min(k + 1, self.M)]]
        for k in range(self.M):
            w[self.u_index[k]] = w_opt[self.u_index[min(k + 1, self.M - 1)]]
        return w

    def shift_duals(self, lam_g: np.ndarray, lam_x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Shift the multipliers one stage forward, as the generated C does (nhmpc_shift_duals).

        g = [x_0 - p; F(x_k, u_k) - x_{k+1}, k < M; tail rows]: the multiplier of the
        constraint that defines x_k is the costate of x_k, so block k takes block k + 1 (block
        0, whose x_0 enters with the opposite sign, takes minus block 1), tail stage j takes
        j + 1, the bound multipliers follow their variables (like :meth:`shift`); the last
        stages repeat."""
        nx, defs = self.nx, self.M + 1
        old = np.asarray(lam_g, dtype=float).reshape(-1)
        blocks = old[:nx * defs].reshape(defs, nx)
        tail = old[nx * defs:].reshape(-1, nx)
        shifted = np.empty_like(blocks)
        shifted[0] = -blocks[1]
        shifted[1:] = blocks[np.minimum(np.arange(2, defs + 1), defs - 1)]
        tail_shifted = tail[np.minimum(np.arange(1, len(tail) + 1), len(tail) - 1)] if len(tail) else tail
        return np.concatenate([shifted.reshape(-1), tail_shifted.reshape(-1)]), self.shift(np.asarray(lam_x, dtype=float))

    def nlp_parameter(self, x_init: np.ndarray, params: np.ndarray | None = None) -> np.ndarray:
        """The NLP's p: x_init, followed by the run-time parameters (nominal if None) when the problem has them."""
        if not self.problem.n_p:
            return np.asarray(x_init, dtype=float)
        params = self.problem.p_nominal if params is None else params
        return np.concatenate([np.asarray(x_init, dtype=float).reshape(-1), np.asarray(params, dtype=float).reshape(-1)])

    def states(self, w: np.ndarray, params: np.ndarray | None = None) -> np.ndarray:
        """Predicted states x_0..x_M (M+1, nx), followed by the network tail if there is one
        (the network's tail at the parameters ``params``, nominal if None)."""
        xs = np.array([w[i] for i in self.x_index])
        if self.tail_function is not None:
            extra = [self.nlp_parameter(xs[0], params)] if self.problem.n_p else []
            tail = np.asarray(self.tail_function(w, *extra)).reshape(self.spec.tail, self.nx)
            xs = np.vstack([xs, tail])
        return xs

    def inputs(self, w: np.ndarray) -> np.ndarray:
        return np.array([w[i] for i in self.u_index])

    def decision_vector(self, xs: np.ndarray, us: np.ndarray) -> np.ndarray:
        """The NLP's w of a plan: states x_0..x_M (rows of ``xs`` past M, a tail, are not in w) and
        inputs u_0..u_{M-1}; the inverse of :meth:`states` and :meth:`inputs`."""
        w = np.empty(self.n_w)
        for k in range(self.M + 1):
            w[self.x_index[k]] = xs[k]
        for k in range(self.M):
            w[self.u_index[k]] = us[k]
        return w
