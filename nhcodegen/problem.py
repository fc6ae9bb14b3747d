"""Problem definition: typed, validated data for an optimal control problem.

A :class:`Problem` is plain data (names, dynamics, costs, bounds, sampling time,
horizons). It is validated once, on construction, so every later stage of the
pipeline can trust it. The built-in pendulum and any user model file produce the
same type; nothing downstream special-cases either.

A user model file is a Python file defining ``problem() -> Problem``::

    import casadi as ca
    from nhcodegen.problem import Problem

    def problem():
        def f(x, u):
            return ca.vertcat(x[1], u[0] - ca.sin(x[0]))
        return Problem(name="my_model", state_names=("q", "dq"), input_names=("tau",),
                       dynamics=f, ts=0.05, Q=[1, 0.1], R=[0.01], ...)
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import json
import keyword
import re
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

import casadi as ca
import numpy as np

from .errors import ProblemError

PROBLEM_FORMAT = "nhcodegen-problem"
PROBLEM_FORMAT_VERSION = 1
_C_IDENTIFIER = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _as_vector(value: Any, length: int, field: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ProblemError(f"problem.{field}: must be a list of {length} numbers, got {value!r}") from None
    if arr.size != length:
        raise ProblemError(f"problem.{field}: expected {length} values, got {arr.size}")
    if np.isnan(arr).any():
        raise ProblemError(f"problem.{field}: contains NaN")
    return arr


def _as_weight(value: Any, n: int, field: str) -> np.ndarray:
    """Accept a diagonal (n values) or a full n x n matrix; return the matrix."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ProblemError(f"problem.{field}: must be numbers, got {value!r}") from None
    if arr.ndim <= 1 and arr.size == n:
        arr = np.diag(arr.reshape(-1))
    if arr.shape != (n, n):
        raise ProblemError(f"problem.{field}: expected {n} diagonal values or a {n}x{n} matrix, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ProblemError(f"problem.{field}: contains NaN or Inf")
    if not np.allclose(arr, arr.T):
        raise ProblemError(f"problem.{field}: must be symmetric")
    if np.linalg.eigvalsh(arr).min() < -1e-12:
        raise ProblemError(f"problem.{field}: must be positive semidefinite (a weight is negative)")
    return arr


@dataclasses.dataclass(frozen=True)
class Problem:
    """An optimal control problem with box bounds and quadratic costs.

    dynamics: continuous-time ``xdot = f(x, u)``, either a ``casadi.Function`` with two
    inputs (x, u) and one output, or a Python callable taking CasADi symbols.
    Q, R, P: stage state, stage input and terminal weights (diagonal values or matrices).
    x_lb/x_ub, u_lb/u_ub: boxes on every predicted state (including x_N) and input.
    x_ref, u_ref: the regulated point (default zero): every cost weighs the deviations
    (x - x_ref)'Q(x - x_ref) + (u - u_ref)'R(u - u_ref), while the boxes bound the real
    states and inputs. u_ref is also the input applied when a solve fails with no plan left.
    horizon: baseline horizon N; short_horizon: M; ts: sampling time; substeps: RK4
    substeps per interval. sample_center/sample_halfwidth: the box that data
    generation draws fresh initial states from (centre default: x_ref, clipped to the state box).
    state_units/input_units: optional unit strings, for tables and plots.
    parameters: names of run-time parameters p (a setpoint, a mass, ...), each with a finite
    box [p_lb, p_ub] and a nominal value p_nominal (the value until one is set). With
    parameters, the dynamics take (x, u, p), and x_ref / u_ref may be callables (or
    one-input casadi.Functions) of p: a setpoint is a parameter used in the reference.
    The boxes, weights and sampling box do not depend on p. Without parameters nothing
    changes: same description, same digest, same generated code.
    """

    name: str
    state_names: Sequence[str]
    input_names: Sequence[str]
    dynamics: Any
    ts: float
    Q: Any
    R: Any
    x_lb: Any
    x_ub: Any
    u_lb: Any
    u_ub: Any
    x_init: Any
    P: Any = None
    substeps: int = 4
    integrator: str = "rk4"
    horizon: int = 30
    short_horizon: int = 8
    steps: int = 250
    sample_center: Any = None
    sample_halfwidth: Any = None
    x_ref: Any = None
    u_ref: Any = None
    state_units: Sequence[str] | None = None
    input_units: Sequence[str] | None = None
    parameters: Sequence[str] = ()
    p_lb: Any = None
    p_ub: Any = None
    p_nominal: Any = None
    parameter_units: Sequence[str] | None = None

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731  (frozen dataclass)
        if not isinstance(self.name, str) or not _C_IDENTIFIER.match(self.name):
            raise ProblemError(f"problem.name: must be a C identifier (letters, digits, _), got {self.name!r}")
        for field in ("state_names", "input_names"):
            names = getattr(self, field)
            if isinstance(names, str) or not isinstance(names, Sequence) or len(names) == 0:
                raise ProblemError(f"problem.{field}: must be a non-empty list of names")
            for n in names:
                if not isinstance(n, str) or not _C_IDENTIFIER.match(n) or keyword.iskeyword(n):
                    raise ProblemError(f"problem.{field}: {n!r} is not a valid identifier (letters, digits, _)")
            if len(set(names)) != len(names):
                raise ProblemError(f"problem.{field}: names must be unique")
            set_(field, tuple(names))
        self._check_parameters_fields()
        nx, nu = len(self.state_names), len(self.input_names)
        if isinstance(self.ts, bool) or not isinstance(self.ts, (int, float)) or not np.isfinite(self.ts) or self.ts <= 0:
            raise ProblemError(f"problem.ts: must be a positive number of seconds, got {self.ts!r}")
        for field in ("substeps", "horizon", "short_horizon", "steps"):
            v = getattr(self, field)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ProblemError(f"problem.{field}: must be a positive integer, got {v!r}")
        if self.integrator != "rk4":
            raise ProblemError(f"problem.integrator: only 'rk4' is supported, got {self.integrator!r}")
        set_("Q", _as_weight(self.Q, nx, "Q"))
        set_("R", _as_weight(self.R, nu, "R"))
        set_("P", _as_weight(self.Q if self.P is None else self.P, nx, "P"))
        for lb, ub, n in (("x_lb", "x_ub", nx), ("u_lb", "u_ub", nu)):
            lo, hi = _as_vector(getattr(self, lb), n, lb), _as_vector(getattr(self, ub), n, ub)
            bad = np.nonzero(lo > hi)[0]
            if bad.size:
                i = int(bad[0])
                raise ProblemError(f"problem.{lb}: lower bound {lo[i]} > upper bound {hi[i]} at index {i}")
            set_(lb, lo)
            set_(ub, hi)
        if not np.isfinite(self.u_lb).all() or not np.isfinite(self.u_ub).all():
            raise ProblemError("problem.u_lb/u_ub: input bounds must be finite (the safe input policy needs them)")
        for field, names in (("state_units", self.state_names), ("input_units", self.input_names)):
            units = getattr(self, field)
            if units is not None:
                if isinstance(units, str) or len(units) != len(names) or not all(isinstance(x, str) for x in units):
                    raise ProblemError(f"problem.{field}: must be {len(names)} strings (one per name), got {units!r}")
                set_(field, tuple(units))
        # a reference outside the boxes is allowed (a state with zero weight may be fixed
        # elsewhere); the controller then regulates to the nearest reachable point
        if self.n_p:  # references as functions of p; x_ref / u_ref hold their nominal values
            set_("reference", self._reference_function())
            x_nom, u_nom = self.reference_at(self.p_nominal)
            set_("x_ref", x_nom)
            set_("u_ref", u_nom)
        for field, n in (("x_ref", nx), ("u_ref", nu)):
            if callable(getattr(self, field)) and not self.n_p:
                raise ProblemError(f"problem.{field}: a function of the parameters, but the problem has none; "
                                   "name them in problem.parameters (with p_lb, p_ub) or give numbers")
            ref = _as_vector(np.zeros(n) if getattr(self, field) is None else getattr(self, field), n, field)
            if not np.isfinite(ref).all():
                raise ProblemError(f"problem.{field}: must be finite")
            set_(field, ref)
        x0 = _as_vector(self.x_init, nx, "x_init")
        if not np.isfinite(x0).all():
            raise ProblemError("problem.x_init: must be finite")
        outside = np.nonzero((x0 < self.x_lb) | (x0 > self.x_ub))[0]
        if outside.size:
            i = int(outside[0])
            raise ProblemError(f"problem.x_init: {self.state_names[i]} = {x0[i]:g} lies outside the state box "
                               f"[{self.x_lb[i]:g}, {self.x_ub[i]:g}]; move x_init or widen x_lb/x_ub")
        set_("x_init", x0)
        center = np.clip(self.x_ref, self.x_lb, self.x_ub) if self.sample_center is None else self.sample_center
        half = self.sample_halfwidth
        if half is None:
            half = np.where(np.isfinite(self.x_ub - self.x_lb), 0.25 * (self.x_ub - self.x_lb) / 2, 1.0)
        set_("sample_center", _as_vector(center, nx, "sample_center"))
        set_("sample_halfwidth", _as_vector(half, nx, "sample_halfwidth"))
        if (self.sample_halfwidth < 0).any():
            raise ProblemError("problem.sample_halfwidth: must be non-negative")
        set_("dynamics", self._check_dynamics(self.dynamics, nx, nu))

    def _check_parameters_fields(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731  (frozen dataclass)
        names = self.parameters
        if isinstance(names, str) or not isinstance(names, Sequence):
            raise ProblemError("problem.parameters: must be a list of names (empty: no parameters)")
        for n in names:
            if not isinstance(n, str) or not _C_IDENTIFIER.match(n) or keyword.iskeyword(n):
                raise ProblemError(f"problem.parameters: {n!r} is not a valid identifier (letters, digits, _)")
        if len(set(names)) != len(names):
            raise ProblemError("problem.parameters: names must be unique")
        set_("parameters", tuple(names))
        n = len(names)
        if n == 0:
            for field in ("p_lb", "p_ub", "p_nominal", "parameter_units"):
                if getattr(self, field) not in (None, (), []):
                    raise ProblemError(f"problem.{field}: given without problem.parameters; name the parameters")
            return
        for field in ("p_lb", "p_ub"):
            if getattr(self, field) is None:
                raise ProblemError(f"problem.{field}: the parameters need a box (p_lb, p_ub)")
        lo, hi = _as_vector(self.p_lb, n, "p_lb"), _as_vector(self.p_ub, n, "p_ub")
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise ProblemError("problem.p_lb/p_ub: the parameter box must be finite (data generation samples it)")
        bad = np.nonzero(lo > hi)[0]
        if bad.size:
            i = int(bad[0])
            raise ProblemError(f"problem.p_lb: lower bound {lo[i]} > upper bound {hi[i]} for parameter {names[i]}")
        nominal = _as_vector((lo + hi) / 2 if self.p_nominal is None else self.p_nominal, n, "p_nominal")
        outside = np.nonzero((nominal < lo) | (nominal > hi))[0]
        if outside.size:
            i = int(outside[0])
            raise ProblemError(f"problem.p_nominal: {names[i]} = {nominal[i]:g} lies outside its box [{lo[i]:g}, {hi[i]:g}]")
        set_("p_lb", lo)
        set_("p_ub", hi)
        set_("p_nominal", nominal)
        units = self.parameter_units
        if units is not None:
            if isinstance(units, str) or len(units) != n or not all(isinstance(x, str) for x in units):
                raise ProblemError(f"problem.parameter_units: must be {n} strings (one per parameter), got {units!r}")
            set_("parameter_units", tuple(units))

    def _reference_function(self) -> ca.Function:
        """reference(p) -> (x_ref, u_ref): each given as numbers or as a function of p."""
        p = ca.SX.sym("p", self.n_p)
        outs = []
        for field, n in (("x_ref", self.nx), ("u_ref", self.nu)):
            ref = getattr(self, field)
            if ref is None:
                ref = np.zeros(n)
            if isinstance(ref, ca.Function) or callable(ref):
                try:
                    value = ca.vertcat(ref(p))
                except Exception as exc:
                    raise ProblemError(f"problem.{field}: calling it with the parameters p ({self.n_p}) failed: "
                                       f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}") from None
                if not isinstance(value, (ca.SX, ca.MX, ca.DM)) or value.shape != (n, 1):
                    raise ProblemError(f"problem.{field}: must give {n} values, got shape {getattr(value, 'shape', None)}")
                value = ca.SX(value)
            else:
                value = ca.SX(ca.DM(_as_vector(ref, n, field)))
            outs.append(value)
        fn = ca.Function("reference", [p], outs, ["p"], ["x_ref", "u_ref"])
        rng = np.random.default_rng(0)
        for pv in [self.p_nominal, self.p_lb, self.p_ub, *rng.uniform(self.p_lb, self.p_ub, size=(16, self.n_p))]:
            for field, value in zip(("x_ref", "u_ref"), fn(pv)):
                if not np.isfinite(np.asarray(value)).all():
                    raise ProblemError(f"problem.{field}: is not finite at p = {list(np.round(pv, 6))} (a point of the parameter box)")
        return fn

    def _check_dynamics(self, dyn: Any, nx: int, nu: int) -> ca.Function:
        x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        p = ca.SX.sym("p", self.n_p)
        args, spelled = ((x, u, p), "(x, u, p)") if self.n_p else ((x, u), "(x, u)")
        numeric_hint = "use CasADi functions (casadi.sin, casadi.exp, ...), not math or numpy ones, on the symbols"
        if isinstance(dyn, ca.Function):
            if dyn.n_in() != len(args) or dyn.n_out() != 1:
                raise ProblemError(f"problem.dynamics: a casadi.Function must take {spelled} and return xdot")
            try:
                xdot = dyn(*args)
            except Exception as exc:  # CasADi raises RuntimeError with a long message
                raise ProblemError(f"problem.dynamics: cannot be called with x ({nx}) and u ({nu}): {str(exc).splitlines()[0]}") from None
        elif callable(dyn):
            try:
                xdot = ca.vertcat(dyn(*args))
            except TypeError as exc:
                if re.search(r"float|real number|SX", str(exc)):
                    raise ProblemError(f"problem.dynamics: works on numbers only (TypeError: {str(exc).splitlines()[0]}); {numeric_hint}") from None
                raise ProblemError(f"problem.dynamics: calling it with CasADi symbols failed: TypeError: {str(exc).splitlines()[0]}") from None
            except Exception as exc:
                raise ProblemError(f"problem.dynamics: calling it with CasADi symbols failed: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}") from None
        else:
            raise ProblemError(f"problem.dynamics: must be callable (x, u) -> xdot, got {type(dyn).__name__}")
        if not isinstance(xdot, (ca.SX, ca.MX, ca.DM)) or xdot.shape != (nx, 1):
            shape = getattr(xdot, "shape", None)
            raise ProblemError(f"problem.dynamics: must return {nx} derivatives, got shape {shape}")
        xdot = ca.SX(xdot)
        f = ca.Function("dynamics", list(args), [xdot], ["x", "u", "p"][:len(args)], ["xdot"])
        # math.sin(symbol) does not raise: CasADi turns the symbol into the number NaN, which
        # then sits in the expression as a constant
        if any(f.instruction_id(k) == ca.OP_CONST and not np.isfinite(f.instruction_constant(k)) for k in range(f.n_instructions())):
            raise ProblemError(f"problem.dynamics: contains a NaN or Inf constant (a numeric-only function such as math.sin "
                               f"was applied to a CasADi symbol); {numeric_hint}")
        self._probe_dynamics(f, ca.Function("dynamics_jac", list(args), [ca.jacobian(xdot, ca.vertcat(x, u))]))
        return f

    def _probe_dynamics(self, f: ca.Function, jac: ca.Function) -> None:
        """Finite values and derivatives on points across the sampling box and the state box
        (infinite state bounds fall back to the sampling box), with inputs across the input box."""
        nx, nu = self.nx, self.nu
        s_lo, s_hi = self.sample_center - self.sample_halfwidth, self.sample_center + self.sample_halfwidth
        b_lo = np.where(np.isfinite(self.x_lb), self.x_lb, s_lo)
        b_hi = np.where(np.isfinite(self.x_ub), self.x_ub, s_hi)
        rng = np.random.default_rng(0)  # fixed: the same definition always passes or fails the same way
        n = 64
        # the reference may lie outside the boxes (a fixed state): probe its nearest point inside
        xs = [np.clip(self.x_ref, self.x_lb, self.x_ub), self.x_init, self.sample_center]
        xs += list(rng.uniform(s_lo, s_hi, size=(n, nx))) + list(rng.uniform(b_lo, b_hi, size=(n, nx)))
        u_ref = np.clip(self.u_ref, self.u_lb, self.u_ub)
        us = [u_ref, u_ref, u_ref] + list(rng.uniform(self.u_lb, self.u_ub, size=(2 * n, nu)))
        X, U = np.array(xs).T, np.array(us).T
        # parameters across their box (the nominal value with the reference points)
        PP = (np.column_stack([np.tile(self.p_nominal[:, None], 3), rng.uniform(self.p_lb, self.p_ub, size=(2 * n, self.n_p)).T])
              if self.n_p else None)
        args = (X, U) if PP is None else (X, U, PP)
        values = np.asarray(f.map(X.shape[1])(*args))
        derivs = np.asarray(jac.map(X.shape[1])(*args)).reshape(nx, -1, X.shape[1])
        for what, arr in (("is not finite", values), ("has a non-finite derivative", derivs)):
            bad = np.nonzero(~np.isfinite(arr.reshape(-1, X.shape[1])).all(axis=0))[0]
            if bad.size:
                j = int(bad[0])
                where = "the reference/initial state" if j < 3 else ("the sampling box" if j < 3 + n else "the state box")
                fmt = lambda v: "[" + ", ".join(f"{a:.4g}" for a in v) + "]"  # noqa: E731
                at_p = "" if PP is None else f", p = {fmt(PP[:, j])}"
                raise ProblemError(f"problem.dynamics: {what} at x = {fmt(X[:, j])}, u = {fmt(U[:, j])}{at_p} (a point of {where}); "
                                   "the model must be finite on the state and input boxes")

    # ---- derived quantities -------------------------------------------------
    @property
    def nx(self) -> int:
        return len(self.state_names)

    @property
    def nu(self) -> int:
        return len(self.input_names)

    @property
    def n_p(self) -> int:
        return len(self.parameters)

    def step_function(self) -> ca.Function:
        """Discrete dynamics x_{k+1} = F(x_k, u_k) (F(x_k, u_k, p) with parameters):
        classical RK4 with ``substeps``."""
        x, u = ca.SX.sym("x", self.nx), ca.SX.sym("u", self.nu)
        extra = [ca.SX.sym("p", self.n_p)] if self.n_p else []
        h = self.ts / self.substeps
        f = lambda xk: self.dynamics(xk, u, *extra)  # noqa: E731
        xk = x
        for _ in range(self.substeps):
            k1 = f(xk)
            k2 = f(xk + h / 2 * k1)
            k3 = f(xk + h / 2 * k2)
            k4 = f(xk + h * k3)
            xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        # common subexpressions once: a model that writes sin(theta) four times in its equations
        # (the pendulum) evaluates it once per RK4 stage, with the same values
        return ca.Function("step", [x, u, *extra], [xk], ["x", "u", "p"][:2 + len(extra)], ["x_next"], {"cse": True})

    def plant(self):
        """The numeric discrete step ``plant(x, u, p=None) -> x_next`` (p: the parameters, nominal if None)."""
        step = self.step_function()
        if not self.n_p:
            return lambda x, u, p=None: np.asarray(step(x, u)).reshape(-1)
        return lambda x, u, p=None: np.asarray(step(x, u, self.p_nominal if p is None else p)).reshape(-1)

    def check_parameters(self, p: Any, where: str = "parameters") -> np.ndarray:
        """p as n_p finite values inside the parameter box, else one line naming the first bad one."""
        if not self.n_p:
            raise ProblemError(f"{where}: problem {self.name!r} has no parameters")
        try:
            arr = np.asarray(p, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise ProblemError(f"{where}: must be {self.n_p} numbers ({', '.join(self.parameters)}), got {p!r}") from None
        if arr.size != self.n_p:
            raise ProblemError(f"{where}: expected {self.n_p} values ({', '.join(self.parameters)}), got {arr.size}")
        for i, name in enumerate(self.parameters):
            if not np.isfinite(arr[i]):
                raise ProblemError(f"{where}: {name} = {arr[i]} is not a finite number")
            if arr[i] < self.p_lb[i] or arr[i] > self.p_ub[i]:
                raise ProblemError(f"{where}: {name} = {arr[i]:g} lies outside its box [{self.p_lb[i]:g}, {self.p_ub[i]:g}]; "
                                   "choose a value inside it (or widen p_lb/p_ub and retrain)")
        return arr

    def reference_at(self, p: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """(x_ref, u_ref) at the parameters p (nominal if None; the constant ones without parameters)."""
        if not self.n_p:
            return self.x_ref, self.u_ref
        x_ref, u_ref = self.reference(self.p_nominal if p is None else p)
        return np.asarray(x_ref, dtype=float).reshape(-1), np.asarray(u_ref, dtype=float).reshape(-1)

    def stage_cost(self, x: np.ndarray, u: np.ndarray, p: Any = None) -> float:
        x_ref, u_ref = self.reference_at(p)
        dx, du = np.asarray(x) - x_ref, np.asarray(u) - u_ref
        return float(dx @ self.Q @ dx + du @ self.R @ du)

    def describe(self) -> dict:
        """The whole definition as JSON-ready data, the dynamics as CasADi's serialisation:
        :meth:`from_description` rebuilds the same problem (same digest) in any process."""
        return {
            "format": PROBLEM_FORMAT, "format_version": PROBLEM_FORMAT_VERSION,
            "name": self.name,
            "state_names": list(self.state_names),
            "input_names": list(self.input_names),
            "ts": self.ts,
            "substeps": self.substeps,
            "integrator": self.integrator,
            "Q": self.Q.tolist(), "R": self.R.tolist(), "P": self.P.tolist(),
            "x_lb": self.x_lb.tolist(), "x_ub": self.x_ub.tolist(),
            "u_lb": self.u_lb.tolist(), "u_ub": self.u_ub.tolist(),
            "x_init": self.x_init.tolist(),
            "horizon": self.horizon, "short_horizon": self.short_horizon, "steps": self.steps,
            "sample_center": self.sample_center.tolist(),
            "sample_halfwidth": self.sample_halfwidth.tolist(),
            "x_ref": self.x_ref.tolist(), "u_ref": self.u_ref.tolist(),
            "state_units": None if self.state_units is None else list(self.state_units),
            "input_units": None if self.input_units is None else list(self.input_units),
            "dynamics": self.dynamics.serialize(),
            # only with parameters: a problem without them keeps its description and digest
            **({"parameters": list(self.parameters), "p_lb": self.p_lb.tolist(), "p_ub": self.p_ub.tolist(),
                "p_nominal": self.p_nominal.tolist(),
                "parameter_units": None if self.parameter_units is None else list(self.parameter_units),
                "reference": self.reference.serialize()} if self.n_p else {}),
        }

    def settings(self) -> dict:
        """:meth:`describe` without the dynamics' code (for human-readable summaries)."""
        return {k: v for k, v in self.describe().items() if k not in ("dynamics", "reference")}

    @classmethod
    def from_description(cls, description: dict, *, source: str = "the artefact") -> "Problem":
        """Rebuild a problem from :meth:`describe` (as stored in data sets, networks and builds)."""
        if not isinstance(description, dict) or description.get("format") != PROBLEM_FORMAT:
            raise ProblemError(f"{source}: holds no nhcodegen problem description; remake it with this version")
        version = description.get("format_version")
        if version != PROBLEM_FORMAT_VERSION:
            raise ProblemError(f"{source}: problem description version {version}, this nhcodegen reads "
                               f"{PROBLEM_FORMAT_VERSION}; remake it with this version")
        fields = {k: v for k, v in description.items() if k not in ("format", "format_version", "dynamics", "reference")}
        try:
            dynamics = ca.Function.deserialize(description["dynamics"])
            if "reference" in description:  # references as functions of the parameters
                ref = ca.Function.deserialize(description["reference"])
                fields["x_ref"] = lambda p, ref=ref: ref(p)[0]
                fields["u_ref"] = lambda p, ref=ref: ref(p)[1]
        except Exception as exc:
            raise ProblemError(f"{source}: the stored dynamics cannot be read by CasADi {ca.__version__} "
                               f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__}); remake it") from None
        return cls(dynamics=dynamics, **fields)

    def __reduce__(self):
        # spawned workers receive the problem itself (the dynamics travel as CasADi's serialisation)
        return (_from_description, (self.describe(),))

    def digest(self) -> str:
        """Content hash of the whole definition, dynamics included."""
        blob = json.dumps(self.describe(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()


def _from_description(description: dict) -> Problem:
    return Problem.from_description(description)


def unit_suffix(units: Sequence[str] | None) -> str:
    """' [unit]' when every entry has the same known unit, else ''."""
    if not units or len(set(units)) != 1 or not units[0]:
        return ""
    return f" [{units[0]}]"


def as_problem(problem: "Problem | str | None") -> Problem:
    """A Problem as given, or loaded from a spec string (built-in name or model file)."""
    return problem if isinstance(problem, Problem) else load_problem(problem)


def problem_label(problem: "Problem | str | None") -> str:
    """How an artefact records where its problem came from: the built-in name, the model
    file's absolute path (never relative to the working directory), or the Problem's name."""
    if isinstance(problem, Problem):
        return getattr(problem, "_source", problem.name)
    if problem is None or problem in BUILTIN:
        return problem or "pendulum"
    return str(Path(problem).resolve())


def check_same_problem(expected: Problem, given: Problem, artefact: str, given_from: str = "--problem") -> None:
    """Refuse an artefact made for another problem, naming both digests."""
    if expected.digest() != given.digest():
        raise ProblemError(f"{artefact} was made for problem {expected.name!r} (digest {expected.digest()[:12]}), "
                           f"{given_from} is {given.name!r} (digest {given.digest()[:12]}); use the matching problem or remake it")


def check_network_parameters(metadata: dict, problem: Problem) -> None:
    """Refuse a network trained without parameters for a parametric problem, or the reverse."""
    trained_with = list(metadata.get("parameters") or [])
    wanted = list(problem.parameters)
    if trained_with == wanted:
        return
    if not trained_with:
        raise ProblemError(f"network: was trained without parameters, problem {problem.name!r} has {', '.join(wanted)}; "
                      "train one on a data set of this problem (nhcodegen datagen, then nhcodegen train)")
    if not wanted:
        raise ProblemError(f"network: was trained with parameters {', '.join(trained_with)}, problem {problem.name!r} has none; "
                      "use a network trained for this problem")
    raise ProblemError(f"network: was trained with parameters {', '.join(trained_with)}, problem {problem.name!r} has "
                  f"{', '.join(wanted)}; use a network trained for this problem")


def check_network_problem(metadata: dict, problem: Problem, artefact: str) -> None:
    """Refuse a network trained for another problem (networks that carry a description only:
    older files recorded a digest of an earlier description format)."""
    check_network_parameters(metadata, problem)  # the likelier mistake, named as such
    if "problem_description" in metadata and metadata.get("problem_digest") != problem.digest():
        raise ProblemError(f"{artefact} was trained for problem {metadata.get('problem')!r} (digest {str(metadata.get('problem_digest'))[:12]}), "
                           f"not for {problem.name!r} (digest {problem.digest()[:12]}); pass its own problem or train one")


BUILTIN = ("pendulum",)


def load_problem(spec: str | None = None) -> Problem:
    """A built-in name (``pendulum``) or a path to a Python file defining ``problem()``."""
    if spec is None or spec == "pendulum":
        from .problems.pendulum import problem

        return problem()
    path = Path(spec)
    if not path.is_file():
        raise ProblemError(f"--problem {spec}: no such file and not a built-in ({', '.join(BUILTIN)})")
    module_name = f"nhcodegen_user_problem_{hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:10]}"
    try:
        module_spec = importlib.util.spec_from_file_location(module_name, path)
        module = importlib.util.module_from_spec(module_spec)
        sys.modules[module_name] = module
        module_spec.loader.exec_module(module)
    except ProblemError:
        raise
    except SystemExit as exc:  # exit(0) at import would end nhcodegen silently with success
        raise ProblemError(f"--problem {spec}: importing the model file called sys.exit({exc.code!r}); "
                           "a model file must only define problem()") from None
    except Exception as exc:
        raise ProblemError(f"--problem {spec}: importing the model file raised {type(exc).__name__}: {exc}") from None
    factory: Callable[[], Problem] | None = getattr(module, "problem", None)
    if not callable(factory):
        raise ProblemError(f"--problem {spec}: the file must define a function problem() returning nhcodegen.Problem")
    try:
        result = factory()
    except ProblemError:
        raise
    except SystemExit as exc:
        raise ProblemError(f"--problem {spec}: problem() called sys.exit({exc.code!r}); it must return nhcodegen.Problem") from None
    except Exception as exc:
        raise ProblemError(f"--problem {spec}: problem() raised {type(exc).__name__}: {exc}") from None
    if not isinstance(result, Problem):
        raise ProblemError(f"--problem {spec}: problem() returned {type(result).__name__}, expected nhcodegen.Problem")
    object.__setattr__(result, "_source", str(path.resolve()))  # provenance only: not part of the digest
    return result
