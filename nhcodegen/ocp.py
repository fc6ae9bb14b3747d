"""OCP builder: one multiple-shooting NLP for every controller variant.

Decision vector (interleaved, which keeps the KKT matrix banded)::

    w = [x_0, u_0, x_1, u_1, ..., x_{M-1}, u_{M-1}, x_M]

Constraints ``g = [x_0 - x_init, x_{k+1} - F(x_k, u_k) (k < M), tail bounds]``; the
initial state is the parameter ``p = x_init``, so one NLP serves every solve.

Variants (``controller``):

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

from .errors import NhError
from .network import MLP
from .problem import Problem

CONTROLLERS = ("baseline", "short", "nh", "nh-nobounds", "nh-soft", "cost", "imitation")
OPTIMISING = ("baseline", "short", "nh", "nh-nobounds", "nh-soft", "cost")
NETWORK_KIND = {"nh": "state", "nh-nobounds": "state", "nh-soft": "state", "cost": "cost", "imitation": "imitation"}
NH_VARIANTS = ("nh", "nh-nobounds", "nh-soft")
# nh-soft: weight of the penalty per unit of violation relative to the box half-width,
# rho * (sqrt(v^2 + eps^2) - eps) for v = max(0, violation): an L1 penalty (exact once rho
# exceeds the bounds' multipliers) rounded off within eps, so IPOPT sees a C1 objective
# (a bare max(0, v) kink makes it stall for thousands of iterations).
SOFT_TAIL_PENALTY = 1e3
SOFT_TAIL_EPS = 1e-2

# IPOPT settings shared by both backends (the C side passes the same strings).
# max_iter bounds the work of a failed solve: with IPOPT's 3000 a solve that never
# converges ran for 7-10 s (C backend). Successful solves of 100 random closed loops
# (pendulum, docs/robustness.md) need a median of 3 iterations and 99.9 % need at most
# 100; one that needs more is, in those runs, almost always on its way to failing anyway.
DEFAULT_IPOPT_OPTIONS: dict[str, Any] = {
    "tol": 1e-8,
    "max_iter": 100,
}


# x_init outside the state box by more than this (times max(1, |bound|)) is rejected
# without a solve; less is IPOPT's own bound relaxation (bound_relax_factor 1e-8).
X0_BOUND_TOL = 1e-6
IPOPT_INFINITY = 1e19  # IPOPT's nlp_lower/upper_bound_inf: a bound beyond it is no bound


def x0_outside_box(problem: Problem, x: np.ndarray) -> bool:
    tol_lb = X0_BOUND_TOL * np.maximum(1.0, np.abs(problem.x_lb))
    tol_ub = X0_BOUND_TOL * np.maximum(1.0, np.abs(problem.x_ub))
    return bool(np.any(x < problem.x_lb - tol_lb) or np.any(x > problem.x_ub + tol_ub))


@dataclasses.dataclass(frozen=True)
class OCPSpec:
    controller: str
    horizon: int  # shooting intervals with the real model (N for baseline, M otherwise)
    tail: int = 0  # stages given by the network (nh, nh-nobounds, cost) or tightened (phi_gamma)
    gamma: float = 0.0  # tightening of the tail stages (phi_gamma only)

    def __post_init__(self) -> None:
        if self.controller not in (*OPTIMISING, "phi_gamma"):
            raise NhError(f"controller {self.controller!r}: not an optimisation-based controller; choose one of {', '.join(OPTIMISING)}")
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, (int, np.integer)) or self.horizon < 1:
            raise NhError(f"--horizon {self.horizon}: must be a positive integer")
        if isinstance(self.tail, bool) or not isinstance(self.tail, (int, np.integer)) or self.tail < 0:
            raise NhError(f"--tail {self.tail}: must be a non-negative integer")
        needs_tail = self.controller in (*NH_VARIANTS, "cost", "phi_gamma")
        if needs_tail and self.tail < 1:
            raise NhError(f"--tail {self.tail}: the {self.controller} controller needs a tail of at least 1 stage")
        if not needs_tail and self.tail != 0:
            raise NhError(f"--tail {self.tail}: the {self.controller} controller has no tail; use --tail 0")
        if not np.isfinite(self.gamma) or self.gamma < 0:
            raise NhError(f"--gamma {self.gamma}: must be a non-negative number")

    @property
    def total_horizon(self) -> int:
        return self.horizon + self.tail


class OCP:
    """The NLP of one controller, built once; solves differ only in ``p`` and the start."""

    def __init__(self, problem: Problem, spec: OCPSpec, network: MLP | None = None,
                 ipopt_options: dict[str, Any] | None = None):
        self.problem, self.spec, self.network = problem, spec, network
        self.ipopt_options = {**DEFAULT_IPOPT_OPTIONS, **(ipopt_options or {})}
        nx, nu, M = problem.nx, problem.nu, spec.horizon
        if spec.controller == "phi_gamma":
            M = spec.total_horizon
        self.nx, self.nu, self.M = nx, nu, M
        self._check_network()

        # index maps into w
        self.x_index = [np.arange(k * (nx + nu), k * (nx + nu) + nx) for k in range(M + 1)]
        self.u_index = [np.arange(k * (nx + nu) + nx, (k + 1) * (nx + nu)) for k in range(M)]
        self.n_w = M * (nx + nu) + nx

        w = ca.MX.sym("w", self.n_w)
        p = ca.MX.sym("x_init", nx)
        xs = [w[int(i[0]): int(i[-1]) + 1] for i in self.x_index]
        us = [w[int(i[0]): int(i[-1]) + 1] for i in self.u_index]
        step = problem.step_function()
        # sparse: structural zeros of the weights are skipped in every product and derivative
        Q, R, P = (ca.sparsify(ca.DM(a)) for a in (problem.Q, problem.R, problem.P))

        f = 0
        g = [xs[0] - p]
        for k in range(M):
            f += ca.bilin(Q, xs[k], xs[k]) + ca.bilin(R, us[k], us[k])
            g.append(step(xs[k], us[k]) - xs[k + 1])
        lbw = np.tile(np.concatenate([problem.x_lb, problem.u_lb]), M)
        ubw = np.tile(np.concatenate([problem.x_ub, problem.u_ub]), M)
        lbw, ubw = np.concatenate([lbw, problem.x_lb]), np.concatenate([ubw, problem.x_ub])
        lbg, ubg = [np.zeros(nx * (M + 1))], [np.zeros(nx * (M + 1))]

        self.tail_function: ca.Function | None = None
        ctrl = spec.controller
        if ctrl in ("baseline", "short", "phi_gamma"):
            f += ca.bilin(P, xs[M], xs[M])
            if ctrl == "phi_gamma":
                for k in range(spec.horizon + 1, M + 1):
                    lbw[self.x_index[k]] = problem.x_lb + spec.gamma
                    ubw[self.x_index[k]] = problem.x_ub - spec.gamma
        elif ctrl in NH_VARIANTS:
            net = self.network.casadi_function("tail_net")
            tail = net(xs[M])
            self.tail_function = ca.Function("tail_states", [w], [tail])
            f += ca.bilin(Q, xs[M], xs[M])
            for j in range(spec.tail):
                xt = tail[j * nx:(j + 1) * nx]
                f += ca.bilin(P if j == spec.tail - 1 else Q, xt, xt)
            if ctrl == "nh":
                g.append(tail)
                lbg.append(np.tile(problem.x_lb, spec.tail))
                ubg.append(np.tile(problem.x_ub, spec.tail))
            elif ctrl == "nh-soft":
                lo, hi = np.tile(problem.x_lb, spec.tail), np.tile(problem.x_ub, spec.tail)
                finite = np.isfinite(lo) & np.isfinite(hi)
                scale = np.where(finite, np.maximum((hi - lo) / 2, 1e-12), 1.0)
                lo, hi = np.where(np.isfinite(lo), lo, -IPOPT_INFINITY), np.where(np.isfinite(hi), hi, IPOPT_INFINITY)
                v = (ca.fmax(0, tail - ca.DM(hi)) + ca.fmax(0, ca.DM(lo) - tail)) / ca.DM(scale)
                f += SOFT_TAIL_PENALTY * ca.sum1(ca.sqrt(v**2 + SOFT_TAIL_EPS**2) - SOFT_TAIL_EPS)
        elif ctrl == "cost":
            net = self.network.casadi_function("tail_cost_net")
            c = net(xs[M])
            f += ca.bilin(Q, xs[M], xs[M]) + c[0] + c[1]

        self.w, self.p, self.f, self.g = w, p, f, ca.vertcat(*g)
        self.lbw, self.ubw = lbw, ubw
        self.lbg, self.ubg = np.concatenate(lbg), np.concatenate(ubg)
        self.n_g = self.g.shape[0]
        self.nlp = {"x": w, "p": p, "f": f, "g": self.g}

    def _check_network(self) -> None:
        kind = NETWORK_KIND.get(self.spec.controller)
        if kind is None:
            return
        if self.network is None:
            raise NhError(f"controller {self.spec.controller!r} needs a {kind} network: pass --model FILE")
        n_out = {"state": self.nx * self.spec.tail, "cost": 2}[kind]
        if self.network.kind != kind:
            raise NhError(f"network: is a {self.network.kind!r} network, controller {self.spec.controller!r} needs {kind!r}")
        if self.network.n_in != self.nx or self.network.n_out != n_out:
            raise NhError(f"network: maps {self.network.n_in} -> {self.network.n_out}, the {self.spec.controller} controller with tail {self.spec.tail} needs {self.nx} -> {n_out}")

    # ---- solver construction ------------------------------------------------
    def nlpsol(self, *, expand: bool = True, extra: dict[str, Any] | None = None) -> ca.Function:
        ipopt = {"print_level": 0, "sb": "yes", **self.ipopt_options, **(extra or {})}
        opts = {"ipopt": ipopt, "print_time": False, "expand": expand, "error_on_fail": False}
        return ca.nlpsol(f"nhmpc_{self.spec.controller.replace('-', '_')}", "ipopt", self.nlp, opts)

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

    def shift(self, w_opt: np.ndarray) -> np.ndarray:
        """Shift the primal solution one stage forward; the last stage is repeated."""
        w = np.empty_like(w_opt)
        for k in range(self.M + 1):
            w[self.x_index[k]] = w_opt[self.x_index[min(k + 1, self.M)]]
        for k in range(self.M):
            w[self.u_index[k]] = w_opt[self.u_index[min(k + 1, self.M - 1)]]
        return w

    def states(self, w: np.ndarray) -> np.ndarray:
        """Predicted states x_0..x_M (M+1, nx), followed by the network tail if there is one."""
        xs = np.array([w[i] for i in self.x_index])
        if self.tail_function is not None:
            tail = np.asarray(self.tail_function(w)).reshape(self.spec.tail, self.nx)
            xs = np.vstack([xs, tail])
        return xs

    def inputs(self, w: np.ndarray) -> np.ndarray:
        return np.array([w[i] for i in self.u_index])
