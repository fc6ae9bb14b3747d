"""``nhcodegen build``: validate, generate, render, write the manifest, run CMake.

The whole build happens in a temporary directory beside the output; only a complete,
compiled tree is renamed into place, so a failed build leaves no half directory (and
keeps the previous good one). An unchanged input hash skips the work.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

from . import codegen, targets, variants
from .errors import NhError
from .models import controller_network
from .network import MLP
from .ocp import OCP, OCPSpec
from .problem import as_problem, check_network_problem


def artifacts(name: str = codegen.DEFAULT_NAME) -> tuple[str, ...]:
    files = codegen.output_files(name)
    return (files["library"], files["runtime_library"], files["main"])




def pkg_config(settings: codegen.BuildSettings, problem_name: str) -> str:
    """The link line of a build as a pkg-config file (``pkg-config --cflags --libs DIR/NAME.pc``):
    the controller, the shared runtime (two controllers' identical copies link as one), IPOPT, the C++ runtime of the IPOPT adapter and libm; for a cross build
    also the sysroot and the -rpath-link that lets the linker find IPOPT's own libraries.
    Paths are relative to the file itself (``${pcfiledir}``): the build directory can move."""
    name = settings.name
    files = codegen.output_files(name)
    head = [f"# {settings.controller} controller (horizon {settings.horizon}, tail {settings.tail}) of problem "
            f"{problem_name}, target {settings.target}",
            f"#   cc -std=c99 app.c $(pkg-config --cflags --libs DIR/{files['pkg_config']}) -o app",
            "prefix=${pcfiledir}"]
    requires = []
    if settings.target in targets.BARE_METAL:  # pure C for the core: its flags, no sysroot
        from .cortexm import CPU_FLAGS

        head[1] = head[1].replace("#   cc ", f"#   {targets.get(settings.target).tool('gcc')} ")
        cflags = "-I${prefix} " + " ".join(CPU_FLAGS)
        libs = f"${{prefix}}/{files['library']} ${{prefix}}/{files['runtime_library']} -lm"
    elif settings.solver != "ipopt":  # pure C: the controller, its runtime (QP solver, MLP kernel) and libm
        cflags = "-I${prefix}"
        libs = f"${{prefix}}/{files['library']} ${{prefix}}/{files['runtime_library']} -lm"
    elif settings.target == "native":
        # IPOPT's include directory from its own ipopt.pc (Requires.private: its Cflags, not its
        # private link dependencies); -lipopt alone links it. NHMPC_IPOPT_INCLUDE_DIR overrides.
        include = os.environ.get("NHMPC_IPOPT_INCLUDE_DIR")
        cflags = "-I${prefix}" + (f" -I{include}" if include else "")
        requires = [] if include else ["Requires.private: ipopt"]
        libs = f"${{prefix}}/{files['library']} ${{prefix}}/{files['runtime_library']} -lipopt -lstdc++ -lm -ldl"
    else:
        target = targets.get(settings.target)
        head[1] = head[1].replace("#   cc ", f"#   {target.tool('gcc')} ")
        head.append(f"sysroot={targets.sysroot()}")
        libdirs = ":".join(f"${{sysroot}}{d}" for d in ("/usr/lib", f"/usr/lib/{target.triple}", f"/lib/{target.triple}"))
        cflags = "-I${prefix} --sysroot=${sysroot} -I${sysroot}/usr/include/coin"
        libs = f"${{prefix}}/{files['library']} ${{prefix}}/{files['runtime_library']} --sysroot=${{sysroot}} -L${{sysroot}}/usr/lib -Wl,-rpath-link,{libdirs} -lipopt -lstdc++ -lm -ldl"
    return "\n".join([*head, "", f"Name: {name}", f"Description: nhcodegen controller for problem {problem_name}",
                      f"Version: {codegen.__version__}", *requires, f"Cflags: {cflags}", f"Libs: {libs}", ""])


def resolve(settings: codegen.BuildSettings) -> tuple[OCP, MLP | None]:
    try:
        codegen.check_name(settings.name)
    except ValueError as exc:
        raise NhError(f"--{exc}") from None
    problem = as_problem(settings.problem)
    if not variants.get(settings.controller).optimising:
        raise NhError(f"--controller {settings.controller}: has no optimisation to generate; choose one of "
                      f"{', '.join(variants.OPTIMISING)}")
    network = controller_network(problem, settings.controller, settings.horizon, settings.tail, settings.model)
    if network is not None:
        check_network_problem(network.metadata, problem, f"--model {settings.model}")
    spec = OCPSpec(settings.controller, settings.horizon, settings.tail, settings.gamma)
    return OCP(problem, spec, network), network


def _check_tools(target: str = "native", solver: str = "ipopt") -> list[str]:
    """Check the tools a build for ``target`` needs; returns its extra CMake arguments."""
    if shutil.which("cmake") is None:
        raise NhError("cmake not found: install it (apt-get install cmake) or run scripts/setup.sh")
    if target in targets.BARE_METAL:
        targets.check(target)  # the firmware project (cortexm.py) compiles it: no CMake arguments here
        return []
    if solver != "ipopt":  # pure C99: no IPOPT headers needed
        return targets.cmake_args(target) if target != "native" else []
    if target != "native":
        return targets.cmake_args(target)  # the cross compiler and the target's IPOPT in its sysroot
    include = Path(os.environ.get("NHMPC_IPOPT_INCLUDE_DIR", "/usr/include/coin"))
    if not (include / "IpIpoptApplication.hpp").is_file():
        raise NhError(f"IPOPT headers not found in {include}: apt-get install coinor-libipopt-dev "
                      "(or set NHMPC_IPOPT_INCLUDE_DIR to the directory of IpIpoptApplication.hpp)")
    return [] if include == Path("/usr/include/coin") else [f"-DNHMPC_IPOPT_INCLUDE_DIR={include}"]


def _group_gone(pgid: int, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while True:
        try:
            os.killpg(pgid, 0)
        except (ProcessLookupError, PermissionError):
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)


def _stop_group(proc: subprocess.Popen) -> None:
    """Stop a command and everything it started (make's compilers) and wait until they are gone:
    only then may the tree they write into be removed. SIGTERM first, so that the compilers
    delete their own temporary files; SIGKILL for what is still there after 5 s."""
    for sig, grace in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, sig)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=grace)
        if proc.poll() is not None and _group_gone(proc.pid, grace):
            return


def _run(cmd: list[str], cwd: Path, log: Path) -> None:
    with open(log, "a") as fh:
        fh.write("$ " + " ".join(cmd) + "\n")
        fh.flush()
        # its own process group, so that an interrupted build stops the compilers make started
        proc = subprocess.Popen(cmd, cwd=cwd, stdout=fh, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            proc.wait()
        except BaseException:
            _stop_group(proc)
            raise
    if proc.returncode != 0:
        tail = log.read_text().strip().splitlines()[-12:]
        errors = [line for line in tail if "error" in line.lower()] or tail[-3:]
        raise NhError(f"C build failed ({' '.join(cmd[:2])}): {errors[0].strip() if errors else 'see log'}")


def cmake_build(src: Path, build_dir: Path, log: Path, extra: list[str] | None = None) -> None:
    jobs = str(os.cpu_count() or 1)
    _run(["cmake", "-S", str(src), "-B", str(build_dir), "-DCMAKE_BUILD_TYPE=Release", *(extra or [])], src, log)
    _run(["cmake", "--build", str(build_dir), "--parallel", jobs], src, log)


# CMake splits lists at ';', its generated Makefiles treat '#' as a comment and '|', '"', '\\',
# '$' or a backtick as shell syntax: such a directory fails late inside make, so it is refused here
UNSAFE_PATH_CHARS = ';"#|\\$`\'\n'


def check_output_path(out_dir: Path) -> None:
    bad = sorted({c for c in str(out_dir) if c in UNSAFE_PATH_CHARS})
    if bad:
        shown = " ".join(repr(c) for c in bad)
        raise NhError(f"-o {out_dir}: the path contains {shown}, which CMake and make cannot handle; choose a path without them")


def generate_sources(ocp: OCP, network: MLP | None, settings: codegen.BuildSettings, out: Path,
                     digest: str) -> dict[str, Any]:
    exported = codegen.export_functions(ocp, out, settings.name, settings.solver)
    if network is not None:
        network.save(out / codegen.NETWORK_FILE)
    files = codegen.render(codegen.render_context(ocp, exported, digest, settings.name, settings.solver), out)
    names = codegen.output_files(settings.name)
    files += [names["functions"], names["functions_header"]]
    return codegen.manifest(ocp, settings, network, digest, out, files)


def build(settings: codegen.BuildSettings, out_dir: str | Path, *, force: bool = False) -> dict[str, Any]:
    """Build a controller into ``out_dir``; returns a summary (``skipped`` when up to date)."""
    t0 = time.perf_counter()
    out_dir = Path(out_dir).absolute()  # CMake runs in other directories: no relative paths
    check_output_path(out_dir)
    ocp, network = resolve(settings)
    if settings.solver != "ipopt" and ocp.problem.n_p:
        raise NhError(f"solver {settings.solver}: the pure-C controller has no run-time parameters yet "
                      f"({', '.join(ocp.problem.parameters)}); build this problem with --solver ipopt", args_named=("solver",))
    digest = codegen.input_hash(ocp, settings, network)
    if settings.target in targets.BARE_METAL:  # the firmware project is part of what is built
        from .cortexm import firmware_digest

        digest = hashlib.sha256((digest + firmware_digest()).encode()).hexdigest()
    manifest_path = out_dir / "manifest.json"
    built = artifacts(settings.name)
    if not force and manifest_path.is_file() and all((out_dir / a).is_file() for a in built):
        try:
            old = json.loads(manifest_path.read_text())
        except json.JSONDecodeError:
            old = {}
        if old.get("input_hash") == digest:
            return {"output": str(out_dir), "skipped": True, "input_hash": digest, "seconds": time.perf_counter() - t0}
    if settings.target in targets.BARE_METAL and settings.solver == "ipopt":
        raise NhError(f"--target {settings.target}: the IPOPT controller cannot run bare-metal (C++ with MUMPS, allocating in "
                      "every solve); build the pure-C controller with --solver rti (or sqp)")
    cmake_extra = _check_tools(settings.target, settings.solver)
    if out_dir.exists() and not out_dir.is_dir():
        raise NhError(f"-o {out_dir}: exists and is not a directory")
    try:
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    except OSError as exc:
        raise NhError(f"-o {out_dir}: cannot create the output directory ({exc.strerror}); choose a writable location") from None
    try:
        man = generate_sources(ocp, network, settings, tmp, digest)
        t_gen = time.perf_counter() - t0
        log = tmp / "build.log"
        build_dir = Path(tempfile.mkdtemp(prefix="nhmpc-cmake-"))
        try:
            if settings.target in targets.BARE_METAL:  # a firmware image of the tree (baremetal/, cortexm.py)
                from . import cortexm

                cortexm.build_image(tmp, build_dir, problem=ocp.problem, name=settings.name, payload="controller")
                shutil.move(build_dir / "fw_config.h", tmp / "fw_config.h")
                shutil.move(build_dir / "firmware.log", log)
            else:
                cmake_build(tmp, build_dir, log, extra=cmake_extra)
            for artifact in built:
                shutil.copy2(build_dir / artifact, tmp / artifact)
        finally:
            shutil.rmtree(build_dir, ignore_errors=True)
        man["artifacts"] = {a: (tmp / a).stat().st_size for a in built}
        man["artifact_digests"] = {a: hashlib.sha256((tmp / a).read_bytes()).hexdigest() for a in built}
        man["target"] = targets.describe(settings.target)
        pc_file = codegen.output_files(settings.name)["pkg_config"]
        (tmp / pc_file).write_text(pkg_config(settings, ocp.problem.name))
        (tmp / "manifest.json").write_text(json.dumps(man, indent=2, sort_keys=True) + "\n")
        os.chmod(tmp, 0o755)
        # swap in the finished tree: the old one is removed only once the new one is in place
        backup = None
        if out_dir.exists():
            # a fresh empty directory (never a stale one left by a killed run): rename replaces it
            backup = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old.", dir=out_dir.parent))
            os.replace(out_dir, backup)
        os.replace(tmp, out_dir)
        if backup is not None:
            shutil.rmtree(backup, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {"output": str(out_dir), "skipped": False, "input_hash": digest, "seconds": time.perf_counter() - t0,
            "generate_seconds": t_gen, "artifacts": man["artifacts"], "pkg_config": str(out_dir / pc_file), "kkt_solver": man["ocp"]["kkt_solver"],
            "kkt_solver_reason": man["ocp"]["kkt_solver_reason"]}
