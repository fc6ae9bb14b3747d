"""The bare-metal target cortex-m7: firmware images built with arm-none-eabi-gcc for a Cortex-M7
with the double-precision FPU, run under qemu-system-arm -M mps2-an500 (semihosting, -icount).

Needs Debian's gcc-arm-none-eabi, libnewlib-arm-none-eabi and qemu-system-arm, which
``scripts/setup-cortex-m7.sh`` installs (test.sh runs it); without them these tests skip.
No wall clock anywhere: the counts are qemu's virtual instruction clock.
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


MODELS = {"pendulum": ("--horizon", 8), "quadrotor": ("--problem", Path(__file__).parents[1] / "examples/models/planar_quadrotor.py")}


@pytest.fixture(scope="module", params=sorted(MODELS))
def short_build(request, tmp_path_factory):
    """The short controller (quick to generate and compile), native: the pendulum (M = 8) and the
    planar quadrotor (6 states, 2 inputs, hover at a non-zero u_ref)."""
    out = tmp_path_factory.mktemp("m7") / request.param
    run_cli("build", "--controller", "short", *MODELS[request.param], "-o", out, "--json", check=True, timeout=300)
    return out


@pytest.fixture(scope="module")
def probe(bare_metal_tools, short_build, tmp_path_factory):
    """The CasADi functions of the build as a firmware image and as a host program, each run;
    the image twice."""
    root = tmp_path_factory.mktemp("probe")
    problem = build_problem(short_build, read_manifest(short_build))
    arm = cortexm.build_image(short_build, root / "arm", problem=problem, payload="functions")
    host = cortexm.build_image(short_build, root / "host", problem=problem, payload="functions", host=True)
    runs = [cortexm.parse(cortexm.run(arm["image"], timeout=120)) for _ in range(2)]
    return {"arm": arm, "host": host, "runs": runs, "native": cortexm.parse(cortexm.run_host(host["image"], timeout=60)),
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
    assert {"nhmpc_nlp_f", "nhmpc_nlp_g", "nhmpc_nlp_grad_f", "nhmpc_nlp_jac_g", "nhmpc_nlp_hess_l"} <= evaluated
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


def test_ipopt_controller_is_refused_for_bare_metal(bare_metal_tools, short_build, tmp_path):
    problem = build_problem(short_build, read_manifest(short_build))
    with pytest.raises(NhError, match="cannot run bare-metal"):
        cortexm.build_image(short_build, tmp_path / "fw", problem=problem, payload="controller")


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
