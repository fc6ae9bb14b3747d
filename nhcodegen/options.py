"""The runtime options of a generated controller: one table, the single source of truth.

Every place that must agree on an option reads it from :data:`RUNTIME_OPTIONS`: the C
dispatch of ``nhmpc_set_option`` and its documentation in the generated header (both
rendered from this table), the build manifest (which carries the table, so tools that
only see a build directory, such as the fuzz harness's oracle, derive from it), the
defaults every controller starts with, and the Python twin (:class:`PythonMPC` with the
primal-dual warm start uses the same pushes and barrier as the C controller).

The order of the table is part of the fuzz corpus' byte format (an option is picked by
its index): append new options at the end.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

# What nhmpc_set_option does with an accepted value (a C helper in templates/nhmpc.c.j2).
APPLY_IPOPT_INT = "ipopt_int"        # IPOPT integer option of the same name
APPLY_IPOPT_NUM = "ipopt_num"        # IPOPT numeric option of the same name
APPLY_WARM_START = "warm_start"      # the controller's own: warm-start the duals or not
APPLY_WARM_MU = "warm_mu"            # the adapter: mu_init of solves that start from the last duals
APPLY_KKT_SOLVER = "kkt_solver"      # the adapter: MUMPS (1) or nhcodegen's KKT solver (0)
APPLY_CPU_TIME = "cpu_time"          # the adapter: per-solve limit in process CPU time
APPLY_WALL_TIME = "wall_time"        # the adapter: per-solve limit in wall-clock time
APPLY_LAZY_TAIL_ROWS = "lazy_tail_rows"  # the adapter: solve without the tail-bound rows first
APPLY_SQP_INT = "sqp_int"            # the SQP/RTI controller: an integer setting of its own (templates/nhmpc_sqp.c.j2)
APPLY_SQP_NUM = "sqp_num"            # the SQP/RTI controller: a real setting of its own
APPLY_WARM_EXTEND = "warm_extend"    # the controller's own: the last stage of the shifted warm start
APPLY_NET_HESSIAN = "net_hessian"    # the controller's own: the network's curvature in the Hessian or not
APPLY_COLD_STARTS = "cold_starts"    # the controller's own: the starting points of a solve with no plan
APPLY_RESEED_STARTS = "reseed_starts"  # the controller's own: the starting points of a re-seeded warm solve
APPLY_RESEED_RISE = "reseed_rise"    # the controller's own: the objective's rise that re-seeds a warm solve
APPLY_SOLVE_MAX_ITER = "solve_max_iter"  # the controller's own: the iterations of one solve over all its runs
_APPLY = (APPLY_IPOPT_INT, APPLY_IPOPT_NUM, APPLY_WARM_START, APPLY_WARM_MU, APPLY_KKT_SOLVER, APPLY_CPU_TIME,
          APPLY_WALL_TIME, APPLY_LAZY_TAIL_ROWS, APPLY_SQP_INT, APPLY_SQP_NUM, APPLY_WARM_EXTEND, APPLY_NET_HESSIAN,
          APPLY_COLD_STARTS, APPLY_RESEED_STARTS, APPLY_RESEED_RISE, APPLY_SOLVE_MAX_ITER)

# the solvers a controller can be generated with (nhcodegen build --solver); IPOPT is the default
SOLVER_IPOPT, SOLVER_RTI, SOLVER_SQP = "ipopt", "rti", "sqp"
SOLVERS = (SOLVER_IPOPT, SOLVER_RTI, SOLVER_SQP)
_IPOPT_ONLY = (SOLVER_IPOPT,)
_SQP_FAMILY = (SOLVER_RTI, SOLVER_SQP)

POSITIVE_MAX = 1e20  # the largest value a positive real option accepts
COLD_GUESSES = 4  # the starting points a cold solve can try (OCP.cold_guess)


@dataclasses.dataclass(frozen=True)
class RuntimeOption:
    """One option of ``nhmpc_set_option(s, name, value)``.

    Accepted values: finite, ``low <= value <= high`` (``low < value`` when ``low_open``),
    integral when ``integer``. ``default``: the value every controller starts with, or
    None for IPOPT's own default (or the OCP's IPOPT options, for ``tol`` and ``max_iter``).
    """

    name: str
    low: float
    high: float
    apply: str
    doc: str
    low_open: bool = False
    integer: bool = False
    default: float | None = None
    only_with_tail_rows: bool = False  # an option of controllers with tail-bound rows (nh) only
    solvers: tuple[str, ...] = _IPOPT_ONLY  # the solvers whose controllers have this option
    solver_defaults: tuple[tuple[str, float], ...] = ()  # (solver, default) where it differs from ``default``
    default_without_network: float | None = None  # a controller without a network's default, where it differs

    def __post_init__(self) -> None:
        if self.apply not in _APPLY:
            raise ValueError(f"option {self.name}: unknown apply {self.apply!r}")
        if not set(self.solvers) <= set(SOLVERS):
            raise ValueError(f"option {self.name}: unknown solver in {self.solvers}")
        if not self.low <= self.high:
            raise ValueError(f"option {self.name}: empty range")
        if self.default is not None and not self.accepts(self.default):
            raise ValueError(f"option {self.name}: default {self.default} outside its own range")
        if any(not self.accepts(v) or sv not in self.solvers for sv, v in self.solver_defaults):
            raise ValueError(f"option {self.name}: a solver's default outside its range or solvers")
        if self.default_without_network is not None and not self.accepts(self.default_without_network):
            raise ValueError(f"option {self.name}: its default without a network outside its range")

    @property
    def is_switch(self) -> bool:
        return self.integer and self.low == 0 and self.high == 1

    def accepts(self, value: float) -> bool:
        """Whether the C controller accepts ``value`` (the same rule as its generated check)."""
        value = float(value)
        if not math.isfinite(value) or value > self.high:
            return False
        if value < self.low or (self.low_open and value == self.low):
            return False
        return not self.integer or value == math.floor(value)

    def range_text(self) -> str:
        if self.is_switch:
            return "0 or 1"
        if self.integer:
            return f"integer in [{self.low:g}, {self.high:g}]"
        return f"{'(' if self.low_open else '['}{self.low:g}, {self.high:g}]"

    def c_check(self, var: str = "value") -> str:
        """A C expression that is true exactly when ``accepts`` is (``var`` is already finite)."""
        low = f"{var} {'>' if self.low_open else '>='} {_c_literal(self.low)}"
        check = f"{low} && {var} <= {_c_literal(self.high)}"
        return f"{check} && {var} == floor({var})" if self.integer else check

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _c_literal(v: float) -> str:
    text = repr(float(v))
    return text if any(c in text for c in ".en") else text + ".0"


def _positive(name: str, doc: str, apply: str = APPLY_IPOPT_NUM, default: float | None = None) -> RuntimeOption:
    return RuntimeOption(name, 0.0, POSITIVE_MAX, apply, doc, low_open=True, default=default)


def _fraction(name: str, doc: str) -> RuntimeOption:  # IPOPT accepts (0, 0.5] only
    return RuntimeOption(name, 0.0, 0.5, APPLY_IPOPT_NUM, doc, low_open=True)


# The dual warm start with small pushes and a small barrier for the solves that start from
# the last duals (cold solves keep IPOPT's mu_init): about half the IPOPT iterations of a
# primal warm start at the same closed loop (README, "Performance").
WARM_PUSH = 1e-9
WARM_MU_INIT = 1e-6

RUNTIME_OPTIONS: tuple[RuntimeOption, ...] = (
    RuntimeOption("max_iter", 0, 1e8, APPLY_IPOPT_INT, "IPOPT iterations of one run (a solve is one run, or several: "
                  "cold starts, a re-seed; solve_max_iter bounds their sum)", integer=True),
    _positive("max_cpu_time", "limit of one solve in process CPU time [s], checked at every IPOPT iteration", APPLY_CPU_TIME),
    _positive("tol", "IPOPT's convergence tolerance"),
    _positive("acceptable_tol", "IPOPT's acceptable tolerance"),
    _positive("constr_viol_tol", "IPOPT's tolerance on the constraint violation"),
    _positive("mu_init", "initial barrier parameter of the solves from scratch"),
    RuntimeOption("warm_start", 0, 1, APPLY_WARM_START, "1: warm-start from the last primal-dual solution (shifted one "
                  "stage); 0: primal only", integer=True, default=1, solvers=SOLVERS),
    RuntimeOption("print_level", 0, 12, APPLY_IPOPT_INT, "IPOPT's console output (0: silent)", integer=True),
    dataclasses.replace(_positive("max_wall_time", "limit of one solve in wall-clock time [s], checked at every IPOPT "
                                  "(SQP: QP) iteration", APPLY_WALL_TIME), solvers=SOLVERS),
    _positive("warm_start_bound_push", "IPOPT's warm-start push of the primal variables from their bounds", default=WARM_PUSH),
    _positive("warm_start_mult_bound_push", "IPOPT's warm-start push of the bound multipliers", default=WARM_PUSH),
    _positive("warm_start_slack_bound_push", "IPOPT's warm-start push of the slacks", default=WARM_PUSH),
    _fraction("warm_start_bound_frac", "IPOPT's warm-start push, relative to the bound interval"),
    _fraction("warm_start_slack_bound_frac", "IPOPT's warm-start push of the slacks, relative"),
    _positive("bound_push", "IPOPT's push of a cold start from the bounds"),
    _fraction("bound_frac", "IPOPT's push of a cold start, relative to the bound interval"),
    RuntimeOption("linear_solver_mumps", 0, 1, APPLY_KKT_SOLVER, "0: nhcodegen's sparse LDL^T of the KKT systems; "
                  "1: IPOPT's MUMPS (set before the first solve, or the next solve re-analyses)", integer=True),
    _positive("warm_start_mu_init", "initial barrier parameter of the solves that start from the last duals",
              APPLY_WARM_MU, default=WARM_MU_INIT),
    RuntimeOption("lazy_tail_rows", 0, 1, APPLY_LAZY_TAIL_ROWS, "1: solve without the tail-bound rows first and keep "
                  "that solution when its network tail satisfies the bounds (a KKT point of the bounded problem), else "
                  "solve with the rows from the same start; 0: the rows in every solve. The hard bounds hold either way",
                  integer=True, default=1, only_with_tail_rows=True),
    # the SQP / RTI controller's own (nhcodegen/sqp.py, templates/nhmpc_sqp.c.j2)
    RuntimeOption("sqp_max_iter", 1, 1000, APPLY_SQP_INT, "SQP iterations of a solve to convergence (the cold first "
                  "solve of an RTI controller, every solve of an SQP one)", integer=True, default=50, solvers=_SQP_FAMILY),
    RuntimeOption("sqp_tol", 0.0, 1.0, APPLY_SQP_NUM, "SQP converged when max |step| / max(1, |w|) is at most this",
                  low_open=True, default=1e-9, solvers=_SQP_FAMILY),
    RuntimeOption("qp_max_iter", 1, 1000, APPLY_SQP_INT, "interior-point iterations per QP (bounds the worst case of a "
                  "step)", integer=True, default=50, solvers=_SQP_FAMILY),
    RuntimeOption("qp_tol", 0.0, 1.0, APPLY_SQP_NUM, "the QP's tolerance on complementarity and residuals",
                  low_open=True, default=1e-12, solvers=_SQP_FAMILY),
    RuntimeOption("tail_row_margin", 0.0, POSITIVE_MAX, APPLY_SQP_NUM, "a tail-bound row whose value at the "
                  "linearisation point is farther than this times its bound range from both bounds is left out of the "
                  "step's QP; a step that breaks a row left out is solved again with every row (so the step is the QP's "
                  "with every row either way); 0.5 or more: every row in every QP", default=0.25, solvers=_SQP_FAMILY,
                  only_with_tail_rows=True),
    # measured (docs/performance.md, section 3): one step per solve lags where the solution moves far
    # (the torque pendulum's swing, the quadrotor's fast climb: +4.3 % and +1.75 % J); a further step
    # only where the QP's model of the l1 merit missed the merit at the new iterate, at most 5 steps.
    # SQP: the same phase first in every warm solve, then to convergence; with 8 and 1e-5 the torque
    # pendulum's SQP takes the IPOPT controller's local solutions (without it: +1.97 % J)
    RuntimeOption("rti_max_iter", 0, 1000, APPLY_SQP_INT, "full Gauss-Newton steps of a warm solve's real-time "
                  "iteration phase at most: a further one while the last one's model error is above rti_model_tol. "
                  "RTI: the whole warm solve (1: classic RTI; 0 counts as 1); SQP: then to convergence (0: no phase)",
                  integer=True, default=5, solvers=_SQP_FAMILY, solver_defaults=((SOLVER_SQP, 8.0),)),
    RuntimeOption("rti_model_tol", 0.0, POSITIVE_MAX, APPLY_SQP_NUM, "the phase ends when |phi(w + d) - q(d)| / "
                  "max(1, |f(w + d)|) is at most this, phi = f + nu |viol|_1 the merit at the new iterate (nu the QP's "
                  "largest multiplier), q the QP's objective plus f(w)", default=1e-4, solvers=_SQP_FAMILY,
                  solver_defaults=((SOLVER_SQP, 1e-5),)),
    # measured (docs/performance.md): a solve to convergence takes the exact Hessian (3-4 iterations
    # against 13-50 with Gauss-Newton on the swing-up; with Gauss-Newton the RTI controller's cold
    # first solve of the shipped pendulum network did not converge in 50); the real-time-iteration
    # steps stay Gauss-Newton whatever this says (one convex QP per step, bounded)
    RuntimeOption("exact_hessian", 0, 1, APPLY_SQP_INT, "the steps of a solve to convergence (an SQP solve after its "
                  "real-time-iteration phase, an RTI controller's cold first solve): 1: the Hessian of the Lagrangian "
                  "(with the network's curvature), a step whose QP the Riccati recursion finds non-convex taking "
                  "Gauss-Newton; 0: Gauss-Newton (the objective's Hessian, the network's curvature dropped; always "
                  "convex). Real-time-iteration steps are Gauss-Newton either way",
                  integer=True, default=1, solvers=_SQP_FAMILY),
    # measured (docs/performance.md, section 6): fewer iterations on the torque pendulum, more on the
    # pendulum and the quadrotor, so not the default
    RuntimeOption("warm_start_extend", 0, 1, APPLY_WARM_EXTEND, "the last stage of the shifted warm start: 0 repeats "
                  "it; 1 the model's step from the stage before under its input", integer=True, default=0),
    RuntimeOption("network_hessian", 0, 1, APPLY_NET_HESSIAN, "1: the exact Hessian of the network terms; 0: "
                  "Gauss-Newton (the network's curvature left out; no effect without a network)", integer=True, default=1),
    # measured (docs/robustness.md): the neural horizon's objective has local minima that a cold
    # start from x0 falls into (start 30 of seed 0: J 214 -> 106), but over 100 random pendulum
    # starts 4 starting points stabilise 2 more with nh and 1 fewer with nh-soft (C) and make the
    # first solve up to 4 solves long, so not the default; warm solves stay one solve
    RuntimeOption("cold_starts", 1, COLD_GUESSES, APPLY_COLD_STARTS, "starting points of a solve with no plan to "
                  "shift (the first after init or reset), the solution of lowest objective kept: 1, x0 at every "
                  "stage and zero inputs; 2-4 add the model rolled out from x0 under the constant input u_lb, u_ub "
                  "and their midpoint (each state clipped into its box). Each "
                  "runs to its own max_iter and max_cpu_time, as a new handle's first solve; max_wall_time holds for the "
                  "whole solve", integer=True, default=1),
    # measured (docs/robustness.md, "Re-seeding"): a warm start keeps the closed loop in the basin of the
    # plan it shifts, and where that is a worse local minimum (the pendulum left hanging, the cart held off
    # centre near rest) the objective stops falling while a solve from scratch finds a lower one. Two
    # starting points stabilise as many pendulum starts as four at half the longest solve. Off without a
    # network: the baseline's objective (a horizon without a cost-to-go) rises in its nominal swing-up
    # too, and re-seeding it stabilised no more pendulum starts
    RuntimeOption("reseed_starts", 0, COLD_GUESSES, APPLY_RESEED_STARTS, "starting points of a re-seed: a warm "
                  "solve after a successful one that fails (not for time), or whose objective exceeds that one's by "
                  "more than reseed_rise (a new x0 or new parameters included), is followed by solves from the first "
                  "reseed_starts starting points of cold_starts, each as a new handle's first (so the next solve "
                  "re-analyses the NLP unless the last run's plan is kept), and the accepted solution of lowest "
                  "objective is kept, a fresh one only where lower than the warm one by more than reseed_rise; 0: never "
                  "re-seed (the default without a network). Each runs to its own max_iter and max_cpu_time; "
                  "max_wall_time holds for the whole solve", integer=True, default=2, default_without_network=0),
    # measured (docs/robustness.md, "The optimism penalty at the soft penalty's weight 50"): at 1e-2 the
    # pendulum's nominal swing-up re-seeded at steps 1-49 (its objective, 0.2, rising 0.011 a step) to
    # no lower plan, 956 IPOPT iterations against 682; 0.03 re-seeds it at no step and stabilises the
    # same random starts on ten seeds of 100; 0.1 stabilises 1-2 fewer on each of five
    RuntimeOption("reseed_rise", 0.0, POSITIVE_MAX, APPLY_RESEED_RISE, "the rise of the objective over the previous "
                  "solve's, if that succeeded (in the objective's units), above which a warm solve re-seeds; a fresh "
                  "plan replaces the warm one only where lower by more than this", default=0.03),
    # measured (docs/robustness.md, "The cost of a failed solve"): a re-seeded solve is up to 1 +
    # reseed_starts runs of max_iter; a solve of three runs, 256 iterations, took 54 ms on this
    # machine with nothing else running (the pendulum nh-soft), past the 50 ms a failed solve may
    # cost, and one of 200 took 33-52 ms. 150 stabilises the same pendulum starts as 200 on ten
    # seeds of 100, with the same median J ("The bound of 150")
    RuntimeOption("solve_max_iter", 1, 1e8, APPLY_SOLVE_MAX_ITER, "IPOPT iterations of one solve, summed over "
                  "its runs (the starting points of a solve with no plan, a warm run and its re-seed): a run starts "
                  "only while some are left and stops at max_iter or at those left, whichever is fewer",
                  integer=True, default=150),
)

BY_NAME: dict[str, RuntimeOption] = {o.name: o for o in RUNTIME_OPTIONS}


def for_controller(tail_rows: bool, solver: str = SOLVER_IPOPT) -> tuple[RuntimeOption, ...]:
    """The options of one controller, in table order: those of tail-bound rows only where it has them,
    those of its solver only."""
    return tuple(o for o in RUNTIME_OPTIONS if (tail_rows or not o.only_with_tail_rows) and solver in o.solvers)


def defaults(tail_rows: bool = False, solver: str = SOLVER_IPOPT, network: bool = True) -> dict[str, float]:
    """The options a controller starts with (in table order); ``network``: whether it has a network."""
    out = {}
    for o in for_controller(tail_rows, solver):
        value = dict(o.solver_defaults).get(solver, o.default)
        if not network and o.default_without_network is not None:
            value = o.default_without_network
        if value is not None:
            out[o.name] = value
    return out


def ipopt_warm_start_options() -> dict[str, Any]:
    """IPOPT options of a solve that starts from the last duals, as the C controller makes it:
    the table's IPOPT defaults (the pushes) and its warm barrier as mu_init."""
    out: dict[str, Any] = {"warm_start_init_point": "yes"}
    for o in RUNTIME_OPTIONS:
        if o.default is None:
            continue
        if o.apply == APPLY_IPOPT_NUM:
            out[o.name] = o.default
        elif o.apply == APPLY_WARM_MU:
            out["mu_init"] = o.default
    return out


def check(name: str, value: float) -> None:
    """Raise ValueError unless ``name`` is an option and accepts ``value``."""
    option = BY_NAME.get(name)
    if option is None:
        raise ValueError(f"runtime option {name!r}: unknown; options: {', '.join(BY_NAME)}")
    if not option.accepts(value):
        raise ValueError(f"runtime option {name} = {value!r}: outside its range {option.range_text()}")
