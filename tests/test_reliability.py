"""Reliability of the generated C controller under hostile input (tests/fuzz/).

(a) libFuzzer + ASan + UBSan over the public API (tests/fuzz/fuzz_nhmpc.c): the committed
    regression corpus is replayed, then FUZZ_RUNS executions from the fixed FUZZ_SEED (the
    same inputs on every run and any load: tests/fuzz/run_fuzz.sh --seed); 0 crashes.
    Open-ended fuzzing (time-boxed, its own seed) is the script alone: tests/fuzz/README.md.
(b) The firmware example's 250-step swing-up built with -fsanitize=address,undefined runs
    clean (no ASan/UBSan/LSan report) and swings up (exit code 0).
(c) valgrind memcheck over a reduced leak_driver run (100 solves, 10 init/free cycles):
    0 bytes definitely and indirectly lost.

The controller kind does not matter for (a) and (c): they use the fast short M = 8 build.
(b) needs the swing-up, so it uses the default neural-horizon build (conftest nh_build).
"""
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from conftest import REPO

FUZZ = REPO / "tests" / "fuzz"


FUZZ_SEED = 20261215
FUZZ_RUNS = 120


def _run(cmd, timeout, env=None):
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})
    return proc, proc.stdout + proc.stderr


def _figure(text, key):
    """The value after 'key ' at the start of a line of a script's summary."""
    m = re.search(rf"^{re.escape(key)} (\S+)", text, re.M)
    assert m, f"no '{key}' line in:\n{text}"
    return m.group(1)


def _have_libfuzzer():
    if shutil.which("clang") is None:
        return False
    proc = subprocess.run(["clang", "-print-file-name=libclang_rt.fuzzer-x86_64.a"], capture_output=True, text=True)
    return proc.returncode == 0 and Path(proc.stdout.strip()).is_file()


@pytest.mark.slow
def test_fuzz_api_and_replay_corpus(short_build, tmp_path):
    if not _have_libfuzzer():
        pytest.skip("clang with libFuzzer not installed (scripts/setup.sh installs clang libclang-rt-14-dev)")
    corpus = sorted(p for p in (FUZZ / "corpus").iterdir() if p.is_file())
    assert 10 <= len(corpus) <= 60, "the regression corpus is a few dozen small files"
    assert sum(p.stat().st_size for p in corpus) < 200_000
    print(f"fuzz seed {FUZZ_SEED}, {FUZZ_RUNS} executions (rerun: tests/fuzz/run_fuzz.sh BUILD --seed {FUZZ_SEED} "
          f"--runs {FUZZ_RUNS})")
    proc, out = _run(["bash", FUZZ / "run_fuzz.sh", short_build, "--seed", FUZZ_SEED, "--runs", FUZZ_RUNS,
                      tmp_path / "corpus"], timeout=600, env={"FUZZ_OUT": str(tmp_path / "out")})
    assert proc.returncode == 0, out
    assert int(_figure(out, "replayed")) == len(corpus)
    assert int(_figure(out, "crashes")) == 0, out
    assert int(_figure(out, "seed")) == FUZZ_SEED, out
    assert int(_figure(out, "executions")) == FUZZ_RUNS, out
    assert not list((tmp_path / "out" / "artifacts").iterdir()), out


@pytest.mark.slow
def test_asan_ubsan_firmware_swing_up(nh_build, tmp_path):
    proc, out = _run(["bash", FUZZ / "run_sanitizers.sh", nh_build], timeout=240,
                     env={"SAN_OUT": str(tmp_path / "san")})
    assert int(_figure(out, "sanitizer_reports")) == 0, out
    assert int(_figure(out, "exit_code")) == 0, out
    assert proc.returncode == 0, out
    csv = (tmp_path / "san" / "firmware.csv").read_text()
    assert "# feasible 1" in csv and "# steps_taken 250" in csv, csv[-600:]


@pytest.mark.slow
def test_valgrind_no_definite_or_indirect_leaks(short_build, tmp_path):
    if shutil.which("valgrind") is None:
        pytest.skip("valgrind not installed (scripts/setup.sh installs it)")
    proc, out = _run(["bash", FUZZ / "run_valgrind.sh", short_build, 100, 10], timeout=600,
                     env={"VG_OUT": str(tmp_path / "vg")})
    assert proc.returncode == 0, out
    assert _figure(out, "definitely_lost") == "0", out
    assert _figure(out, "indirectly_lost") == "0", out
    assert _figure(out, "error_summary") == "0", out
    assert _figure(out, "violations") == "0", out
    assert _figure(out, "solves") == "100" and _figure(out, "cycles") == "10", out


@pytest.mark.parametrize("side", ["lower", "upper"])
def test_x0_just_outside_the_box_is_projected_not_failed(short_build, side):
    """x0 outside a bound by less than the tolerance is solved as its projection onto the box
    widened by half of IPOPT's bound relaxation (C and Python alike); beyond the tolerance it
    is refused without a solve. Before the
    projection, 2.5e-8 past the bound ended max_iter and 1e-7 .. 1.9e-6 ended infeasible."""
    import numpy as np

    from nhcodegen.bind import CController
    from nhcodegen.controllers import make_python_controller
    from nhcodegen.ocp import X0_BOUND_TOL, project_x0
    from nhcodegen.problem import load_problem

    problem = load_problem("pendulum")
    bound = problem.x_lb[0] if side == "lower" else problem.x_ub[0]
    sign = -1.0 if side == "lower" else 1.0
    tol = X0_BOUND_TOL * max(1.0, abs(bound))
    with CController(short_build) as c:
        for excess in (2.5e-8, 1e-7, 0.95 * tol, 1.05 * tol):
            x = np.array(problem.x_init, dtype=float)
            x[0] = bound + sign * excess
            projected = project_x0(problem, x)
            assert abs(projected[0] - bound) <= 1e-8 * max(1.0, abs(bound))
            py, _ = make_python_controller(problem, "short", 8, 0, None)
            ref, _ = make_python_controller(problem, "short", 8, 0, None)
            c.reset()
            u_c, info_c = c(x)
            u_py, info_py = py(x)
            if excess > tol:
                assert info_c.status == "x0_out_of_bounds" and info_py.status == "X0_Out_Of_Bounds", (info_c, info_py)
                continue
            u_ref, _ = ref(projected)
            assert info_c.success and info_py.success, (excess, info_c, info_py)
            assert np.allclose(u_c, u_ref, atol=1e-8) and np.allclose(u_py, u_ref, atol=1e-12), (excess, u_c, u_py, u_ref)
