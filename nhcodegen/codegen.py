"""C code generation: CasADi writes the functions, Jinja the solve loop around them.

Stages, each callable alone: :func:`controller_inputs` (validate and resolve),
:func:`input_hash`, :func:`export_functions` (CasADi C of every function the solve
needs), :func:`render` (templates with numbers from emitters), :func:`write_manifest`.
:mod:`nhcodegen.build` runs them in order and then CMake.

The NLP functions are taken from the very ``casadi.nlpsol`` object the pure-Python
backend solves with (``get_function``), so both backends evaluate the same functions;
with a network, from ``OCP.split_functions`` (the same NLP, the network's value and
derivatives as inputs computed by the runtime's MLP kernel; equal to rounding).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import shutil
from importlib import resources
from pathlib import Path
from typing import Any

import casadi as ca
import jinja2
import numpy as np

from . import __version__, options
from .network import MLP
from .ocp import IPOPT_INFINITY, OCP, X0_BOUND_TOL, X0_SOLVER_MARGIN

# -fno-semantic-interposition: the libraries are position-independent (the Python binding loads
# them as a shared object), and without it GCC may neither inline nor specialise a call between two
# exported functions of one file (CasADi's, the MLP kernel's): 8 % of an nh RTI solve (callgrind).
# No effect on code that is not position-independent (bare metal).
C_FLAGS = ("-O3", "-fno-semantic-interposition", "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic")
NLP_FUNCTIONS = ("nlp_f", "nlp_g", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l")
C_INFINITY = 1e20  # IPOPT treats |bound| >= 1e19 as no bound


def kkt_solver_choice(ocp: OCP) -> tuple[bool, str]:
    """Whether nhcodegen's KKT solver fits this OCP; if not, why (the controller then uses MUMPS).

    The solver factorises in the stage-wise order without pivoting: a pivot is a variable's
    Hessian diagonal plus its barrier term. Bounded variables always have a barrier term;
    unbounded ones need positive weights (the stage, terminal and input weights restricted to
    them positive definite), or a pivot can be exactly zero and IPOPT would regularise every
    factorisation."""
    if ocp.kkt_elimination_order().size == 0:
        return False, "some variables have equal bounds (IPOPT removes them; the stage-wise pivot order does not apply)"
    p = ocp.problem
    terminal = p.P if ocp.spec.variant.terminal_weight == "P" else p.Q
    for name, weight, lb, ub, names in (("Q", p.Q, p.x_lb, p.x_ub, p.state_names),
                                        ("terminal weight", terminal, p.x_lb, p.x_ub, p.state_names),
                                        ("R", p.R, p.u_lb, p.u_ub, p.input_names)):
        free = (np.asarray(lb) <= -IPOPT_INFINITY) & (np.asarray(ub) >= IPOPT_INFINITY)
        if free.any():
            block = np.asarray(weight)[np.ix_(free, free)]
            if np.linalg.eigvalsh(block).min() <= 1e-12 * max(1.0, np.abs(block).max()):
                unbounded = ", ".join(n for n, f in zip(names, free) if f)
                return False, (f"{name} is not positive definite on the unbounded variables ({unbounded}): "
                               "pivots could vanish without pivoting")
    return True, ""


def runtime_defaults(ocp: OCP, solver: str = options.SOLVER_IPOPT) -> dict[str, float]:
    """The options the controller starts with (options.py), plus MUMPS where nhcodegen's KKT solver
    does not fit (kkt_solver_choice)."""
    network = ocp.network is not None
    if solver != options.SOLVER_IPOPT:
        return options.defaults(ocp.has_tail_rows, solver, network)
    own, _ = kkt_solver_choice(ocp)
    return {**options.defaults(ocp.has_tail_rows, network=network), **({} if own else {"linear_solver_mumps": 1})}
DEFAULT_NAME = "nhmpc"  # the controller's name: prefix of its C symbols, macros, files and CMake targets
RUNTIME_LIBRARY = "libnhmpc_runtime.a"  # the shared runtime, the same in every build: any number of controllers link it
_NAME = re.compile(r"[a-z_][a-z0-9_]*")
# template -> output file ("{}" is the controller's name); the table is the whole rendering step
TEMPLATE_MAP = {
    "nhmpc.h.j2": "{}.h",
    "nhmpc.c.j2": "{}.c",
    "nhmpc_cdef.h.j2": "{}_cdef.h",
    "CMakeLists.txt.j2": "CMakeLists.txt",
    "main_nhmpc.c.j2": "main_{}.c",
}


def check_name(name: str) -> str:
    """A controller name is a lowercase C identifier that cannot collide with the shared runtime."""
    if not isinstance(name, str) or not _NAME.fullmatch(name) or len(name) > 64:
        raise ValueError(f"name {name!r}: must be a lowercase C identifier (letters a-z, digits, '_'; not starting with a digit)")
    if name.startswith(DEFAULT_NAME + "_"):
        raise ValueError(f"name {name!r}: reserved (the shared runtime uses nhmpc_*); choose another")
    return name


def output_files(name: str) -> dict[str, str]:
    """The files a controller called ``name`` consists of, by role."""
    return {"header": f"{name}.h", "source": f"{name}.c", "cdef": f"{name}_cdef.h",
            "functions": f"{name}_functions.c", "functions_header": f"{name}_functions.h",
            "library": f"lib{name}.a", "runtime_library": RUNTIME_LIBRARY, "main": f"main_{name}", "pkg_config": f"{name}.pc"}
NETWORK_FILE = "network.npz"  # the build's own copy of its network: the build directory is self-contained
RUNTIME_FILES = ("nhmpc_runtime.h", "nhmpc_runtime.c", "nhmpc_kkt.h", "nhmpc_kkt.c", "nhmpc_ipopt.h", "nhmpc_ipopt.cpp")
# the SQP / RTI controllers (--solver rti|sqp): their own solve loop and CMake, a runtime without IPOPT
SQP_TEMPLATE_MAP = {("nhmpc_sqp.c.j2" if t == "nhmpc.c.j2" else "CMakeLists_sqp.txt.j2" if t == "CMakeLists.txt.j2" else t): o
                    for t, o in TEMPLATE_MAP.items()}
SQP_RUNTIME_FILES = ("nhmpc_runtime.h", "nhmpc_runtime.c", "nhmpc_qp_riccati.h", "nhmpc_qp_riccati.c")


def solver_files(solver: str) -> tuple[dict[str, str], tuple[str, ...]]:
    """(template map, runtime files) of a controller generated with ``solver``."""
    return (TEMPLATE_MAP, RUNTIME_FILES) if solver == options.SOLVER_IPOPT else (SQP_TEMPLATE_MAP, SQP_RUNTIME_FILES)
CXX_FLAGS = ("-O2", "-std=c++11", "-Wall", "-Wextra", "-Werror", "-pedantic")


def templates_dir() -> Path:
    return Path(str(resources.files("nhcodegen.templates")))


def runtime_dir() -> Path:
    return Path(str(resources.files("nhcodegen.c_runtime")))


# ---- emitters: numbers become C literals here and nowhere else -----------------
def c_double(v: float) -> str:
    v = float(v)
    if np.isnan(v):
        raise ValueError("NaN cannot be emitted as a bound")
    if np.isinf(v):
        return f"{'-' if v < 0 else ''}{C_INFINITY:.0e}"
    text = repr(v)
    return text if any(c in text for c in ".en") else text + ".0"


def c_array(values, fmt=c_double, per_line: int = 8) -> str:
    items = [fmt(v) for v in np.asarray(values).reshape(-1)]
    if not items:
        return "{ 0 }"
    lines = [", ".join(items[i:i + per_line]) for i in range(0, len(items), per_line)]
    return "{\n    " + ",\n    ".join(lines) + "\n}"


def c_initialiser(values) -> str:
    """A short array initialiser on one line (for a macro)."""
    return "{ " + ", ".join(c_double(v) for v in np.asarray(values).reshape(-1)) + " }"


def c_int_array(values) -> str:
    return c_array(values, fmt=lambda v: str(int(v)), per_line=16)


# ---- stage: export the CasADi functions ---------------------------------------------
def _named(fn: ca.Function, name: str) -> ca.Function:
    """Give a function its C name without changing what it computes (a thin MX call), as
    one flat SX body where that stays small (_flattened)."""
    fn = _flattened(fn)
    args = [ca.MX.sym(fn.name_in(i), fn.sparsity_in(i)) for i in range(fn.n_in())]
    return ca.Function(name, args, fn.call(args), fn.name_in(), fn.name_out())


# An MX function's generated code runs every node of its graph at every call: the transposes,
# projections and copies that assemble its blocks, and the cost's Hessian on the network's
# outputs recomputed even where it is a constant. Expanded to SX, CasADi folds the constants and
# leaves only arithmetic; SX inlines every call though, so a function whose stages are each a
# large SX body (the dynamics' derivatives of a long horizon) stays MX, its stages called.
FLAT_SX_BUDGET = 10_000  # SX instructions


def _flattened(fn: ca.Function) -> ca.Function:
    if not fn.is_a("MXFunction"):
        return fn
    flat = fn.expand()
    return flat if flat.n_instructions() <= FLAT_SX_BUDGET else fn


def generated_functions(ocp: OCP, name: str = DEFAULT_NAME, solver: str = options.SOLVER_IPOPT) -> dict[str, ca.Function]:
    """The CasADi functions of the controller, by their C names (``name`` + ``_`` + role); the SQP
    controllers add the Gauss-Newton Hessian (OCP.gauss_newton_hessian)."""
    split = ocp.split_functions()  # with a network: its y, J and curvature come from the MLP kernel
    if split is None:
        nlp = ocp.nlp_functions()
        fns = {f"{name}_{n}": _named(nlp[n], f"{name}_{n}") for n in NLP_FUNCTIONS}
    else:
        fns = {f"{name}_{n}": _named(split[n], f"{name}_{n}") for n in (*NLP_FUNCTIONS, "tail_adjoint")}
        relaxed = ocp.relaxed() if solver == options.SOLVER_IPOPT else None  # lazy_tail_rows: IPOPT's only
        if relaxed is not None:  # f and grad_f are the same; g, its Jacobian and the Hessian lose the tail rows
            rsplit = relaxed.split_functions()
            fns.update({f"{name}_relaxed_{n}": _named(rsplit[n], f"{name}_relaxed_{n}")
                        for n in ("nlp_g", "nlp_jac_g", "nlp_hess_l", "tail_adjoint")})
    if solver != options.SOLVER_IPOPT:
        fns[f"{name}_nlp_hess_gn"] = _named(ocp.gauss_newton_hessian(), f"{name}_nlp_hess_gn")
    step = ocp.problem.step_function()
    fns[f"{name}_step"] = _named(step, f"{name}_step")
    # (the plan's network tail is the MLP kernel's y at its x_M, in every controller; of several
    # heads, the one tail_choice picks)
    if ocp.heads > 1:
        fns[f"{name}_tail_choice"] = _named(ocp.tail_choice, f"{name}_tail_choice")
    return fns


# CasADi's C passes (arg, res, iw, w, mem) to every function whether it uses them or not, and
# has no code-generation option to mark them unused; under -Wextra -Werror that fails. CMake
# compiles the file with -Wno-unused-parameter (FUNCTIONS_C_FLAGS); this prelude makes the same
# exception inside the file, so that a user compiling it with their own -Wall -Wextra -Werror
# flags gets no error either, and every other warning stays on. CasADi's text is not edited.
FUNCTIONS_C_FLAGS = ("-Wno-unused-parameter",)
FUNCTIONS_PRELUDE = """/* nhcodegen: CasADi's functions take (arg, res, iw, w, mem) whether they use them or not */
#if defined(__GNUC__)
#pragma GCC diagnostic ignored "-Wunused-parameter"
#endif
"""


# CasADi's dense product z += x y for column-major x, as it writes it and as we reorder it: the
# innermost loop over the rows of x (contiguous) instead of its columns (strided by nrow_x),
# so the compiler vectorises the matrix-vector products of the network. Every z[j] still sums
# its k terms in the same order: the results are bit-for-bit the same (no FP contraction in ISO C).
_DENSE_PRODUCT_STRIDED = """    for (i=0; i<ncol_y; ++i) {
      for (j=0; j<nrow_x; ++j) {
        for (k=0; k<ncol_x; ++k) {
          z[j + i*nrow_x] += x[j + k*nrow_x] * y[k + i*ncol_x];
        }
      }
    }"""
_DENSE_PRODUCT_CONTIGUOUS = """    for (i=0; i<ncol_y; ++i) {
      for (k=0; k<ncol_x; ++k) {
        for (j=0; j<nrow_x; ++j) {
          z[j + i*nrow_x] += x[j + k*nrow_x] * y[k + i*ncol_x];
        }
      }
    }"""


def contiguous_dense_products(text: str) -> str:
    """Reorder the loops of casadi_mtimes_dense (profile: 19 % of a solve, strided access)."""
    return text.replace(_DENSE_PRODUCT_STRIDED, _DENSE_PRODUCT_CONTIGUOUS)


def export_functions(ocp: OCP, out_dir: Path, name: str = DEFAULT_NAME,
                     solver: str = options.SOLVER_IPOPT) -> dict[str, Any]:
    fns = generated_functions(ocp, name, solver)
    # the generator's name is CasADi's prefix of its own helpers: two controllers never clash
    cg = ca.CodeGenerator(f"{name}_functions", {"with_header": True, "casadi_int": "int", "verbose": False})
    for fn in fns.values():
        cg.add(fn)
    cg.generate(str(out_dir) + "/")
    source = out_dir / f"{name}_functions.c"
    source.write_text(FUNCTIONS_PRELUDE + contiguous_dense_products(source.read_text()))
    jac = fns[f"{name}_nlp_jac_g"].sparsity_out(1)
    hess = fns[f"{name}_nlp_hess_l"].sparsity_out(0)
    if not hess.is_triu():
        raise RuntimeError("CasADi returned a Hessian that is not upper triangular")
    step = fns[f"{name}_step"]
    return {
        "sz_arg": max(f.sz_arg() for f in fns.values()),
        "sz_res": max(f.sz_res() for f in fns.values()),
        "sz_iw": max(f.sz_iw() for f in fns.values()),
        "sz_w": max(f.sz_w() for f in fns.values()),
        "step_sz_arg": step.sz_arg(), "step_sz_res": step.sz_res(), "step_sz_iw": step.sz_iw(), "step_sz_w": step.sz_w(),
        "nnz_jac": jac.nnz(), "jac_row": jac.row(), "jac_col": jac.get_col(),
        # CasADi gives the upper triangle; IPOPT wants the lower: swap row and column
        "nnz_hess": hess.nnz(), "hess_row": hess.get_col(), "hess_col": hess.row(),
        "functions": sorted(fns),
        "relaxed": _relaxed_sparsity(fns, name),
    }


def _relaxed_sparsity(fns: dict[str, ca.Function], name: str) -> dict[str, Any] | None:
    if f"{name}_relaxed_nlp_jac_g" not in fns:
        return None
    jac, hess = fns[f"{name}_relaxed_nlp_jac_g"].sparsity_out(1), fns[f"{name}_relaxed_nlp_hess_l"].sparsity_out(0)
    if not hess.is_triu():
        raise RuntimeError("CasADi returned a Hessian that is not upper triangular")
    return {"nnz_jac": jac.nnz(), "jac_row": jac.row(), "jac_col": jac.get_col(),
            "nnz_hess": hess.nnz(), "hess_row": hess.get_col(), "hess_col": hess.row()}


# ---- stage: render the templates --------------------------------------------------
def _environment() -> jinja2.Environment:
    return jinja2.Environment(loader=jinja2.FileSystemLoader(str(templates_dir())), undefined=jinja2.StrictUndefined,
                              trim_blocks=True, lstrip_blocks=True, keep_trailing_newline=True, autoescape=False)


def ipopt_option_rows(ipopt_options: dict[str, Any]) -> list[tuple[str, str, str]]:
    rows = []  # print_level 0 and sb are set by the adapter before IPOPT initialises
    for name, value in sorted(ipopt_options.items()):
        if isinstance(value, bool) or isinstance(value, str):
            rows.append((name, "str", json.dumps(value if isinstance(value, str) else ("yes" if value else "no"))))
        elif isinstance(value, (int, np.integer)):
            rows.append((name, "int", str(int(value))))
        else:
            rows.append((name, "num", c_double(value)))
    return rows


def network_context(ocp: OCP) -> dict[str, Any]:
    """The network's numbers for the runtime's MLP kernel (nhmpc_mlp), when the NLP has one."""
    if ocp.split_functions() is None:
        return {"network": None}
    net = ocp.network
    dims = [net.n_in] + [W.shape[0] for W in net.weights]
    work = 2 * max(dims) + sum(d * (1 + net.n_in) for d in dims[1:-1])  # = nhmpc_mlp_work_size
    return {"network": {
        "n_layers": len(net.weights), "dims": c_int_array(dims), "n_out": net.n_out, "work": work, "heads": net.heads,
        "weights": [c_array(W.T) for W in net.weights],  # column-major: the kernel works by columns
        "biases": [c_array(b) for b in net.biases],
        "in_mean": c_array(net.in_mean), "in_std": c_array(net.in_std), "n_in": net.n_in,
        "out_mean": c_array(net.out_mean), "out_std": c_array(net.out_std),
        "x_M": ocp.x_index[ocp.M][0]}}


def render_context(ocp: OCP, exported: dict[str, Any], input_hash: str, name: str = DEFAULT_NAME,
                   solver: str = options.SOLVER_IPOPT) -> dict[str, Any]:
    context = _render_context(ocp, exported, input_hash, name, solver)
    if solver != options.SOLVER_IPOPT:
        from .sqp import sqp_context

        context.update(sqp_context(ocp, exported, solver))
    return context


def _render_context(ocp: OCP, exported: dict[str, Any], input_hash: str, name: str, solver: str) -> dict[str, Any]:
    p = ocp.problem
    kkt_order = ocp.kkt_elimination_order()
    n_states = ocp.M + 1 + (ocp.spec.tail if ocp.tail_function is not None else 0)
    return {
        "prefix": name, "PREFIX": name.upper(),
        "version": __version__, "input_hash": input_hash, "controller": ocp.spec.controller,
        "problem_name": p.name, "state_names": p.state_names, "input_names": p.input_names,
        "nx": p.nx, "nu": p.nu, "horizon": ocp.M, "tail": ocp.spec.tail if ocp.tail_function is not None else 0,
        "n_states": n_states, "n_w": ocp.n_w, "n_g": ocp.n_g, "ts": c_double(p.ts), "steps": p.steps,
        "lbw": c_array(ocp.lbw), "ubw": c_array(ocp.ubw), "lbg": c_array(ocp.lbg), "ubg": c_array(ocp.ubg),
        "u_lb": c_array(p.u_lb), "u_ub": c_array(p.u_ub), "x_lb": c_array(p.x_lb), "x_ub": c_array(p.x_ub),
        "x_init": c_array(p.x_init), "Q": c_array(p.Q), "R": c_array(p.R),
        # run-time parameters (none: the templates render what they rendered before parameters existed)
        "n_p": p.n_p, "parameter_names": p.parameters,
        "parameter_units": p.parameter_units or ("",) * p.n_p,
        **({k: c_initialiser(getattr(p, k)) if p.n_p else "" for k in ("p_lb", "p_ub", "p_nominal")}),
        "p_box": [(n, c_double(lo), c_double(hi), c_double(v)) for n, lo, hi, v in
                  zip(p.parameters, p.p_lb, p.p_ub, p.p_nominal)] if p.n_p else [],
        "x_ref": c_array(p.x_ref), "u_ref": c_array(p.u_ref),
        "nnz_jac": exported["nnz_jac"], "jac_row": c_int_array(exported["jac_row"]), "jac_col": c_int_array(exported["jac_col"]),
        "nnz_hess": exported["nnz_hess"], "hess_row": c_int_array(exported["hess_row"]), "hess_col": c_int_array(exported["hess_col"]),
        "sz_arg": exported["sz_arg"], "sz_res": exported["sz_res"], "sz_iw": exported["sz_iw"], "sz_w": exported["sz_w"],
        **{k: exported[k] for k in ("step_sz_arg", "step_sz_res", "step_sz_iw", "step_sz_w")},
        "ipopt_options": ipopt_option_rows(ocp.ipopt_options), "c_flags": C_FLAGS, "functions_c_flags": FUNCTIONS_C_FLAGS,
        "x0_bound_tol": c_double(X0_BOUND_TOL), "x0_solver_margin": c_double(X0_SOLVER_MARGIN), "cxx_flags": CXX_FLAGS,
        "kkt_order": c_int_array(kkt_order), "kkt_dim": len(kkt_order),
        "runtime_defaults": [(name, c_double(value)) for name, value in runtime_defaults(ocp, solver).items()],
        "options": [{"name": o.name, "check": o.c_check("value"), "apply": o.apply, "range": o.range_text(),
                     "doc": o.doc} for o in options.for_controller(ocp.has_tail_rows, solver)],
        "solver": solver,
        **network_context(ocp),
        "relaxed": relaxed_context(ocp, exported.get("relaxed")),
    }


def relaxed_context(ocp: OCP, sparsity: dict[str, Any] | None) -> dict[str, Any] | None:
    """The nh problem without tail rows, for the lazy tail bounds (OCP.relaxed)."""
    relaxed = ocp.relaxed()
    if relaxed is None or sparsity is None:
        return None
    order = relaxed.kkt_elimination_order()
    return {"n_g": relaxed.n_g, "lbg": c_array(relaxed.lbg), "ubg": c_array(relaxed.ubg),
            "nnz_jac": sparsity["nnz_jac"], "jac_row": c_int_array(sparsity["jac_row"]), "jac_col": c_int_array(sparsity["jac_col"]),
            "nnz_hess": sparsity["nnz_hess"], "hess_row": c_int_array(sparsity["hess_row"]),
            "hess_col": c_int_array(sparsity["hess_col"]), "kkt_order": c_int_array(order), "kkt_dim": len(order)}


def render(context: dict[str, Any], out_dir: Path) -> list[str]:
    env = _environment()
    written = []
    template_map, runtime_files = solver_files(context.get("solver", options.SOLVER_IPOPT))
    for template, pattern in template_map.items():
        output = pattern.format(context["prefix"])
        text = env.get_template(template).render(**context)
        for marker in ("{{", "{%", "}}", "%}"):
            if marker in text:
                raise RuntimeError(f"template {template}: '{marker}' survived rendering")
        (out_dir / output).write_text(text)
        written.append(output)
    for name in runtime_files:
        shutil.copyfile(runtime_dir() / name, out_dir / name)
        written.append(name)
    return written


# ---- stage: hash and manifest -----------------------------------------------------------
def generator_digest(package: Path = Path(__file__).parent) -> str:
    """The generator's own code: a change to how the NLP or its derivatives are written must
    rebuild, whether or not the version number moved."""
    return _tree_digest(list(package.glob("*.py")))


def _tree_digest(paths: list[Path]) -> str:
    h = hashlib.sha256()
    for path in sorted(paths):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()


@dataclasses.dataclass
class BuildSettings:
    controller: str
    horizon: int
    tail: int
    problem: Any  # a Problem, or a built-in name / model file path (the CLI's spelling)
    model: str | None
    target: str = "native"
    gamma: float = 0.0  # tightening of the tail (phi_gamma, the data-generation OCP)
    name: str = DEFAULT_NAME  # prefix of every generated symbol, macro, file and CMake target
    solver: str = options.SOLVER_IPOPT  # ipopt, or the pure-C rti / sqp (nhcodegen/sqp.py)

    def as_dict(self) -> dict[str, Any]:
        from .problem import problem_label

        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["problem"] = problem_label(self.problem)
        d["model"] = None if self.model is None else str(Path(self.model).resolve())
        return d


def input_hash(ocp: OCP, settings: BuildSettings, network: MLP | None) -> str:
    solver = settings.solver
    template_map, runtime_files = solver_files(solver)
    blob = {
        "generator": __version__, "casadi": ca.__version__, "problem": ocp.problem.digest(),
        "name": settings.name, "spec": dataclasses.asdict(ocp.spec), "network": None if network is None else network.digest(),
        "ipopt_options": ocp.ipopt_options, "runtime_defaults": runtime_defaults(ocp, solver), "target": settings.target,
        "runtime_options": [o.as_dict() for o in options.for_controller(ocp.has_tail_rows, solver)],
        "c_flags": C_FLAGS, "cxx_flags": CXX_FLAGS, "functions_c_flags": FUNCTIONS_C_FLAGS,
        "functions_prelude": FUNCTIONS_PRELUDE,
        "generator_sources": generator_digest(),
        "templates": _tree_digest([templates_dir() / t for t in template_map]),
        "runtime": _tree_digest([runtime_dir() / f for f in runtime_files]),
    }
    if solver != options.SOLVER_IPOPT:
        blob["solver"] = solver
    return hashlib.sha256(json.dumps(blob, sort_keys=True, default=str).encode()).hexdigest()


def manifest(ocp: OCP, settings: BuildSettings, network: MLP | None, digest: str, out_dir: Path,
             files: list[str]) -> dict[str, Any]:
    own_kkt, kkt_reason = kkt_solver_choice(ocp)
    p = ocp.problem
    return {
        "generator": "nhcodegen", "generator_version": __version__, "casadi_version": ca.__version__,
        "input_hash": digest, "name": settings.name, "settings": settings.as_dict(),
        "problem": p.settings(), "problem_digest": p.digest(), "problem_description": p.describe(),
        "ocp": {"controller": ocp.spec.controller, "horizon": ocp.M, "tail": ocp.spec.tail, "n_w": ocp.n_w, "n_g": ocp.n_g,
                "ipopt_options": ocp.ipopt_options, "runtime_defaults": runtime_defaults(ocp, settings.solver),
                "kkt_solver": "nhcodegen" if own_kkt else "mumps", "kkt_solver_reason": kkt_reason,
                "solver": settings.solver,
                "runtime_options": [o.as_dict() for o in options.for_controller(ocp.has_tail_rows, settings.solver)]},
        "network": None if network is None else {"digest": network.digest(), "kind": network.kind,
                                                 "hidden": [w.shape[0] for w in network.weights[:-1]],
                                                 "file": NETWORK_FILE,
                                                 "train_command": network.metadata.get("train_command"),
                                                 "data_hash": network.metadata.get("data_hash")},
        "c_flags": list(C_FLAGS), "cxx_flags": list(CXX_FLAGS), "functions_c_flags": list(FUNCTIONS_C_FLAGS),
        "files": {f: hashlib.sha256((out_dir / f).read_bytes()).hexdigest() for f in sorted(files)},
    }
