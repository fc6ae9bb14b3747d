"""The bare-metal target ``cortex-m7``: a firmware image for a Cortex-M7 with a double-precision
FPU, run under ``qemu-system-arm -M mps2-an500`` with semihosting and ``-icount shift=0``.

The image is made by the firmware project ``baremetal/`` (start-up, the MPS2 AN500 linker
script, newlib with semihosting, a main) from the C sources of a generated tree, compiled by
Debian's ``gcc-arm-none-eabi`` through ``cmake/arm-none-eabi-cortex-m7.cmake``. Two payloads:

- ``controller``: every C file of the tree in a closed loop (``closed_loop.c``) that calls
  ``NAME_solve`` at each step against the generated RK4 step of the model, so that its J is
  the number ``main_NAME`` prints natively. Needs a pure-C controller: the IPOPT one is C++
  with MUMPS and cannot be linked bare-metal.
- ``functions``: the tree's CasADi functions alone (``functions_probe.c``), evaluated along a
  roll-out of the model: the whole tool chain proven on generated code without a solver.

The same firmware project builds for the host (no toolchain file) as the native reference.
Under ``-icount shift=0`` each guest instruction is 1 virtual ns and the board's CMSDK timer
counts 25 MHz, so the counts around each solve are instruction counts in steps of 40 and the
same in every run (``board.h``).
"""

from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from .errors import NhError

TARGET = "cortex-m7"
MACHINE = "mps2-an500"
TRIPLE = "arm-none-eabi"
SETUP_HINT = "run scripts/setup-cortex-m7.sh"
CPU_FLAGS = ("-mcpu=cortex-m7", "-mfpu=fpv5-d16", "-mfloat-abi=hard", "-mthumb")
INSTRUCTIONS_PER_TICK = 40  # -icount shift=0: 1 ns per instruction; CMSDK timer at 25 MHz
PAYLOADS = ("controller", "functions")
PROBE_STEPS = 20
_FUNCTION_DECL = re.compile(r"^(?:CASADI_SYMBOL_EXPORT )?int ([a-z_][a-z0-9_]*)\(const casadi_real\*\* arg,", re.M)


def firmware_dir() -> Path:
    from importlib import resources

    return Path(str(resources.files("nhcodegen.baremetal")))


def firmware_digest() -> str:
    """Digest of the firmware project and the toolchain file: a change rebuilds a cortex-m7 tree."""
    import hashlib

    h = hashlib.sha256()
    for path in sorted([*firmware_dir().glob("*.[ch]"), *firmware_dir().glob("*.ld"), firmware_dir() / "CMakeLists.txt",
                        toolchain_file()]):
        h.update(path.name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def toolchain_file() -> Path:
    from importlib import resources

    return Path(str(resources.files("nhcodegen.cmake"))) / "arm-none-eabi-cortex-m7.cmake"


def qemu() -> str | None:
    return shutil.which("qemu-system-arm")


def missing(*, need_qemu: bool = False) -> str | None:
    """Why the bare-metal target cannot be built (or run, with ``need_qemu``) here; None when it can."""
    if shutil.which(f"{TRIPLE}-gcc") is None:
        return f"cross compiler {TRIPLE}-gcc not found: {SETUP_HINT}"
    proc = subprocess.run([f"{TRIPLE}-gcc", *CPU_FLAGS, "--specs=rdimon.specs", "-print-file-name=librdimon.a"],
                          capture_output=True, text=True)
    if proc.returncode != 0 or not Path(proc.stdout.strip()).is_absolute():
        return f"newlib for {TRIPLE} (librdimon.a of the hard-float Cortex-M7 multilib) not found: {SETUP_HINT}"
    if not toolchain_file().is_file():
        return f"CMake toolchain file {toolchain_file()} not found (a cross build needs the nhcodegen repository checkout)"
    if need_qemu:
        if qemu() is None:
            return f"qemu-system-arm not found: {SETUP_HINT}"
        machines = subprocess.run([qemu(), "-machine", "help"], capture_output=True, text=True).stdout
        if not re.search(rf"^{MACHINE}\s", machines, re.M):
            return f"{qemu()} has no {MACHINE} machine (qemu 7.2 or later has it): {SETUP_HINT}"
    return None


def check(*, need_qemu: bool = False) -> None:
    reason = missing(need_qemu=need_qemu)
    if reason is not None:
        raise NhError(f"--target {TARGET}: {reason}")


# ---- the generated tree -> the firmware's configuration ------------------------------------
def function_names(tree: Path, name: str) -> list[str]:
    """The CasADi functions of a tree, in the order of its ``NAME_functions.h``."""
    header = Path(tree) / f"{name}_functions.h"
    if not header.is_file():
        raise NhError(f"{tree}: no {header.name}; make the tree with nhcodegen build")
    return _FUNCTION_DECL.findall(header.read_text())


def sources(tree: Path, name: str) -> tuple[list[str], list[str]]:
    """The C files of a tree: (the runtime's, the controller's). The runtime's are the copies of
    the package's c_runtime/ C files; the controller's are the rest but the hosted main_NAME.c."""
    from .codegen import runtime_dir

    runtime_names = {p.name for p in runtime_dir().glob("*.c")}
    files = sorted(p.name for p in Path(tree).glob("*.c"))
    runtime = [f for f in files if f in runtime_names]
    controller = [f for f in files if f not in runtime_names and f != f"main_{name}.c"]
    return runtime, controller


def uses_ipopt(tree: Path, name: str) -> bool:
    """Whether a tree's controller is the IPOPT one (its solve calls the C++ adapter)."""
    source = Path(tree) / f"{name}.c"
    return source.is_file() and '#include "nhmpc_ipopt.h"' in source.read_text()


def _c_array(values) -> str:
    from .codegen import c_double

    items = [c_double(v) for v in np.asarray(values, dtype=float).reshape(-1)]
    return "{" + ", ".join(items) + "}"


def config_header(problem, name: str, functions: list[str], payload: str) -> str:
    """``fw_config.h``: the problem's numbers and the payload's names, for the firmware's mains."""
    header = f'#include "{name}.h"\n' if payload == "controller" else ""
    lines = [
        "/* fw_config.h: configuration of the bare-metal firmware (written by nhcodegen; do not edit). */",
        "#ifndef FW_CONFIG_H", "#define FW_CONFIG_H", "",
        header + f'#include "{name}_functions.h"', "",
        f"#define FW_NAME \"{name}\"",
        f"#define FW_fn(x) {name}_##x",
        f'#define FW_TARGET "{TARGET} ({MACHINE})"',
        f"#define FW_NX {problem.nx}", f"#define FW_NU {problem.nu}",
        f"#define FW_STEPS {int(problem.steps)}", f"#define FW_PROBE_STEPS {PROBE_STEPS}",
        f"#define FW_X_INIT {_c_array(problem.x_init)}", f"#define FW_Q {_c_array(problem.Q)}",
        f"#define FW_R {_c_array(problem.R)}", f"#define FW_X_REF {_c_array(problem.x_ref)}",
        f"#define FW_U_REF {_c_array(problem.u_ref)}", f"#define FW_U_LB {_c_array(problem.u_lb)}",
        f"#define FW_U_UB {_c_array(problem.u_ub)}",
        "#define FW_FUNCTIONS(X) " + " ".join(f"X({f})" for f in functions if f != f"{name}_step"),
        "", "#endif", "",
    ]
    return "\n".join(lines)


def build_image(tree: str | Path, out_dir: str | Path, *, problem, name: str = "nhmpc", payload: str = "controller",
                host: bool = False, c_flags: tuple[str, ...] | None = None) -> dict[str, Path]:
    """Build the firmware of a generated tree into ``out_dir``: ``main_NAME`` (the image, or a
    host program with ``host``), ``libNAME.a`` and, for the controller payload, libnhmpc_runtime.a."""
    from .build import cmake_build
    from .codegen import C_FLAGS

    if payload not in PAYLOADS:
        raise NhError(f"payload {payload!r}: choose one of {', '.join(PAYLOADS)}")
    if not host:
        check()
    if shutil.which("cmake") is None:
        raise NhError("cmake not found: install it (apt-get install cmake) or run scripts/setup.sh")
    tree, out_dir = Path(tree).absolute(), Path(out_dir).absolute()
    if payload == "controller" and uses_ipopt(tree, name):
        raise NhError(f"{tree}: the IPOPT controller cannot run bare-metal (C++ with MUMPS, allocating in every "
                      "solve); build a pure-C controller (nhcodegen build --solver rti) for --target cortex-m7")
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "fw_config.h").write_text(config_header(problem, name, function_names(tree, name), payload))
    runtime, controller = sources(tree, name)
    log = out_dir / "firmware.log"
    log.write_text("")
    cmake_dir = Path(tempfile.mkdtemp(prefix="nhmpc-fw-"))
    try:
        extra = [f"-DNHMPC_TREE={tree}", f"-DNHMPC_CONFIG_DIR={out_dir}", f"-DNHMPC_NAME={name}",
                 f"-DNHMPC_PAYLOAD={payload}", f"-DNHMPC_RUNTIME_SOURCES={';'.join(runtime)}",
                 f"-DNHMPC_SOURCES={';'.join(controller)}", f"-DNHMPC_C_FLAGS={';'.join(c_flags or C_FLAGS)}"]
        if not host:
            extra.append(f"-DCMAKE_TOOLCHAIN_FILE={toolchain_file()}")
        cmake_build(firmware_dir(), cmake_dir, log, extra)
        made = {"image": f"main_{name}", "library": f"lib{name}.a"}
        if payload == "controller":
            made["runtime_library"] = "libnhmpc_runtime.a"
        out = {}
        for role, file in made.items():
            shutil.copy2(cmake_dir / file, out_dir / file)
            out[role] = out_dir / file
        if (cmake_dir / f"main_{name}.map").is_file():
            shutil.copy2(cmake_dir / f"main_{name}.map", out_dir / f"main_{name}.map")
        return out
    finally:
        shutil.rmtree(cmake_dir, ignore_errors=True)


# ---- running ---------------------------------------------------------------------------------
def qemu_command(image: str | Path) -> list[str]:
    """The emulator's command line: the board, semihosting to the host's stdout, and the
    deterministic clock (each instruction 1 virtual ns; no sleeping, no host time)."""
    return [qemu() or "qemu-system-arm", "-M", MACHINE, "-display", "none", "-monitor", "none", "-serial", "none",
            "-semihosting-config", "enable=on,target=native", "-icount", "shift=0,sleep=off", "-kernel", str(image)]


def run(image: str | Path, *, timeout: float | None = 600) -> str:
    """Run a firmware image under qemu-system-arm; its semihosting stdout. The image exits 0 or 1
    (a closed loop that turned infeasible still prints its summary); anything else raises."""
    image = Path(image)
    if not image.is_file():
        raise NhError(f"{image}: not found; build it with nhcodegen build --target {TARGET}")
    from .targets import EM_ARM, elf_machine

    if elf_machine(image) != EM_ARM:
        raise NhError(f"{image}: not an ARM image; build it with nhcodegen build --target {TARGET}")
    check(need_qemu=True)
    try:
        proc = subprocess.run(qemu_command(image), capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        raise NhError(f"{image.name} under qemu-system-arm: no result within {timeout} s") from None
    if proc.returncode not in (0, 1) or "firmware: fault" in proc.stdout:
        lines = (proc.stdout + proc.stderr).strip().splitlines()
        raise NhError(f"{image.name} under qemu-system-arm exited {proc.returncode}: {lines[-1] if lines else 'no message'}")
    return proc.stdout


def run_host(program: str | Path, args: list[str] | tuple = (), *, timeout: float | None = 600) -> str:
    """Run a host program (the native reference) the same way: its stdout; exit 0 or 1 only."""
    proc = subprocess.run([str(program), *args], capture_output=True, text=True, timeout=timeout)
    if proc.returncode not in (0, 1):
        raise NhError(f"{program} exited {proc.returncode}: {proc.stderr.strip()[-200:] or 'no message'}")
    return proc.stdout


def parse(stdout: str) -> dict[str, Any]:
    """The firmware's output: ``summary`` ("# key value"), ``counts`` (instructions per solve,
    or per evaluation of all functions for the probe), ``solves`` (status, iterations) and
    ``functions`` ({(t, name): (weighted sum, abs sum)})."""
    summary, counts, solves, functions = {}, [], [], {}
    for line in stdout.splitlines():
        if line.startswith("# ") and " " in line[2:]:
            key, value = line[2:].split(" ", 1)
            summary[key] = value
        elif line.startswith("solve,"):
            _, t, status, iterations, n = line.split(",")
            solves.append((int(status), int(iterations)))
            counts.append(int(n))
        elif line.startswith("eval,"):
            counts.append(int(line.split(",")[2]))
        elif line.startswith("f,"):
            _, t, fn, weighted, absolute = line.split(",")
            functions[(int(t), fn)] = (float(weighted), float(absolute))
    if "error" in summary:
        raise NhError(f"firmware: {summary['error']}")
    return {"summary": summary, "counts": counts, "solves": solves, "functions": functions}


def count_stats(counts: list[int]) -> dict[str, Any]:
    """Median, max and first of per-solve instruction counts (after the first: the warm solves)."""
    a = np.asarray(counts, dtype=np.int64)
    if a.size == 0:
        return {"n": 0}
    rest = a[1:] if a.size > 1 else a
    return {"n": int(a.size), "first": int(a[0]), "median": float(np.median(a)), "max": int(a.max()),
            "median_after_first": float(np.median(rest)), "max_after_first": int(rest.max()),
            "resolution": INSTRUCTIONS_PER_TICK}


def functions_max_rel_diff(a: dict, b: dict) -> float:
    """Largest difference of the probe's checksums between two runs, relative to each one's
    absolute sum (the scale of its terms)."""
    if set(a) != set(b) or not a:
        raise NhError(f"the two probes evaluated different functions ({len(a)} and {len(b)} evaluations)")
    worst = 0.0
    for key, (wa, sa) in a.items():
        wb, _ = b[key]
        worst = max(worst, abs(wa - wb) / max(1.0, sa))
    return worst


# ---- nhcodegen report --cross ----------------------------------------------------------------
def cross_section(native_dir: Path, cross_dir: Path) -> dict[str, Any]:
    """The firmware image of a cortex-m7 build under qemu, twice, beside the native build's
    main_NAME over the same steps: J, feasibility, instruction counts per solve (and whether two
    runs counted alike), code and data sizes."""
    from .bind import build_name, main_program, read_manifest
    from .targets import code_size

    man = read_manifest(Path(cross_dir))
    name = build_name(man)
    image = main_program(cross_dir)
    runs = [parse(run(image)) for _ in range(2)]
    emulated = runs[0]
    steps = configured_steps(Path(cross_dir))  # the native loop runs as many steps as the firmware's
    native = parse(run_host(main_program(native_dir), [str(steps)]))["summary"]
    cost_n, cost_e = float(native["cost"]), float(emulated["summary"]["cost"])
    lib, runtime = Path(cross_dir) / f"lib{name}.a", Path(cross_dir) / "libnhmpc_runtime.a"
    return {
        "build": str(cross_dir), "target": TARGET, "machine": MACHINE, "steps": steps,
        "cost_native": cost_n, "cost_qemu": cost_e, "cost_rel_diff": abs(cost_e - cost_n) / max(1e-12, abs(cost_n)),
        "feasible_native": native.get("feasible") == "1", "feasible_qemu": emulated["summary"].get("feasible") == "1",
        "final_state_qemu": [float(v) for v in emulated["summary"]["final_state"].split()],
        "instructions": {**count_stats(emulated["counts"]), "init": int(emulated["summary"].get("init_instructions", 0)),
                         "identical_in_two_runs": runs[0]["counts"] == runs[1]["counts"]},
        "iterations": {"total": int(sum(it for _, it in emulated["solves"])),
                       "max": int(max((it for _, it in emulated["solves"]), default=0))},
        "sizes": {"libnhmpc_a": code_size(lib), "libnhmpc_runtime_a": code_size(runtime) if runtime.is_file() else None,
                  "image": code_size(image), "libnhmpc_a_bytes": lib.stat().st_size},
        "cpu_flags": list(CPU_FLAGS), "c_flags": man.get("c_flags"),
        "qemu_command": " ".join(qemu_command(image.name)),
        "note": (f"Instruction counts from qemu -icount shift=0 (1 virtual ns per instruction) read by the board's 25 MHz "
                 f"CMSDK timer around each solve: multiples of {INSTRUCTIONS_PER_TICK}, not cycles of a real Cortex-M7 "
                 "(no caches, no pipeline, every instruction counts 1)"),
    }


def configured_steps(tree: Path) -> int:
    """The closed-loop steps a firmware image was built with (its fw_config.h)."""
    m = re.search(r"^#define FW_STEPS (\d+)$", (Path(tree) / "fw_config.h").read_text(), re.M)
    if m is None:
        raise NhError(f"{tree}: no FW_STEPS in fw_config.h; rebuild with nhcodegen build --target {TARGET} --force")
    return int(m.group(1))


def markdown(x: dict[str, Any]) -> list[str]:
    """The report's section on a cortex-m7 build."""
    ins, s = x["instructions"], x["sizes"]
    rows = [("libnhmpc.a", s["libnhmpc_a"]), *([("libnhmpc_runtime.a", s["libnhmpc_runtime_a"])] if s["libnhmpc_runtime_a"] else []),
            ("firmware image", s["image"])]
    return [f"## {x['target']} (bare metal, qemu {x['machine']}; build {x['build']})", "",
            f"Firmware image under `{x['qemu_command']}`, {x['steps']} steps: J = {x['cost_qemu']:.12g} against "
            f"{x['cost_native']:.12g} natively (main_NAME of the native build, which prints J to 10 decimals; relative "
            f"difference {x['cost_rel_diff']:.1e}); feasible {x['feasible_qemu']}.", "",
            f"Instructions per solve: median {ins['median']:.0f}, max {ins['max']} (first solve {ins['first']}; after it median "
            f"{ins['median_after_first']:.0f}, max {ins['max_after_first']}); init {ins['init']}; two runs counted "
            f"{'identically' if ins['identical_in_two_runs'] else 'DIFFERENTLY'}.", "",
            "| cortex-m7 size | text | data | bss |", "|---|---|---|---|",
            *[f"| {label} | {v['text']} | {v['data']} | {v['bss']} |" for label, v in rows], "",
            "The controller's RAM is libnhmpc.a's bss: its handle, static (NAME_STATIC_WORKSPACE), no heap; the image adds "
            "newlib's and the plant's. Stack: at most 256 KB reserved by the linker script.", "",
            f"Flags: `{' '.join(x['cpu_flags'])} {' '.join(x['c_flags'] or [])}`. {x['note']}.", ""]


def probe(build_dir: str | Path, out_dir: str | Path) -> dict[str, Any]:
    """The functions payload of a build on the target and on the host: the largest difference of
    their outputs, and the target's instruction counts (two runs)."""
    from .bind import build_name, build_problem, read_manifest
    from .targets import code_size

    build_dir, out_dir = Path(build_dir), Path(out_dir)
    man = read_manifest(build_dir)
    problem, name = build_problem(build_dir, man), build_name(man)
    arm = build_image(build_dir, out_dir / TARGET, problem=problem, name=name, payload="functions")
    host = build_image(build_dir, out_dir / "host", problem=problem, name=name, payload="functions", host=True)
    runs = [parse(run(arm["image"])) for _ in range(2)]
    native = parse(run_host(host["image"]))
    return {"build": str(build_dir), "functions": sorted({fn for _, fn in runs[0]["functions"]}), "steps": PROBE_STEPS,
            "max_rel_diff_target_host": functions_max_rel_diff(runs[0]["functions"], native["functions"]),
            "final_state_equal": runs[0]["summary"]["final_state"] == native["summary"]["final_state"],
            "instructions_per_evaluation": count_stats(runs[0]["counts"]),
            "identical_in_two_runs": runs[0]["counts"] == runs[1]["counts"],
            "sizes": {"library": code_size(arm["library"]), "image": code_size(arm["image"])}}


def main(argv: list[str] | None = None) -> int:
    """``python -m nhcodegen.cortexm probe BUILD_DIR OUT_DIR``: a build's CasADi functions on the
    Cortex-M7 under qemu against the host (JSON); ``run IMAGE``: a firmware image's output."""
    import json
    import sys

    argv = sys.argv[1:] if argv is None else argv
    try:
        if len(argv) == 3 and argv[0] == "probe":
            print(json.dumps(probe(argv[1], argv[2]), indent=2))
            return 0
        if len(argv) == 2 and argv[0] == "run":
            sys.stdout.write(run(argv[1], timeout=None))
            return 0
    except NhError as exc:
        print(f"nhcodegen.cortexm: error: {exc}", file=sys.stderr)
        return 1
    print(main.__doc__.replace("``", ""), file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
