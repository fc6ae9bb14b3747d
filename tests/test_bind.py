"""The cffi binding and the C API behind it; verify and its failure path."""

import hashlib
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO, assert_solve_max_iter_cuts_the_runs_as_python_does, run_cli
from nhcodegen.bind import CController
from test_naming import IPOPT_LOOKUPS


def test_two_controllers_in_one_process(nh_build, short_build, pendulum):
    with CController(nh_build) as a, CController(short_build) as b, CController(nh_build) as a2:
        assert a.module is a2.module and a.module is not b.module
        assert (a.name, a.tail, b.name, b.tail) == ("nh-soft", 22, "short", 0)
        x = pendulum.x_init
        ua, ia = a(x)
        ub, ib = b(x)
        ua2, ia2 = a2(x)
        assert ia.success and ib.success and ia2.success
        np.testing.assert_array_equal(ua, ua2)  # independent handles, same problem, same answer
        assert ia.objective == ia2.objective and ia.objective != ib.objective  # different controllers
        states, inputs = a.predicted()
        assert states.shape == (8 + 1 + 22, 4) and inputs.shape == (8, 1)


LOAD_TWO_CONTROLLERS = """
import sys
import numpy as np
from nhcodegen.bind import CController
x = np.array(sys.argv[3:], dtype=float)
with CController(sys.argv[1]) as first, CController(sys.argv[2]) as second:
    print("solved", first(x)[1].success, second(x)[1].success)
    print("modules", first.module.__file__, second.module.__file__)
for line in open("/proc/self/maps"):
    if "libnhmpc_runtime_" in line:
        print("mapped", line.split()[-1])
"""


def test_controllers_in_one_process_share_the_runtime_ipopt_calls(nh_build, short_build, pendulum, tmp_path):
    """Two controllers of different build directories load one copy of the runtime, and IPOPT's
    timer and option-lookup calls are bound to it: the controller loaded second solves with the
    adapter's replacements too (with a copy in each module, it solved through IPOPT's own)."""
    env = {**os.environ, "LD_DEBUG": "bindings", "LD_DEBUG_OUTPUT": str(tmp_path / "ld")}
    proc = subprocess.run([sys.executable, "-c", LOAD_TWO_CONTROLLERS, str(short_build), str(nh_build),
                           *map(str, pendulum.x_init)], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "solved True True" in proc.stdout, proc.stdout
    mapped = {line.split()[1] for line in proc.stdout.splitlines() if line.startswith("mapped ")}
    assert len(mapped) == 1, mapped
    runtime = Path(mapped.pop()).name
    bindings = "".join(f.read_text(errors="replace") for f in tmp_path.glob("ld.*")).splitlines()
    for symbol in ("_ZN5Ipopt7CpuTimeEv", "_ZN5Ipopt7SysTimeEv", *IPOPT_LOOKUPS):
        bound = [line for line in bindings if f"`{symbol}'" in line and "libipopt" in line.split(" to ")[0]]
        assert bound and all(runtime in line.split(" to ")[1] for line in bound), (symbol, bound)
    # and both controllers' solves run in that copy: each module's calls of the adapter bind to it
    modules = next(line.split()[1:] for line in proc.stdout.splitlines() if line.startswith("modules "))
    for module in modules:
        calls = [line for line in bindings if "`nhmpc_ipopt_solve'" in line and module in line.split(" to ")[0]]
        assert calls and all(runtime in line.split(" to ")[1] for line in calls), (module, calls)


def test_close_is_deterministic_and_idempotent(short_build):
    c = CController(short_build)
    c.close()
    c.close()
    with pytest.raises(Exception, match="closed"):
        c(np.zeros(4))


@pytest.mark.parametrize("x0, status", [
    ([math.nan, 0, 0, 0], "invalid_x0"),
    ([0, math.inf, 0, 0], "invalid_x0"),
    ([5.0, 0, 0, 0], "x0_out_of_bounds"),
    ([0, 0, 0, -1e300], "x0_out_of_bounds"),
])
def test_invalid_x0_gives_status_and_safe_input(short_build, pendulum, x0, status):
    with CController(short_build) as c:
        u, info = c(np.array(x0, dtype=float))
        assert not info.success and info.status == status and info.iterations == 0
        np.testing.assert_array_equal(u, [0.0])  # no plan yet: zero
        # after a successful solve the safe input is the next stage of the plan
        u_ok, ok = c(pendulum.x_init)
        assert ok.success
        plan = c.predicted()[1]
        u_safe, info = c(np.array(x0, dtype=float))
        assert info.status == status
        np.testing.assert_allclose(u_safe, np.clip(plan[1], -80, 80))
        u_safe2, _ = c(np.array(x0, dtype=float))
        np.testing.assert_allclose(u_safe2, np.clip(plan[2], -80, 80))


def test_status_passthrough_max_iter(short_build, pendulum):
    with CController(short_build) as c:
        assert c.set_option("max_iter", 2) == 0
        u, info = c(pendulum.x_init)
        assert info.status == "max_iter" and not info.success
        assert np.isfinite(u).all() and abs(u[0]) <= 80
        assert c.last_status() == (3, -1)  # NHMPC_MAX_ITER, IPOPT Maximum_Iterations_Exceeded


@pytest.mark.parametrize("name, value", [("max_iter", -1), ("max_iter", 2.5), ("tol", 0.0), ("tol", math.nan),
                                         ("no_such_option", 1.0), ("warm_start", 2), ("max_cpu_time", -1.0),
                                         ("linear_solver_mumps", 4.78e-299), ("bound_frac", 0.6)])
def test_invalid_options_rejected(short_build, name, value):
    with CController(short_build) as c:
        assert c.set_option(name, value) == 23  # NHMPC_INVALID_OPTION


def _edge_values(option):
    """Values on and around the edges of an option's range, and a few inside and far outside."""
    lo, hi = option.low, option.high
    values = [lo, hi, np.nextafter(lo, -math.inf), np.nextafter(hi, math.inf), (lo + hi) / 2, lo + 0.5,
              5e-324, -5e-324, 4.78e-299, 1.0, 0.5, 2.0, 1e-9, 1e30, -1.0, math.inf, -math.inf, math.nan]
    if option.integer:
        values += [lo + 1, hi - 1, lo + 0.25]
    return values


def test_every_option_follows_the_table(short_build):
    """The C dispatch accepts exactly what nhcodegen.options says, option by option and edge by edge."""
    from nhcodegen.options import for_controller

    with CController(short_build) as c:
        for option in for_controller(tail_rows=False):
            outcomes = set()
            for value in _edge_values(option):
                status = c.set_option(option.name, float(value))
                assert status == (0 if option.accepts(value) else 23), (option.name, value, status)
                outcomes.add(status)
            assert outcomes == {0, 23}, (option.name, outcomes)  # both sides of the range were tried
            assert c.set_option(option.name.upper(), 1.0) == 23
    with CController(short_build) as c:  # a fresh handle: the runtime defaults of the manifest are the table's
        for name, value in c.manifest["ocp"]["runtime_defaults"].items():
            assert c.set_option(name, value) == 0


def test_dual_warm_start_same_loop_fewer_iterations(short_build, pendulum):
    from nhcodegen.simulate import run_closed_loop

    with CController(short_build) as c:
        dual = run_closed_loop(pendulum, c, steps=60)  # the default
        assert c.set_option("warm_start", 0) == 0
        primal = run_closed_loop(pendulum, c, steps=60)
    assert primal.feasible and dual.feasible
    assert abs(primal.cost - dual.cost) / primal.cost < 1e-6
    assert dual.iterations.sum() < primal.iterations.sum()


def test_simulate_backend_c_matches_python(nh_build, nh_python_loop):
    c = json.loads(run_cli("simulate", "--backend", "c", "--build", nh_build, "--json", check=True).stdout)
    py = nh_python_loop
    assert c["backend"] == "c" and c["controller"] == "nh-soft" and c["feasible"]
    assert c["steps_taken"] == py["steps_taken"] == 250
    assert abs(c["cost"] - py["cost"]) / py["cost"] < 1e-7  # measured: 1.4e-9 (C as built vs the Python primal warm start)


def test_verify_passes_on_default_build(nh_build):
    proc = run_cli("verify", nh_build, "--json", check=True)
    r = json.loads(proc.stdout)
    for key in ("passed", "steps", "max_u0_diff", "max_objective_rel_diff", "max_state_diff_closed_loop", "cost_c",
                "cost_python", "iterations_equal_fraction"):
        assert key in r
    assert r["passed"] and r["steps"] == 250 and r["same_status_every_step"]
    assert r["max_u0_diff"] < 1e-6 and r["max_objective_rel_diff"] < 1e-8
    assert abs(r["cost_c"] - r["cost_python"]) / r["cost_python"] < 1e-4


def _sha256(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_verify_catches_a_perturbed_build(short_build, tmp_path):
    """Change one weight in the generated objective, recompile, and record the new files in the
    manifest (a consistent build of wrong code, as a code-generator bug would make): verify must
    fail on the numbers (exit 3)."""
    bad = tmp_path / "perturbed"
    shutil.copytree(short_build, bad, ignore=shutil.ignore_patterns("_cffi"))
    src = bad / "nhmpc_functions.c"
    text = src.read_text()
    assert "1.0000000000000001e-05" in text  # R = 1e-5 appears as a literal
    src.write_text(text.replace("1.0000000000000001e-05", "2.0000000000000001e-05"))
    cm = tmp_path / "cm"
    subprocess.run(["cmake", "-S", str(bad), "-B", str(cm)], check=True, capture_output=True)
    subprocess.run(["cmake", "--build", str(cm)], check=True, capture_output=True)
    shutil.copy2(cm / "libnhmpc.a", bad / "libnhmpc.a")
    man = json.loads((bad / "manifest.json").read_text())
    man["files"]["nhmpc_functions.c"] = _sha256(src)
    man["artifact_digests"]["libnhmpc.a"] = _sha256(bad / "libnhmpc.a")
    (bad / "manifest.json").write_text(json.dumps(man))
    proc = run_cli("verify", bad, "--steps", 40)
    assert proc.returncode == 3, proc.stdout + proc.stderr
    assert "FAILED" in proc.stdout and "max_objective_rel_diff" in proc.stdout


def _empty_library(d):
    (d / "libnhmpc.a").write_bytes(b"")


def _edit_manifest(change):
    def edit(d):
        man = json.loads((d / "manifest.json").read_text())
        man = change(man)
        (d / "manifest.json").write_text(json.dumps(man))
    return edit


def _drop(key):
    def change(man):
        del man[key]
        return man
    return change


def _set_ocp(key, value):
    def change(man):
        man["ocp"][key] = value
        return man
    return change


def _file_entry(name):
    def change(man):
        man["files"][name] = "0" * 64
        return man
    return change


@pytest.mark.parametrize("mutate, fragment", [
    (_empty_library, "libnhmpc.a differs from what the manifest records"),
    (lambda d: (d / "nhmpc.h").unlink(), "nhmpc.h is missing"),
    (lambda d: (d / "nhmpc.c").write_text("/* edited */"), "nhmpc.c differs"),
    (_edit_manifest(lambda man: [man]), "is not an nhcodegen manifest"),
    (_edit_manifest(_drop("input_hash")), "no valid 'input_hash'"),
    (_edit_manifest(_file_entry("../nhmpc.c")), "invalid file name"),
    (_edit_manifest(_set_ocp("kkt_solver", "ma57")), "unknown KKT solver 'ma57'"),
    (_edit_manifest(_set_ocp("horizon", 30)), "the manifest says (30, 44, 36)"),
], ids=["empty library", "missing header", "edited source", "manifest is a list", "no input hash",
        "path in a file name", "bogus kkt solver", "horizon of another controller"])
def test_a_build_that_is_not_what_its_manifest_says_is_refused(short_build, tmp_path, mutate, fragment):
    """verify (and everything that loads a C controller) checks the build against its manifest first:
    one line, exit 1, and a cached cffi module of the intact build cannot stand in for it."""
    assert run_cli("verify", short_build, "--steps", 2).returncode == 0  # the intact build's module is cached
    bad = tmp_path / "bad"
    shutil.copytree(short_build, bad)  # with its _cffi cache
    mutate(bad)
    proc = run_cli("verify", bad, "--steps", 2)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 1 and len(lines) == 1 and fragment in lines[0], proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr


def test_unwritable_module_cache_falls_back_to_the_user_cache(short_build, tmp_path, monkeypatch):
    """The cffi module goes to the user cache when BUILD/_cffi cannot be made (a read-only build
    directory; here, as the suite may run as root, a file in the way)."""
    ro = tmp_path / "ro"
    shutil.copytree(short_build, ro, ignore=shutil.ignore_patterns("_cffi"))
    (ro / "_cffi").write_text("in the way")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    proc = run_cli("simulate", "--backend", "c", "--build", ro, "--steps", 3, "--json")
    assert proc.returncode == 0, proc.stderr
    assert (ro / "_cffi").read_text() == "in the way"
    assert list((tmp_path / "cache" / "nhcodegen" / "cffi").glob("_nhmpc_*.so"))


def test_stray_ipopt_opt_in_the_working_directory_is_ignored(short_build, tmp_path):
    """Neither backend reads ipopt.opt from where it runs: no option nhcodegen did not set applies."""
    (tmp_path / "ipopt.opt").write_text("output_file leaked.txt\nprint_level 5\nmax_iter 1\n")
    for args in (("--backend", "c", "--build", short_build), ("--controller", "short", "--horizon", 8)):
        proc = run_cli("simulate", *args, "--steps", 3, "--json", cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
        s = json.loads(proc.stdout)  # nothing but the JSON on stdout
        assert s["steps_taken"] == 3 and s["feasible"] and s["iterations"]["max"] > 1, s
        assert proc.stderr.strip() == "" and not (tmp_path / "leaked.txt").exists()


def _loop(problem, c, steps):
    from nhcodegen.bench import interleaved

    return interleaved(problem, {"c": c}, steps)["c"]


def test_lazy_tail_bounds_same_closed_loop(nh_hard_build):
    """Lazy tail bounds (the default) against the rows in every solve: the same closed loop where the
    bounds never bind (the swing-up)."""
    from nhcodegen.problem import load_problem

    problem, steps = load_problem("pendulum"), 60
    with CController(nh_hard_build) as lazy, CController(nh_hard_build) as rows:
        assert rows.set_lazy_tail_rows(False) == 0
        a, b = _loop(problem, lazy, steps), _loop(problem, rows, steps)
    assert a["feasible"] and b["feasible"] and a["steps"] == b["steps"] == steps
    assert abs(a["cost"] - b["cost"]) <= 1e-6 * b["cost"], (a["cost"], b["cost"])


def test_lazy_tail_bounds_fall_back_to_the_rows_where_they_bind(tmp_path):
    """On a track of |p| <= 1.2 the predicted tails leave the box: every plan a lazy solve accepts
    keeps its tail in the box, and at some steps on its bound (the fallback to the rows acted). The
    loop with the rows in every solve holds the bounds too, but it may follow another local solution
    (with the shipped network its tails stay on the bound for the 60 steps, J 476 against 105)."""
    from conftest import narrow_track
    from nhcodegen.problem import load_problem

    model, network = narrow_track(tmp_path)
    build_dir = tmp_path / "nh_narrow"
    run_cli("build", "--problem", model, "--controller", "nh", "--horizon", 8, "--tail", 22, "--model", network,
            "-o", build_dir, check=True)
    problem = load_problem(str(model))
    plant, tol = problem.step_function(), 1e-6 * np.maximum(1.0, np.abs(problem.x_ub))
    for lazy in (True, False):
        with CController(build_dir) as c:
            assert c.set_lazy_tail_rows(lazy) == 0
            M, x, on_bound = c.api.const("M"), problem.x_init, 0
            for _ in range(60):
                u, info = c(x)
                assert info.success, (lazy, info.status)
                tail = c.predicted()[0][M + 1:]
                assert np.all(tail >= problem.x_lb - tol) and np.all(tail <= problem.x_ub + tol), lazy
                on_bound += bool(np.any(np.abs(tail[:, 0]) >= problem.x_ub[0] - tol[0]))
                x = np.asarray(plant(x, u)).reshape(-1)
        assert on_bound > 0, lazy


def test_lazy_tail_bounds_only_with_tail_rows(short_build):
    with CController(short_build) as c:
        # not an option of a controller without tail rows (its table has no such row)
        assert c.set_option("lazy_tail_rows", 1) == 23 and c.set_option("lazy_tail_rows", 0) == 23
        assert "lazy_tail_rows" not in {o["name"] for o in c.manifest["ocp"]["runtime_options"]}


def test_warm_start_extend_same_loop(short_build, pendulum):
    """warm_start_extend 1 (the last stage of the warm start stepped by the model) starts elsewhere
    and reaches the same solutions."""
    from nhcodegen.simulate import run_closed_loop

    with CController(short_build) as c:
        repeated = run_closed_loop(pendulum, c, steps=40)
        assert c.set_option("warm_start_extend", 1) == 0
        stepped = run_closed_loop(pendulum, c, steps=40)
    assert repeated.feasible and stepped.feasible
    assert abs(repeated.cost - stepped.cost) / repeated.cost < 1e-6
    assert not np.array_equal(repeated.iterations, stepped.iterations)


def test_network_hessian_gauss_newton_same_solution(nh_build, pendulum):
    """network_hessian 0 leaves the network's curvature out: other iterates, the same KKT point."""
    with CController(nh_build) as exact, CController(nh_build) as gn:
        assert gn.set_option("network_hessian", 0) == 0
        # near upright, where both converge from the cold start within max_iter: from
        # (0, 0.1, 0.05, 0) Gauss-Newton creeps with the shipped network (574 iterations, exact 7)
        x = np.array([0.1, 0.1, 0.0, 0.0])
        u_exact, i_exact = exact(x)
        u_gn, i_gn = gn(x)
    assert i_exact.success and i_gn.success
    np.testing.assert_allclose(u_gn, u_exact, rtol=1e-5, atol=1e-6)
    assert i_gn.iterations != i_exact.iterations


def test_reset_leaves_nothing_of_the_run_before(nh_build, pendulum):
    from conftest import assert_reset_is_a_new_handle

    assert_reset_is_a_new_handle(nh_build, pendulum)


def test_options_changed_between_solves_act_on_the_next_solve(nh_build, pendulum):
    """The adapter remembers IPOPT's option lookups across solves: an option changed after solves
    must act on the next one, as on a new handle given the option before its first solve."""
    from nhcodegen.simulate import run_closed_loop

    changed = {"tol": 1e-5, "warm_start_bound_push": 1e-4, "mu_init": 0.02}
    with CController(nh_build) as fresh:
        for name, value in changed.items():
            assert fresh.set_option(name, value) == 0
        alone = run_closed_loop(pendulum, fresh, steps=40)
    with CController(nh_build) as used:
        default = run_closed_loop(pendulum, used, steps=40)
        for name, value in changed.items():
            assert used.set_option(name, value) == 0
        again = run_closed_loop(pendulum, used, steps=40)
        assert used.set_option("max_iter", 2) == 0
        used.reset()
        _, cut = used(pendulum.x_init)
        assert cut.status == "max_iter" and cut.iterations == 2
        assert used.set_option("max_iter", 100) == 0
        _, whole = used(pendulum.x_init)
        assert whole.success and whole.iterations > 2
    assert alone.iterations.sum() > 0 and not np.array_equal(alone.iterations, default.iterations)
    np.testing.assert_array_equal(again.states, alone.states)
    np.testing.assert_array_equal(again.iterations, alone.iterations)


def test_remembered_option_lookups_change_no_iterate(nh_build, tmp_path):
    """The same closed loop, bit for bit, with IPOPT's option lookups answered by IPOPT itself
    (the adapter compiled with -DNHMPC_KEEP_IPOPT_OPTION_LOOKUPS) and from the handle's memo."""
    include = subprocess.run(["pkg-config", "--cflags", "ipopt"], capture_output=True, text=True, check=True).stdout.split()
    objects = []
    for source, compiler, flags in (("nhmpc_ipopt.cpp", "g++", ["-std=c++11", "-DNHMPC_KEEP_IPOPT_OPTION_LOOKUPS"]),
                                    ("nhmpc_runtime.c", "gcc", ["-std=c99"]), ("nhmpc_kkt.c", "gcc", ["-std=c99"])):
        obj = tmp_path / (source + ".o")
        subprocess.run([compiler, *flags, "-O2", "-c", *include, "-I", str(nh_build), str(nh_build / source), "-o", str(obj)],
                       check=True)
        objects.append(str(obj))
    exe = tmp_path / "main_ipopt_lookups"
    subprocess.run(["gcc", "-std=c99", "-O2", "-I", str(nh_build), str(nh_build / "main_nhmpc.c"), str(nh_build / "libnhmpc.a"),
                    *objects, "-lipopt", "-lstdc++", "-lm", "-ldl", "-o", str(exe)], check=True)

    def loop(program):
        out = subprocess.run([str(program), "120"], capture_output=True, text=True, check=True, timeout=300).stdout
        rows = [line.split(",") for line in out.splitlines() if line and line[0].isdigit()]
        return [row[:3] + row[4:] for row in rows]  # all but the solve time

    ipopt, remembered = loop(exe), loop(nh_build / "main_nhmpc")
    assert len(ipopt) == 120 and sum(int(row[2]) for row in ipopt) > 120
    assert remembered == ipopt


@pytest.mark.parametrize("lazy", [None, True, False])
def test_plan_tail_is_the_network_at_the_plans_x_M(nh_build, nh_hard_build, pendulum, lazy):
    """get_trajectory's tail is the network at the plan's x_M (the MLP kernel's last evaluation,
    or a new one): with soft tail bounds (the default, None), and with the hard ones, lazy (the
    relaxed solve's point) and as rows in every solve."""
    from nhcodegen.network import load_network

    build = nh_build if lazy is None else nh_hard_build
    net = load_network(build / "network.npz")
    with CController(build) as c:
        assert lazy is None or c.set_lazy_tail_rows(lazy) == 0
        M = c.api.const("M")
        x = np.asarray(pendulum.x_init, dtype=float)
        for _ in range(30):
            u, info = c(x)
            assert info.success
            xs, _ = c.predicted()
            np.testing.assert_allclose(xs[M + 1:].ravel(), net(xs[M]), rtol=1e-12, atol=1e-12)
            x = np.asarray(pendulum.step_function()(x, u)).ravel()


RESEED_SEED = 0  # the robustness starts of seed 0 (the test finds among them one where a re-seed keeps a lower minimum)
INVALID_OPTION = 23  # NHMPC_INVALID_OPTION


def _records(c, plant, x0, steps):
    """(state, input, SolveInfo) of each step of a closed loop from x0 under the C controller."""
    c.reset()
    x, out = np.asarray(x0, dtype=float), []
    for _ in range(steps):
        u, info = c(x)
        out.append((x, u, info))
        x = np.asarray(plant(x, u, None), dtype=float)
    return out


def test_reseed_keeps_a_lower_minimum_where_the_objective_rose_as_python_does(nh_build, pendulum):
    """A warm solve whose objective rose by more than reseed_rise over the previous one's also
    solves from the cold starting points, and a fresh plan lower by more than reseed_rise replaces
    the warm one: before the first step where that changes the loop, exactly the steps whose
    objective rose ran more IPOPT iterations; at that step the warm solve alone had risen and the
    plan kept is lower by more than the margin; verify's Python twin of the build makes the same
    solves along the loop (objective, and the same runs: iterations, re-seeded steps included)."""
    from nhcodegen.robustness import initial_states
    from nhcodegen.verify import python_twin

    print(f"seed {RESEED_SEED}")
    plant, steps = pendulum.plant(), 40
    with CController(nh_build) as c:
        defaults = c.manifest["ocp"]["runtime_defaults"]
        assert defaults["reseed_starts"] == 2 and defaults["reseed_rise"] == 0.03
        rise = defaults["reseed_rise"]
        for name, bad in (("reseed_starts", 5), ("reseed_starts", 1.5), ("reseed_rise", -1e-3)):
            assert c.set_option(name, bad) == INVALID_OPTION, (name, bad)
        found = None
        for start, x0 in enumerate(initial_states(pendulum, 20, RESEED_SEED)):
            reseeded = _records(c, plant, x0, steps)
            assert c.set_option("reseed_starts", 0) == 0
            warm_only = _records(c, plant, x0, steps)
            assert c.set_option("reseed_starts", defaults["reseed_starts"]) == 0
            k = next((t for t in range(steps) if not np.allclose(reseeded[t][1], warm_only[t][1], atol=1e-6)), None)
            if k is not None:
                found = (start, k, reseeded, warm_only)
                break
        manifest = c.manifest
    assert found is not None, "no start of the first 20 where a re-seed changes the first 40 steps"
    start, k, reseeded, warm_only = found
    rose = [t > 0 and warm_only[t][2].objective > warm_only[t - 1][2].objective + rise for t in range(k + 1)]
    print(f"start {start}: the re-seed first changes step {k}; the objective rose at steps {[t for t in range(k) if rose[t]]}")
    for t in range(k):  # the gate: more runs exactly where the objective rose
        assert (reseeded[t][2].iterations > warm_only[t][2].iterations) == rose[t], t
    assert k > 0 and rose[k]  # a first solve has no plan to re-seed
    before, alone, kept = reseeded[k - 1][2], warm_only[k][2], reseeded[k][2]
    assert before.success and alone.success and kept.success
    assert kept.objective < alone.objective - rise and kept.iterations > alone.iterations

    _, py = python_twin(nh_build, manifest)
    assert py.reseed_starts == defaults["reseed_starts"] and py.reseed_rise == rise
    for t, (x, u, info) in enumerate(reseeded[: k + 5]):
        u_py, info_py = py(x)
        assert info_py.success and info_py.objective == pytest.approx(info.objective, rel=1e-6), t
        # the same runs: a re-seed's fresh run takes 20 or more iterations, while the plans of two KKT
        # solvers part at IPOPT's tolerance (after a re-seeded step the objective by 2.6e-8 relative, u
        # by 4.5e-4 next to its bound of 80) and the next warm solve by a few iterations (measured: 4)
        assert abs(info_py.iterations - info.iterations) <= 6, t
        np.testing.assert_allclose(u_py, u, atol=1e-3)


COLD_SEED = 0  # the robustness starts of seed 0 (the test finds among them one where the solve from x0 ends in a worse minimum)


def test_cold_starts_keep_the_lowest_objective_as_python_does(nh_build, pendulum):
    """cold_starts 4: the first solve tries the rolled-out starting points too and keeps the
    solution of lowest objective, the one the Python twin keeps from the same points; from a
    start where the solve from x0 ends in a worse local minimum, that is a lower objective (the
    first such start of the seed's first 40: which starts those are depends on the network)."""
    from nhcodegen.controllers import PythonMPC
    from nhcodegen.models import controller_network
    from nhcodegen.ocp import OCP, OCPSpec
    from nhcodegen.robustness import initial_states

    print(f"seed {COLD_SEED}")
    ocp = OCP(pendulum, OCPSpec("nh-soft", 8, 22), controller_network(pendulum, "nh-soft", 8, 22, None))
    with CController(nh_build) as c:
        assert c.manifest["ocp"]["runtime_defaults"]["cold_starts"] == 1
        assert c.set_option("cold_starts", 0) == 23 and c.set_option("cold_starts", 5) == 23
        starts = initial_states(pendulum, 100, COLD_SEED)

        def first_solve(x0, n):
            c.reset()
            assert c.set_option("cold_starts", n) == 0
            return c(x0)

        worse = next((k for k in range(40) if first_solve(starts[k], 4)[1].objective
                      < first_solve(starts[k], 1)[1].objective - 1.0), None)
        assert worse is not None, "no start of the first 40 where the rolled-out points find a lower minimum"
        print(f"start {worse}: the solve from x0 alone ends in a worse local minimum")
        # 5 and 32: starts where each start must run on a handle that forgot the one before
        for start in sorted({5, 32, worse}):
            x0 = starts[start]
            first = {}
            for n in (1, 4):
                c.reset()
                assert c.set_option("cold_starts", n) == 0
                first[n] = c(x0)
                assert first[n][1].success
            py = PythonMPC(ocp, cold_starts=4)
            each = [py.solve(x0, ocp.cold_guess(x0, g))[1] for g in range(4)]
            assert all(i.success for i in each)
            u_py, info_py = py(x0)
            assert info_py.objective == min(i.objective for i in each)
            assert info_py.iterations == sum(i.iterations for i in each)
            u4, info4 = first[4]
            assert info4.objective == pytest.approx(info_py.objective, rel=1e-8), start
            assert np.allclose(u4, u_py, atol=1e-6), start
            assert info4.objective <= first[1][1].objective and info4.iterations > first[1][1].iterations
            if start == worse:  # and the Python twin finds the worse minimum from x0 alone too
                assert first[1][1].objective == pytest.approx(each[0].objective, rel=1e-8)
                assert min(i.objective for i in each[1:]) < each[0].objective - 1.0


def test_solve_max_iter_bounds_the_runs_of_a_solve_as_python_does(nh_build, pendulum):
    """solve_max_iter bounds the IPOPT iterations of one solve over all its runs, in C and in the
    Python twin alike (the pendulum nh-soft from a robustness start; the quadrotor with parameters
    in test_parameters.py)."""
    from nhcodegen.controllers import PythonMPC
    from nhcodegen.models import controller_network
    from nhcodegen.ocp import OCP, OCPSpec
    from nhcodegen.robustness import initial_states

    print(f"seed {COLD_SEED}")
    ocp = OCP(pendulum, OCPSpec("nh-soft", 8, 22), controller_network(pendulum, "nh-soft", 8, 22, None))
    with CController(nh_build) as c:
        assert c.manifest["ocp"]["runtime_defaults"]["solve_max_iter"] == 150
        assert_solve_max_iter_cuts_the_runs_as_python_does(
            c, lambda **o: PythonMPC(ocp, warm_start="primal-dual", **o), initial_states(pendulum, 100, COLD_SEED)[5])


@pytest.mark.parametrize("build", ["nh_build", "nh_hard_build"])
def test_solve_max_iter_holds_over_warm_runs_and_re_seeds_and_leaves_no_cap_behind(build, pendulum, request):
    """A loop that re-seeds (seed 0, start 0), with solve_max_iter below max_iter: every solve,
    warm run and re-seed (and, for nh, its lazy tail rows' two solves) together, within the bound,
    where without it solves run past it; then the bound back at its default and a reset give the
    loop of a new handle, bit for bit (no run's cap is left in IPOPT)."""
    from nhcodegen.robustness import initial_states
    from nhcodegen.simulate import run_closed_loop

    build_dir, bound = request.getfixturevalue(build), 25
    print(f"seed {COLD_SEED}")
    x0 = initial_states(pendulum, 1, COLD_SEED)[0]

    def loop(c):
        return run_closed_loop(pendulum, c, steps=20, x_init=x0, stop_on_failure=False)

    with CController(build_dir) as fresh:
        free = loop(fresh)
    assert free.iterations.max() > bound
    with CController(build_dir) as c:
        assert c.set_option("solve_max_iter", bound) == 0
        bounded = loop(c)
        assert bounded.iterations.max() <= bound and (bounded.iterations == bound).any()
        assert c.set_option("solve_max_iter", c.manifest["ocp"]["runtime_defaults"]["solve_max_iter"]) == 0
        again = loop(c)
    np.testing.assert_array_equal(again.states, free.states)
    np.testing.assert_array_equal(again.iterations, free.iterations)
