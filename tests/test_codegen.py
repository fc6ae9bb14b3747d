"""Generated C: determinism, warning-free compilation, agreement with CasADi, the build."""

import ctypes
import json
import re
import shutil
import subprocess
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from conftest import REPO, run_cli
from nhcodegen import build as build_mod
from nhcodegen import codegen
from nhcodegen.errors import NhError
from nhcodegen.network import MLP
from nhcodegen.ocp import OCP, OCPSpec

STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O1"]


def random_state_net(nx=4, tail=22, seed=0):
    rng = np.random.default_rng(seed)
    sizes = [nx, 32, 32, 32, nx * tail]
    W = [rng.normal(size=(b, a)) / np.sqrt(a) for a, b in zip(sizes[:-1], sizes[1:])]
    b = [rng.normal(size=s) * 0.1 for s in sizes[1:]]
    return MLP(W, b, np.zeros(nx), np.ones(nx), np.zeros(nx * tail), 0.5 * np.ones(nx * tail), {"kind": "state"})


def generate(ocp, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    exported = codegen.export_functions(ocp, out)
    codegen.render(codegen.render_context(ocp, exported, "0" * 64), out)


@pytest.fixture(scope="module")
def nh_ocp(pendulum):
    return OCP(pendulum, OCPSpec("nh", 8, 22), random_state_net())


@pytest.fixture(scope="module")
def nh_sources(nh_ocp, tmp_path_factory):
    out = tmp_path_factory.mktemp("gen") / "nh"
    generate(nh_ocp, out)
    return out


def test_same_inputs_same_bytes(nh_ocp, nh_sources, tmp_path):
    generate(nh_ocp, tmp_path / "again")
    files = sorted(p.name for p in nh_sources.iterdir())
    assert "nhmpc_functions.c" in files and "nhmpc.c" in files and "nhmpc_cdef.h" in files
    for name in files:
        assert (nh_sources / name).read_bytes() == (tmp_path / "again" / name).read_bytes(), name


def test_no_template_markers_and_no_timestamps(nh_sources):
    for path in nh_sources.iterdir():
        text = path.read_text()
        assert "{{" not in text and "{%" not in text, path.name
        assert not re.search(r"\b\d{4}-\d{2}-\d{2}\b|\b\d{2}:\d{2}:\d{2}\b", text), path.name


@pytest.mark.parametrize("source", ["nhmpc.c", "nhmpc_functions.c", "nhmpc_runtime.c", "main_nhmpc.c"])
def test_sources_compile_warning_free(nh_sources, source, tmp_path):
    proc = subprocess.run(["gcc", *STRICT, "-I", str(nh_sources), "-I", "/usr/include/coin", "-c", str(nh_sources / source),
                           "-o", str(tmp_path / "o.o")], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr


@pytest.mark.parametrize("cc", ["gcc", "clang"])
def test_casadi_output_compiles_under_strict_flags_unedited(nh_sources, cc, tmp_path):
    """CasADi's text is kept as written (no casts inserted): one prelude marks its unused
    parameters as such, for CMake's flags and for a user's own -Wextra -Werror alike."""
    text = (nh_sources / "nhmpc_functions.c").read_text()
    assert text.startswith(codegen.FUNCTIONS_PRELUDE)
    assert not re.search(r"^\s*\(void\)\w+;", text, re.M)  # no parameter cast to void
    casadi_part = tmp_path / "casadi_only.c"
    casadi_part.write_text(text[len(codegen.FUNCTIONS_PRELUDE):])
    check = [cc, *STRICT, "-fsyntax-only", "-I", str(nh_sources)]  # the warnings, without the optimiser's time
    without = subprocess.run([*check, str(casadi_part)], capture_output=True, text=True)
    assert without.returncode != 0 and "unused-parameter" in without.stderr  # the prelude is what makes it pass
    proc = subprocess.run([*check, str(nh_sources / "nhmpc_functions.c")], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    cmake = (nh_sources / "CMakeLists.txt").read_text()
    assert "nhmpc_functions.c PROPERTIES COMPILE_OPTIONS \"-Wno-unused-parameter\"" in cmake


def _call(lib, name, fn, inputs):
    """Call a CasADi-generated C function through ctypes with CasADi's calling convention."""
    dbl_p = ctypes.POINTER(ctypes.c_double)
    args = (dbl_p * max(fn.sz_arg(), 1))()
    bufs = []
    for i, v in enumerate(inputs):
        arr = np.ascontiguousarray(np.asarray(v, dtype=float).ravel())
        bufs.append(arr)
        args[i] = arr.ctypes.data_as(dbl_p)
    res = (dbl_p * max(fn.sz_res(), 1))()
    outs = [np.zeros(fn.sparsity_out(i).nnz()) for i in range(fn.n_out())]
    for i, o in enumerate(outs):
        res[i] = o.ctypes.data_as(dbl_p)
    iw = (ctypes.c_int * max(fn.sz_iw(), 1))()
    w = (ctypes.c_double * max(fn.sz_w(), 1))()
    assert getattr(lib, name)(args, res, iw, w, 0) == 0
    return outs


def test_every_generated_function_matches_casadi(nh_ocp, nh_sources, tmp_path):
    so = tmp_path / "functions.so"
    subprocess.run(["gcc", "-O2", "-shared", "-fPIC", str(nh_sources / "nhmpc_functions.c"), "-o", str(so), "-lm"], check=True)
    lib = ctypes.CDLL(str(so))
    fns = codegen.generated_functions(nh_ocp)
    assert set(fns) == {"nhmpc_nlp_f", "nhmpc_nlp_g", "nhmpc_nlp_grad_f", "nhmpc_nlp_jac_g", "nhmpc_nlp_hess_l",
                        "nhmpc_step", "nhmpc_tail_adjoint", "nhmpc_relaxed_nlp_g",
                        "nhmpc_relaxed_nlp_jac_g", "nhmpc_relaxed_nlp_hess_l", "nhmpc_relaxed_tail_adjoint"}
    rng = np.random.default_rng(42)
    for name, fn in fns.items():
        for _ in range(5):
            inputs = [rng.uniform(-2, 2, fn.sparsity_in(i).nnz()) for i in range(fn.n_in())]
            got = _call(lib, name, fn, inputs)
            ref = fn.call([ca.DM(fn.sparsity_in(i), v) for i, v in enumerate(inputs)])
            for g, r in zip(got, ref):
                r = np.asarray(r.nonzeros() if hasattr(r, "nonzeros") else r).ravel()
                scale = np.maximum(np.abs(r), 1.0)
                assert np.max(np.abs(g - r) / scale) < 1e-12, name


def test_small_functions_are_generated_flat_with_the_same_values(nh_ocp):
    """Functions whose SX form is small are generated as SX (no MX glue at run time), the large
    ones (the pendulum's exact Hessian: eight stages of RK4 second derivatives) stay MX; each
    flattened one computes what the MX one does."""
    split = nh_ocp.split_functions()
    flat = {n: codegen._flattened(f) for n, f in split.items()}
    assert flat["nlp_grad_f"].is_a("SXFunction") and flat["nlp_f"].is_a("SXFunction")
    assert flat["nlp_hess_l"] is split["nlp_hess_l"] and split["nlp_hess_l"].expand().n_instructions() > codegen.FLAT_SX_BUDGET
    seed = 3
    print("seed", seed)
    rng = np.random.default_rng(seed)
    for name, fn in flat.items():
        if fn is split[name]:
            continue
        for _ in range(3):
            inputs = [ca.DM(fn.sparsity_in(i), rng.uniform(-2, 2, fn.sparsity_in(i).nnz())) for i in range(fn.n_in())]
            for got, ref in zip(fn.call(inputs), split[name].call(inputs)):
                assert got.sparsity() == ref.sparsity(), name
                r = np.asarray(ref.nonzeros())
                assert np.max(np.abs(np.asarray(got.nonzeros()) - r) / np.maximum(np.abs(r), 1.0)) < 1e-12, name


class _CMLP(ctypes.Structure):
    _fields_ = [("n_layers", ctypes.c_int), ("dims", ctypes.POINTER(ctypes.c_int)),
                ("W", ctypes.POINTER(ctypes.POINTER(ctypes.c_double))), ("b", ctypes.POINTER(ctypes.POINTER(ctypes.c_double))),
                ("in_mean", ctypes.POINTER(ctypes.c_double)), ("in_std", ctypes.POINTER(ctypes.c_double)),
                ("out_mean", ctypes.POINTER(ctypes.c_double)), ("out_std", ctypes.POINTER(ctypes.c_double))]


@pytest.mark.parametrize("n_in, hidden, n_out", [(4, (32, 32, 32), 88), (3, (7,), 5), (2, (), 3)])
def test_mlp_kernel_matches_casadi(tmp_path, n_in, hidden, n_out):
    """The runtime's MLP kernel (value, Jacobian, curvature sum c_i d2y_i/dx2) against CasADi's AD."""
    seed = 7
    print("seed", seed)
    rng = np.random.default_rng(seed)
    dims = [n_in, *hidden, n_out]
    net = MLP([rng.normal(size=(dims[i + 1], dims[i])) / np.sqrt(dims[i]) for i in range(len(dims) - 1)],
              [rng.normal(size=d) * 0.3 for d in dims[1:]], rng.normal(size=n_in), rng.uniform(0.5, 2, n_in),
              rng.normal(size=n_out), rng.uniform(0.5, 2, n_out), {"kind": "state"})
    so = tmp_path / "runtime.so"
    subprocess.run(["gcc", *STRICT, "-shared", "-fPIC", str(REPO / "c_runtime" / "nhmpc_runtime.c"), "-o", str(so), "-lm"],
                   check=True)
    lib = ctypes.CDLL(str(so))
    dbl = ctypes.POINTER(ctypes.c_double)
    keep = [np.ascontiguousarray(W.T.ravel()) for W in net.weights] + [np.ascontiguousarray(b) for b in net.biases]
    ptr = lambda a: a.ctypes.data_as(dbl)  # noqa: E731
    W = (dbl * len(net.weights))(*[ptr(a) for a in keep[:len(net.weights)]])
    b = (dbl * len(net.weights))(*[ptr(a) for a in keep[len(net.weights):]])
    stats = [np.ascontiguousarray(a, dtype=float) for a in (net.in_mean, net.in_std, net.out_mean, net.out_std)]
    c_dims = (ctypes.c_int * len(dims))(*dims)
    m = _CMLP(len(net.weights), c_dims, W, b, *[ptr(a) for a in stats])
    work = np.zeros(lib.nhmpc_mlp_work_size(ctypes.byref(m)))
    x_sym = ca.MX.sym("x", n_in)
    c_sym = ca.MX.sym("c", n_out)
    y_sym = net.casadi_function()(x_sym)
    ref = ca.Function("ref", [x_sym, c_sym], [y_sym, ca.jacobian(y_sym, x_sym), ca.hessian(ca.dot(c_sym, y_sym), x_sym)[0]])
    for _ in range(5):
        x, c = rng.normal(size=n_in) * 2, rng.normal(size=n_out)
        y, J, H = np.zeros(n_out), np.zeros(n_out * n_in), np.zeros(n_in * n_in)
        lib.nhmpc_mlp_eval(ctypes.byref(m), ptr(x), ptr(y), ptr(J), ptr(work))
        lib.nhmpc_mlp_curvature(ctypes.byref(m), ptr(c), ptr(H), ptr(work))
        y_ref, J_ref, H_ref = (np.asarray(v) for v in ref(x, c))
        np.testing.assert_allclose(y, y_ref.ravel(), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(J.reshape(n_in, n_out).T, J_ref, rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(H.reshape(n_in, n_in).T, H_ref, rtol=1e-10, atol=1e-11)


def _network_terms(ocp, w, sigma, lam):
    """y, J = dy/dx_M and Hc = sum_i c_i d2y_i/dx_M2 at w, as the C runtime's MLP kernel gives them."""
    x_m = ca.SX.sym("x", ocp.nx)
    y = ocp.network.casadi_function("tail_net", symbolic=ca.SX)(x_m)
    c = ca.SX.sym("c", y.shape[0])
    terms = ca.Function("terms", [x_m, c], [y, ca.jacobian(y, x_m), ca.hessian(ca.dot(c, y), x_m)[0]])
    x_val = w[ocp.x_index[ocp.M]]
    y_val = terms(x_val, np.zeros(y.shape[0]))[0]
    c_val = ocp.split_functions()["tail_adjoint"](y_val, sigma, lam)
    return [np.asarray(v) for v in terms(x_val, c_val)]


@pytest.mark.parametrize("model, controller, horizon, tail", [
    ("pendulum", "baseline", 30, 0), ("pendulum", "nh", 8, 22),
    ("examples/models/planar_quadrotor.py", "baseline", 20, 0),  # 2 inputs, u_ref = m g / 2
    ("examples/models/pendulum_setpoint.py", "baseline", 30, 0),  # run-time parameters
    ("examples/models/torque_pendulum.py", "phi_gamma", 15, 45),  # tightened tail stages
])
def test_stage_derivatives_equal_casadis_ad_of_the_whole_nlp(model, controller, horizon, tail):
    """The Jacobian and Lagrangian Hessian the controller is generated from (one stage's SX
    derivatives, assembled) against CasADi's own AD of the whole NLP: same pattern, same values."""
    from nhcodegen.problem import load_problem

    problem = load_problem(model if model == "pendulum" else str(REPO / model))
    net = random_state_net(problem.nx, tail) if controller == "nh" else None
    ocp = OCP(problem, OCPSpec(controller, horizon, tail, 0.1 if controller == "phi_gamma" else 0.0), net)
    reference = ocp.nlpsol(expand=False)
    seed = 7
    print(f"seed {seed}")
    rng = np.random.default_rng(seed)
    for _ in range(3):
        w, p = rng.uniform(-1.5, 1.5, ocp.n_w), rng.uniform(-1, 1, ocp.p.shape[0])
        sigma, lam = rng.uniform(0.5, 2), rng.normal(size=ocp.n_g)
        if net is None:
            own = ocp.nlp_functions()
            args_jac, args_hess = (w, p), (w, p, sigma, lam)
        else:
            own = ocp.split_functions()
            y, J, Hc = _network_terms(ocp, w, sigma, lam)
            args_jac, args_hess = (w, p, y, J), (w, p, sigma, lam, y, J, Hc)
        for name, args, out in (("nlp_jac_g", args_jac, 1), ("nlp_hess_l", args_hess, 0)):
            mine, ref = own[name], reference.get_function(name)
            assert mine.sparsity_out(out) == ref.sparsity_out(out), name
            got = mine.call(list(args))[out]
            want = ref.call([w, p] if name == "nlp_jac_g" else [w, p, sigma, lam])[out]
            scale = max(1.0, float(ca.norm_inf(want)))
            assert float(ca.norm_inf(got - want)) < 1e-11 * scale, name


def test_hessian_passed_as_lower_triangle(nh_ocp):
    fns = codegen.generated_functions(nh_ocp)
    sp = fns["nhmpc_nlp_hess_l"].sparsity_out(0)
    assert sp.is_triu()
    # IPOPT's (iRow, jCol) = CasADi's (col, row): every entry on or below the diagonal
    assert all(c <= r for r, c in zip(sp.get_col(), sp.row()))


def test_emitters():
    assert codegen.c_double(1) == "1.0"
    assert codegen.c_double(float("inf")) == "1e+20" and codegen.c_double(-float("inf")) == "-1e+20"
    assert float(codegen.c_double(0.1)) == 0.1
    assert codegen.c_int_array([1, 2]) == "{\n    1, 2\n}"


# ---- the real build (CMake), with the shipped network -------------------------------
def test_build_produces_the_files(nh_build):
    for name in ("libnhmpc.a", "libnhmpc_runtime.a", "nhmpc.pc", "nhmpc.h", "nhmpc_cdef.h", "manifest.json", "main_nhmpc.c", "CMakeLists.txt",
                 "nhmpc_functions.c", "main_nhmpc"):
        assert (nh_build / name).is_file(), name
    man = json.loads((nh_build / "manifest.json").read_text())
    assert man["settings"]["controller"] == "nh-soft" and man["ocp"]["horizon"] == 8 and man["ocp"]["tail"] == 22
    assert len(man["input_hash"]) == 64 and man["network"]["digest"] and man["generator_version"]
    for name, digest in man["files"].items():
        import hashlib

        assert hashlib.sha256((nh_build / name).read_bytes()).hexdigest() == digest, name
    header = (nh_build / "nhmpc.h").read_text()
    assert "#define NHMPC_TAIL 22" in header and "#define NHMPC_M 8" in header


def test_unchanged_input_skips_and_force_rebuilds_identically(nh_build, tmp_path):
    own = tmp_path / "nh"  # the shared build stays as it is: other test files use it meanwhile
    shutil.copytree(nh_build, own, ignore=shutil.ignore_patterns("_cffi"))
    proc = run_cli("build", "--horizon", 8, "--tail", 22, "-o", own, "--json", check=True)
    assert json.loads(proc.stdout)["skipped"] is True
    before = {p.name: p.read_bytes() for p in own.iterdir() if p.suffix in (".c", ".h", ".txt") or p.name == "manifest.json"}
    proc = run_cli("build", "--horizon", 8, "--tail", 22, "-o", own, "--force", "--json", check=True)
    assert json.loads(proc.stdout)["skipped"] is False
    for name, data in before.items():
        if name == "manifest.json":
            continue
        assert (own / name).read_bytes() == data, name


def test_a_change_of_the_generators_code_rebuilds(nh_ocp, tmp_path, monkeypatch):
    """The input hash covers nhcodegen's own Python, not only its version: the same inputs after a
    change to how the NLP is written are not a build to skip."""
    package = tmp_path / "nhcodegen"
    shutil.copytree(Path(codegen.__file__).parent, package, ignore=shutil.ignore_patterns("__pycache__"))
    before = codegen.generator_digest(package)
    with open(package / "ocp.py", "a") as f:
        f.write("# a change\n")
    assert codegen.generator_digest(package) != before
    settings = codegen.BuildSettings("nh", 8, 22, "pendulum", None)
    first = codegen.input_hash(nh_ocp, settings, nh_ocp.network)
    monkeypatch.setattr(codegen, "generator_digest", lambda: "0" * 64)
    assert codegen.input_hash(nh_ocp, settings, nh_ocp.network) != first


def test_failed_build_leaves_nothing(tmp_path, monkeypatch):
    def broken(*a, **k):
        raise NhError("C build failed (simulated)")

    monkeypatch.setattr(build_mod, "cmake_build", broken)
    settings = codegen.BuildSettings("short", 8, 0, "pendulum", None)
    with pytest.raises(NhError, match="simulated"):
        build_mod.build(settings, tmp_path / "out")
    assert list(tmp_path.iterdir()) == []


def test_relative_output_directory(tmp_path):
    proc = run_cli("build", "--controller", "short", "-o", "rel/out", "--json", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "rel" / "out" / "libnhmpc.a").is_file()


def test_unwritable_output(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    proc = run_cli("build", "--controller", "short", "-o", blocker / "sub")
    assert proc.returncode == 1 and "cannot create the output directory" in proc.stderr


def test_firmware_example_and_ctest(nh_build, nh_python_loop, tmp_path):
    """The top-level CMake builds the runtime, the generated controller and the firmware example; ctest runs them."""
    bdir = tmp_path / "cmake"
    subprocess.run(["cmake", "-S", str(REPO), "-B", str(bdir), f"-DNHMPC_BUILD_DIR={nh_build}"], check=True, capture_output=True)
    subprocess.run(["cmake", "--build", str(bdir), "--parallel", "2"], check=True, capture_output=True)
    proc = subprocess.run(["ctest", "--test-dir", str(bdir), "--output-on-failure"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout
    assert "100% tests passed" in proc.stdout
    out = subprocess.run([str(bdir / "examples" / "firmware" / "firmware_pendulum")], capture_output=True, text=True, check=True).stdout
    summary = dict(line[2:].split(" ", 1) for line in out.splitlines() if line.startswith("# "))
    assert summary["feasible"] == "1" and int(summary["steps_taken"]) == 250
    assert float(summary["final_state_inf_norm"]) < 0.01
    # the same network in the pure-Python nh controller
    py = nh_python_loop
    assert abs(float(summary["cost"]) - py["cost"]) / py["cost"] < 1e-7  # measured: equal to 1e-9


@pytest.mark.parametrize("controller,horizon,tail", [("baseline", 30, 0), ("nh", 8, 22), ("nh-nobounds", 8, 22),
                                                     ("cost", 8, 22), ("phi_gamma", 8, 22)])
def test_kkt_elimination_order_is_a_stagewise_permutation(pendulum, controller, horizon, tail):
    """The KKT pivot order covers IPOPT's augmented system once, and every multiplier row comes after a variable it couples."""
    from nhcodegen.models import controller_network
    from nhcodegen.ocp import OCP, OCPSpec

    ocp = OCP(pendulum, OCPSpec(controller, horizon, tail), network=controller_network(pendulum, controller, horizon, tail, None))
    order = ocp.kkt_elimination_order()
    equality = ocp.lbg == ocp.ubg
    n_c, n_d = int(equality.sum()), int((~equality).sum())
    assert sorted(order.tolist()) == list(range(ocp.n_w + n_c + 2 * n_d))
    position = np.empty_like(order)
    position[order] = np.arange(order.size)
    # x_0 = p (rows n_w + n_d .. + nx) is eliminated after x_0's variables, and x_0's after u_0's
    x0_rows = ocp.n_w + n_d + np.arange(pendulum.nx)
    assert position[x0_rows].min() > position[ocp.x_index[0]].max() > position[ocp.u_index[0]].max()


def test_dense_products_are_reordered_in_the_generated_code(nh_build):
    """The loop order of CasADi's dense product is rewritten (vectorisable); if CasADi's text changes, this says so."""
    text = (nh_build / "nhmpc_functions.c").read_text()
    assert codegen._DENSE_PRODUCT_CONTIGUOUS in text and codegen._DENSE_PRODUCT_STRIDED not in text


def _unbounded_velocities(problem, **changes):
    import dataclasses
    import math

    lb, ub = problem.x_lb.copy(), problem.x_ub.copy()
    lb[2:], ub[2:] = -math.inf, math.inf
    return dataclasses.replace(problem, x_lb=lb, x_ub=ub, **changes)


def test_kkt_solver_choice_falls_back_to_mumps_where_pivots_could_vanish(pendulum):
    """Unbounded states without weight would give zero pivots in the static order: those builds use MUMPS."""
    from nhcodegen.ocp import OCP, OCPSpec

    assert codegen.kkt_solver_choice(OCP(pendulum, OCPSpec("baseline", 30))) == (True, "")
    weighted = _unbounded_velocities(pendulum)
    assert codegen.kkt_solver_choice(OCP(weighted, OCPSpec("baseline", 30)))[0]
    unweighted = _unbounded_velocities(pendulum, Q=np.diag([1.0, 1.0, 0.0, 0.0]))
    own, reason = codegen.kkt_solver_choice(OCP(unweighted, OCPSpec("baseline", 30)))
    assert not own and "v, omega" in reason
    assert codegen.runtime_defaults(OCP(unweighted, OCPSpec("baseline", 30)))["linear_solver_mumps"] == 1
    assert "linear_solver_mumps" not in codegen.runtime_defaults(OCP(pendulum, OCPSpec("baseline", 30)))


def test_kkt_order_puts_unbounded_tail_rows_after_x_M(pendulum):
    """A tail row with both bounds infinite has a slack without barrier: its multiplier, then its slack, after x_M."""
    from nhcodegen.models import controller_network
    from nhcodegen.ocp import OCP, OCPSpec

    ocp = OCP(_unbounded_velocities(pendulum), OCPSpec("nh", 8, 22), network=controller_network(pendulum, "nh", 8, 22, None))
    order = ocp.kkt_elimination_order()
    position = np.empty_like(order)
    position[order] = np.arange(order.size)
    equality = ocp.lbg == ocp.ubg
    n_c, n_d = int(equality.sum()), int((~equality).sum())
    free = (ocp.lbg <= -1e19) & (ocp.ubg >= 1e19)
    rank = np.cumsum(~equality) - 1
    x_M = position[ocp.x_index[ocp.M]].max()
    for j in np.flatnonzero(free):
        slack, multiplier = ocp.n_w + rank[j], ocp.n_w + n_d + n_c + rank[j]
        assert x_M < position[multiplier] < position[slack]
    bounded = np.flatnonzero(~equality & ~free)
    assert all(position[ocp.n_w + rank[j]] < x_M for j in bounded)


FIXED_STATE_MODEL = '''
import math
import casadi as ca
from nhcodegen import Problem


def dynamics(x, u):  # a torque pendulum whose third state is a constant gain (bounds [1, 1])
    return ca.vertcat(x[1], 9.81 * ca.sin(x[0]) - 0.1 * x[1] + x[2] * u[0], 0)


def problem():
    return Problem(name="fixed_gain", state_names=("theta", "omega", "gain"), input_names=("torque",),
                   dynamics=dynamics, ts=0.05, substeps=2, Q=[1.0, 0.01, 0.0], R=[0.001],
                   x_lb=[-4 * math.pi, -8.0, 1.0], x_ub=[4 * math.pi, 8.0, 1.0], u_lb=[-4.0], u_ub=[4.0],
                   x_init=[math.pi, 0.0, 1.0], horizon=60, short_horizon=15, steps=120)
'''


def test_fixed_variables_build_on_mumps_and_match_python(tmp_path):
    """Equal bounds: IPOPT removes those variables, the stage-wise order does not apply; the build says so,
    the controller uses MUMPS (also when asked for nhcodegen's solver) and matches the Python loop."""
    from nhcodegen.bind import CController
    from nhcodegen.controllers import PythonMPC
    from nhcodegen.ocp import OCP, OCPSpec
    from nhcodegen.problem import load_problem
    from nhcodegen.simulate import run_closed_loop

    model = tmp_path / "fixed_gain.py"
    model.write_text(FIXED_STATE_MODEL)
    out = tmp_path / "b"
    proc = run_cli("build", "--problem", model, "--controller", "baseline", "--horizon", 40, "--tail", 0, "-o", out, check=True)
    assert "MUMPS" in proc.stdout and "equal bounds" in proc.stdout
    problem = load_problem(str(model))
    py = run_closed_loop(problem, PythonMPC(OCP(problem, OCPSpec("baseline", 40))), steps=60)
    for own in (False, True):
        with CController(out) as c:
            if own:
                assert c.set_option("linear_solver_mumps", 0) == 0  # the adapter still falls back: the order does not fit
            loop = run_closed_loop(problem, c, steps=60)
        assert loop.feasible == py.feasible and abs(loop.cost - py.cost) < 1e-6 * py.cost, own
