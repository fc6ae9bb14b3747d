"""`nhcodegen build --name NAME`: every generated symbol, macro, file and target carries NAME."""

import json
import os
import re
import subprocess

import pytest

from conftest import run_cli

RUNTIME_SYMBOL = re.compile(r"^nhmpc_(ipopt|kkt|mlp|status|wall_time|clip|all_finite)")


def _defined_c_symbols(archive):
    out = subprocess.run(["nm", "-g", "--defined-only", str(archive)], capture_output=True, text=True, check=True).stdout
    return {line.split()[-1] for line in out.splitlines() if len(line.split()) == 3 and not line.split()[-1].startswith("_Z")}


@pytest.fixture(scope="module")
def named_build(tmp_path_factory):
    out = tmp_path_factory.mktemp("named") / "ctl"
    run_cli("build", "--name", "swing", "--controller", "short", "--horizon", 8, "-o", out, check=True)
    return out


def test_named_build_files_symbols_and_manifest(named_build):
    for f in ("swing.h", "swing.c", "swing_cdef.h", "swing_functions.c", "swing_functions.h", "libswing.a",
              "main_swing", "main_swing.c", "swing.pc"):
        assert (named_build / f).is_file(), f
    assert not list(named_build.glob("nhmpc.*")) and not (named_build / "libnhmpc.a").exists()
    manifest = json.loads((named_build / "manifest.json").read_text())
    assert manifest["name"] == "swing" and manifest["settings"]["name"] == "swing"
    header = (named_build / "swing.h").read_text()
    assert "#define SWING_NX 4" in header and "int swing_solve(swing_solver *s" in header
    assert "#define NHMPC_" not in header and "nhmpc_solve" not in header
    # every exported C symbol is the controller's own or the shared runtime's
    foreign = {s for s in _defined_c_symbols(named_build / "libswing.a")
               if not s.startswith("swing_") and not RUNTIME_SYMBOL.match(s) and not s.startswith("DW.ref")}
    assert not foreign, sorted(foreign)
    assert any(s.startswith("swing_functions_") for s in _defined_c_symbols(named_build / "libswing.a"))  # CasADi's prefix
    assert "Name: swing" in (named_build / "swing.pc").read_text()
    proc = subprocess.run([str(named_build / "main_swing"), "20"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "# feasible 1" in proc.stdout, proc.stdout[-400:] + proc.stderr


@pytest.mark.parametrize("bad", ["Bad", "1x", "a-b", "nhmpc_runtime", ""])
def test_bad_name_is_one_line_error(tmp_path, bad):
    out = tmp_path / "x"
    proc = run_cli("build", "--name", bad, "--controller", "short", "--horizon", 8, "-o", out)
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "--name" in lines[0], proc.stderr
    assert not out.exists() and not list(tmp_path.iterdir())


def test_named_build_loads_in_python_and_verifies(named_build, short_build):
    """The binding reaches a named build's C functions through its name: the same controller as
    the default-named build of the same settings, step for step; verify passes on it."""
    import numpy as np

    from nhcodegen.bind import CController

    x = np.array([0.0, np.pi, 0.0, 0.0])
    with CController(named_build) as named, CController(short_build) as default:
        assert named.api.name == "swing" and default.api.name == "nhmpc"
        for _ in range(5):
            (u1, i1), (u2, i2) = named(x), default(x)
            assert i1.success and i1.status == i2.status and i1.iterations == i2.iterations
            assert np.array_equal(u1, u2)
            x = x + 0.01 * np.array([0.0, -1.0, 0.0, 0.0])
        assert np.array_equal(named.predicted()[0], default.predicted()[0])
        assert named.set_option("max_iter", 50) == 0 and named.set_option("no_such_option", 1) != 0
    proc = run_cli("verify", named_build, "--steps", 40)
    assert proc.returncode == 0, proc.stdout[-800:] + proc.stderr


IPOPT_LOOKUPS = tuple(f"_ZNK5Ipopt11OptionsList{name}ERKNSt7__cxx1112basic_stringIcSt11char_traitsIcESaIcEEE{args}"
                      for name, args in (("14GetStringValue", "RS6_S8_"), ("12GetEnumValue", "RiS8_"),
                                         ("12GetBoolValue", "RbS8_"), ("15GetNumericValue", "RdS8_"),
                                         ("15GetIntegerValue", "RiS8_")))


def test_ipopt_reads_its_cpu_time_and_options_from_the_controller(named_build):
    """IPOPT 3.11's timers (a getrusage pair per timed task) and its option lookups (some 180 a
    solve, answered from the handle's memo) are the adapter's: the dynamic linker binds IPOPT's
    calls and vtables to the program's definitions, not IPOPT's own."""
    env = {**os.environ, "LD_DEBUG": "bindings"}
    proc = subprocess.run([str(named_build / "main_swing"), "2"], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr[-400:]
    for symbol in ("_ZN5Ipopt7CpuTimeEv", "_ZN5Ipopt7SysTimeEv", *IPOPT_LOOKUPS):
        bound = [line for line in proc.stderr.splitlines() if f"`{symbol}'" in line and "libipopt" in line.split(" to ")[0]]
        assert bound and all("main_swing" in line.split(" to ")[1] for line in bound), (symbol, bound)
