"""The aarch64-linux-gnu target: cross-compiled controller, run under qemu-aarch64 with the arm64 sysroot.

Needs Debian's gcc-aarch64-linux-gnu, qemu-user and the arm64 sysroot, which
``scripts/setup-aarch64.sh`` installs (idempotent); without them the cross tests skip.
"""

import json
import subprocess
import time

import pytest

from conftest import run_cli
from nhcodegen import targets
from nhcodegen.errors import NhError

TARGET = "aarch64-linux-gnu"
STEPS = 80


def summary(stdout: str) -> dict[str, str]:
    return dict(line[2:].split(" ", 1) for line in stdout.splitlines() if line.startswith("# "))


@pytest.fixture(scope="module")
def cross_tools():
    reason = targets.missing(TARGET, need_qemu=True)
    if reason is not None:
        pytest.skip(f"aarch64 cross toolchain/sysroot not installed ({reason}); install it with: bash scripts/setup-aarch64.sh")


@pytest.fixture(scope="module")
def builds(cross_tools, short_build, tmp_path_factory):
    """The short M = 8 controller (quick to compile) for arm64, and the suite's host build of it."""
    out = {TARGET: tmp_path_factory.mktemp("aarch64") / TARGET, "native": short_build}
    run_cli("build", "--controller", "short", "--horizon", 8, "--target", TARGET, "-o", out[TARGET], "--json",
            check=True, timeout=300)
    return out


def test_missing_sysroot_is_a_one_line_error(tmp_path, monkeypatch):
    monkeypatch.setenv("NHMPC_SYSROOT", str(tmp_path / "no-sysroot"))
    proc = run_cli("build", "--controller", "short", "--horizon", 8, "--target", TARGET, "-o", tmp_path / "out")
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "run scripts/setup-aarch64.sh" in lines[0], proc.stderr
    assert not (tmp_path / "out").exists()


def test_cross_build_is_aarch64_and_records_its_target(builds):
    a64, native = builds[TARGET], builds["native"]
    for name in ("libnhmpc.a", "libnhmpc_runtime.a", "main_nhmpc"):
        assert targets.elf_machine(a64 / name) == targets.EM_AARCH64, name
        assert targets.elf_machine(native / name) != targets.EM_AARCH64, name
    assert (a64 / "main_nhmpc").read_bytes()[18:20] == (183).to_bytes(2, "little")  # e_machine, straight from the header
    man = json.loads((a64 / "manifest.json").read_text())
    assert man["settings"]["target"] == TARGET and man["target"]["name"] == TARGET
    assert man["target"]["triple"] == TARGET and set(man["artifacts"]) == {"libnhmpc.a", "libnhmpc_runtime.a", "main_nhmpc"}
    assert json.loads((native / "manifest.json").read_text())["target"]["name"] == "native"
    assert man["input_hash"] != json.loads((native / "manifest.json").read_text())["input_hash"]
    for name in ("libnhmpc.a", "libnhmpc_runtime.a", "main_nhmpc"):
        sizes = targets.code_size(a64 / name)
        assert set(sizes) == {"text", "data", "bss"} and sizes["text"] > 10_000, (name, sizes)


def test_qemu_closed_loop_matches_native(builds):
    t0 = time.perf_counter()
    out = targets.run_under_qemu(builds[TARGET], [STEPS], timeout=120)
    seconds = time.perf_counter() - t0
    native = subprocess.run([str(builds["native"] / "main_nhmpc"), str(STEPS)], capture_output=True, text=True, timeout=60)
    arm, host = summary(out), summary(native.stdout)
    assert "cost" in arm and "cost" in host, out[-500:]
    assert arm["steps_taken"] == host["steps_taken"] and arm["feasible"] == host["feasible"]
    cost_arm, cost_host = float(arm["cost"]), float(host["cost"])
    assert cost_host > 0 and abs(cost_arm - cost_host) / cost_host < 1e-8, (cost_arm, cost_host)  # measured: identical
    print(f"aarch64 (qemu, {seconds:.1f} s) cost {cost_arm:.6f}, native cost {cost_host:.6f}")


def test_run_under_qemu_refuses_a_native_build(builds):
    with pytest.raises(NhError, match="not an AArch64 program"):
        targets.run_under_qemu(builds["native"], [1])


def test_report_with_cross_build(builds, tmp_path):
    native, cross = builds["native"], builds[TARGET]
    proc = run_cli("report", native, "--cross", cross, "--steps", 80, "-o", tmp_path / "rep", "--json", check=True)
    x = json.loads(proc.stdout)["cross"]
    assert x["cost_rel_diff"] < 1e-8 and x["feasible_qemu"] == x["feasible_native"]
    assert x["sizes"]["main_nhmpc"]["text"] > 0 and x["sizes"]["libnhmpc_a_bytes"] > 0
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "aarch64-linux-gnu" in md and "not target timings" in md


def test_bind_refuses_cross_build(builds):
    from nhcodegen.bind import CController

    with pytest.raises(NhError, match="cross-compiled for aarch64-linux-gnu"):
        CController(builds[TARGET])


def test_cross_link_line_from_pkg_config(builds, tmp_path):
    """The cross build's nhmpc.pc alone links an arm64 program (sysroot, -rpath-link) that runs under qemu."""
    a64 = builds[TARGET]
    flags = subprocess.run(["pkg-config", "--cflags", "--libs", str(a64 / "nhmpc.pc")], capture_output=True, text=True,
                           check=True).stdout.split()
    assert any(f.startswith("--sysroot=") for f in flags) and any("-rpath-link" in f for f in flags)
    app = tmp_path / "app.c"
    app.write_text('#include <stdio.h>\n#include "nhmpc.h"\nint main(void)\n{\n    static const double x0[NHMPC_NX] = {0};\n'
                   '    double u[NHMPC_NU];\n    nhmpc_solver *s;\n    nhmpc_info info;\n    if (nhmpc_init(&s) != NHMPC_OK) return 2;\n'
                   '    printf("%d\\n", nhmpc_solve(s, x0, u, &info));\n    nhmpc_free(s);\n    return 0;\n}\n')
    subprocess.run([f"{TARGET}-gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", str(app), *flags,
                    "-o", str(a64 / "app")], check=True, capture_output=True, text=True)
    assert targets.elf_machine(a64 / "app") == targets.EM_AARCH64
    assert targets.run_under_qemu(a64, program="app").strip() == "0"
