"""The bare-metal target cortex-m7: firmware images built with arm-none-eabi-gcc for a Cortex-M7
with the double-precision FPU, run under qemu-system-arm -M mps2-an500 (semihosting, -icount).

The RTI controller (--solver rti) of the pendulum nh (8, 22) and of the planar quadrotor's baseline
(6 states, 2 inputs, non-zero u_ref) runs its closed loop on the target with the native J (1e-9)
and the same instruction counts in two runs; the tool chain alone is checked on the build's
CasADi functions (target against host, 1e-12). Needs Debian's gcc-arm-none-eabi,
libnewlib-arm-none-eabi and qemu-system-arm, which ``scripts/setup-cortex-m7.sh`` installs
(test.sh runs it); without them these tests skip. No wall clock anywhere: the counts are qemu's
virtual instruction clock, and nothing is random.
"""

import subprocess
from pathlib import Path

import pytest

from conftest import run_cli
from nhcodegen import cortexm, targets
from nhcodegen.bind import build_problem, read_manifest
from nhcodegen.errors import NhError


@pytest.fixture(scope="module")
def bare_metal_tools():
    reason = cortexm.missing(need_qemu=True)
    if reason is not None:
        pytest.skip(f"bare-metal tools not installed ({reason}); install them with: bash scripts/setup-cortex-m7.sh")


@pytest.fixture(scope="module")
def probe(rti, tmp_path_factory):
    """The CasADi functions of the native RTI build as a firmware image and as a host program,
    each run; the image twice. (The tool chain on generated code without a solver.)"""
    root = tmp_path_factory.mktemp("probe")
    problem = rti["problem"]
    arm = cortexm.build_image(rti["native"], root / "arm", problem=problem, name=rti["name"], payload="functions")
    host = cortexm.build_image(rti["native"], root / "host", problem=problem, name=rti["name"], payload="functions", host=True)
    runs = [cortexm.parse(cortexm.run(arm["image"], timeout=120)) for _ in range(2)]
    return {"arm": arm, "host": host, "runs": runs, "name": rti["name"],
            "native": cortexm.parse(cortexm.run_host(host["image"], timeout=60)),
            "problem": problem}


def test_image_is_a_hard_float_cortex_m7_elf(probe):
    image = probe["arm"]["image"]
    assert targets.elf_machine(image) == targets.EM_ARM
    assert targets.elf_machine(probe["arm"]["library"]) == targets.EM_ARM
    assert targets.elf_machine(probe["host"]["image"]) != targets.EM_ARM
    attrs = subprocess.run(["arm-none-eabi-readelf", "-A", str(image)], capture_output=True, text=True, check=True).stdout
    assert "Tag_CPU_name: \"7E-M\"" in attrs or "Tag_CPU_name: \"Cortex-M7\"" in attrs, attrs
    assert "Tag_FP_arch: FPv5/FP-D16 for ARMv8" in attrs, attrs       # double precision in hardware
    assert "Tag_ABI_VFP_args: VFP registers" in attrs, attrs            # -mfloat-abi=hard
    # the arithmetic is the FPU's: f64 instructions, no soft-float routine linked
    code = subprocess.run(["arm-none-eabi-objdump", "-d", str(probe["arm"]["library"])], capture_output=True, text=True,
                          check=True).stdout
    assert "vmul.f64" in code and "vadd.f64" in code
    symbols = subprocess.run(["arm-none-eabi-nm", str(image)], capture_output=True, text=True, check=True).stdout
    assert "__aeabi_dmul" not in symbols and "__aeabi_dadd" not in symbols
    size = targets.code_size(image)
    assert size["text"] > 10_000 and size["text"] < 4 * 1024 * 1024, size  # fits the 4 MB code SSRAM
    head = image.read_bytes()
    assert head[18:20] == (40).to_bytes(2, "little")


def test_functions_on_target_equal_native(probe):
    arm, native = probe["runs"][0], probe["native"]
    assert arm["summary"]["target"].startswith("cortex-m7") and native["summary"]["target"] == "host"
    evaluated = {fn for _, fn in arm["functions"]}
    name = probe["name"]
    assert {f"{name}_nlp_f", f"{name}_nlp_g", f"{name}_nlp_grad_f", f"{name}_nlp_jac_g"} <= evaluated, evaluated
    assert len(arm["functions"]) == cortexm.PROBE_STEPS * len(evaluated)
    rel = cortexm.functions_max_rel_diff(arm["functions"], native["functions"])
    assert rel < 1e-12, rel  # measured 7e-17: newlib's and glibc's sin/cos differ in the last bit at most
    final_arm = [float(v) for v in arm["summary"]["final_state"].split()]
    final_host = [float(v) for v in native["summary"]["final_state"].split()]
    assert len(final_arm) == probe["problem"].nx
    assert max(abs(a - b) for a, b in zip(final_arm, final_host)) < 1e-12, (final_arm, final_host)
    print(f"functions on cortex-m7 vs host: max rel. diff {rel:.1e}")


def test_instruction_counts_are_deterministic(probe):
    first, second = probe["runs"]
    assert first["counts"] == second["counts"] and len(first["counts"]) == cortexm.PROBE_STEPS
    assert all(c > 0 and c % cortexm.INSTRUCTIONS_PER_TICK == 0 for c in first["counts"]), first["counts"][:5]
    assert all(c == 0 for c in probe["native"]["counts"])  # the host has no such counter
    stats = cortexm.count_stats(first["counts"])
    assert stats["max"] >= stats["median"] > 1000
    print(f"instructions per evaluation of all functions: median {stats['median']:.0f}, max {stats['max']}")


def test_ipopt_tree_is_refused_before_anything_is_written(bare_metal_tools, tmp_path):
    tree = tmp_path / "tree"
    tree.mkdir()
    (tree / "nhmpc.c").write_text('#include "nhmpc_ipopt.h"\n')
    with pytest.raises(NhError, match="cannot run bare-metal"):
        cortexm.build_image(tree, tmp_path / "fw", problem=None, payload="controller")
    assert not (tmp_path / "fw").exists()


def test_missing_tools_are_a_one_line_hint(monkeypatch):
    monkeypatch.setenv("PATH", "/nonexistent")
    reason = targets.missing("cortex-m7")
    assert reason is not None and "scripts/setup-cortex-m7.sh" in reason


def test_build_for_bare_metal_refuses_the_ipopt_controller(tmp_path):
    proc = run_cli("build", "--controller", "short", "--horizon", 8, "--target", "cortex-m7", "-o", tmp_path / "out")
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot run bare-metal" in lines[0] and "--solver rti" in lines[0], proc.stderr
    assert not (tmp_path / "out").exists()


# ---- the RTI controller on the target ---------------------------------------------------------
RTI_MODELS = {  # build arguments, controller name
    # the default nh (8, 22) swing-up with the shipped network
    "pendulum_nh": (("--controller", "nh"), "nhmpc"),
    # 6 states, 2 thrust inputs, hover at a non-zero u_ref; no network shipped: the baseline; named
    "quadrotor_baseline": (("--problem", Path(__file__).parents[1] / "examples/models/planar_quadrotor.py",
                            "--controller", "baseline"), "quad"),
}


@pytest.fixture(scope="module", params=["pendulum_nh", pytest.param("quadrotor_baseline", marks=pytest.mark.slow)])
def rti(request, bare_metal_tools, tmp_path_factory):
    """The RTI controller built natively and for the Cortex-M7, the image run twice under qemu,
    and the same firmware main built for the host."""
    root = tmp_path_factory.mktemp(request.param)
    args, name = RTI_MODELS[request.param]
    dirs = {"native": root / "native", "m7": root / "m7"}
    for target, out in dirs.items():
        run_cli("build", *args, "--name", name, "--solver", "rti", "--target", "native" if target == "native" else "cortex-m7",
                "-o", out, "--json", check=True, timeout=300)
    runs = [cortexm.parse(cortexm.run(dirs["m7"] / f"main_{name}", timeout=300)) for _ in range(2)]
    problem = build_problem(dirs["native"], read_manifest(dirs["native"]))
    host = cortexm.build_image(dirs["native"], root / "host-fw", problem=problem, name=name, payload="controller", host=True)
    return {**dirs, "runs": runs, "host_fw": cortexm.parse(cortexm.run_host(host["image"], timeout=120)),
            "main": cortexm.parse(cortexm.run_host(dirs["native"] / f"main_{name}", timeout=120)), "problem": problem,
            "model": request.param, "name": name}


def test_rti_image_is_pure_c_without_heap(rti):
    m7, name = rti["m7"], rti["name"]
    for file in (f"lib{name}.a", "libnhmpc_runtime.a", f"main_{name}"):
        assert targets.elf_machine(m7 / file) == targets.EM_ARM, file
    man = read_manifest(m7)
    assert man["target"]["name"] == "cortex-m7" and man["settings"]["solver"] == "rti"
    undefined = subprocess.run(["arm-none-eabi-nm", "-u", str(m7 / f"lib{name}.a"), str(m7 / "libnhmpc_runtime.a")],
                               capture_output=True, text=True, check=True).stdout.split()
    assert not {"malloc", "calloc", "realloc", "free"} & set(undefined), undefined  # the handle is static
    assert not any("ipopt" in u.lower() or u.startswith("_Z") for u in undefined), undefined  # no IPOPT, no C++
    lib = targets.code_size(m7 / f"lib{name}.a")
    assert lib["bss"] > 1000, lib  # the static handle: the controller's whole RAM


def test_rti_closed_loop_on_target_equals_native(rti):
    arm, host, main = rti["runs"][0]["summary"], rti["host_fw"]["summary"], rti["main"]["summary"]
    steps = rti["problem"].steps
    assert arm["feasible"] == "1" and int(arm["steps_taken"]) == steps, arm
    assert len(rti["runs"][0]["counts"]) == steps
    cost_arm, cost_host, cost_main = float(arm["cost"]), float(host["cost"]), float(main["cost"])
    # the same firmware main on the host (17 digits) and the build's own main_nhmpc (10 decimals)
    assert abs(cost_arm - cost_host) <= 1e-9 * abs(cost_host), (cost_arm, cost_host)
    assert abs(cost_arm - cost_main) <= 1e-9 * abs(cost_main), (cost_arm, cost_main)
    statuses = {status for status, _ in rti["runs"][0]["solves"]}
    assert statuses <= {0, 1}, statuses
    print(f"{rti['model']}: J on cortex-m7 {cost_arm!r}, host {cost_host!r}, main_nhmpc {cost_main!r}")


def test_rti_instruction_counts_identical_across_runs(rti):
    first, second = rti["runs"]
    assert first["counts"] == second["counts"]
    # the generic entry point (python -m nhcodegen.targets run DIR) runs the image alike
    assert cortexm.parse(targets.run_under_qemu(rti["m7"], timeout=300))["counts"] == first["counts"]
    assert first["summary"]["final_state"] == second["summary"]["final_state"]
    stats = cortexm.count_stats(first["counts"])
    assert all(c % cortexm.INSTRUCTIONS_PER_TICK == 0 and c > 0 for c in first["counts"])
    # the cold first solve iterates to convergence; a later one takes one Gauss-Newton step, a further
    # one (at most rti_max_iter) only where the model error asks for it: most take one
    from nhcodegen.options import BY_NAME

    assert stats["first"] > 3 * stats["median_after_first"], stats
    warm = [it for _, it in first["solves"][1:]]
    assert 1 <= min(warm) and max(warm) <= BY_NAME["rti_max_iter"].default and warm.count(1) > len(warm) / 2, warm[:10]
    print(f"{rti['model']}: instructions per solve {stats}")


def test_report_cross_gives_sizes_counts_and_j(rti, tmp_path):
    from nhcodegen.report import report

    r = report(rti["native"], tmp_path / "report", steps=20, cross=rti["m7"])  # 20 steps of the native lockstep part
    x = r["cross"]
    assert x["target"] == "cortex-m7" and x["cost_rel_diff"] <= 1e-9 and x["feasible_qemu"], x
    assert x["instructions"]["identical_in_two_runs"] and x["instructions"]["n"] == rti["problem"].steps
    assert x["instructions"]["median"] == cortexm.count_stats(rti["runs"][0]["counts"])["median"]
    assert x["sizes"]["image"]["text"] > x["sizes"]["libnhmpc_a"]["text"] > 10_000
    md = (tmp_path / "report" / "report.md").read_text()
    assert "## cortex-m7" in md and "Instructions per solve: median" in md and "two runs counted identically" in md
