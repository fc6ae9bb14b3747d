"""Build targets: ``native`` (the host), ``aarch64-linux-gnu`` (64-bit ARM Linux) and
``cortex-m7`` (bare metal: a firmware image for qemu's MPS2 AN500, see :mod:`nhcodegen.cortexm`).

A cross build uses Debian's ``gcc-aarch64-linux-gnu`` (and ``g++-``), the CMake toolchain file
``cmake/aarch64-linux-gnu.cmake`` and an arm64 sysroot holding IPOPT and its run-time
libraries, unpacked from Debian's arm64 packages by ``scripts/setup-aarch64.sh``. The
programs it makes run here under ``qemu-aarch64 -L SYSROOT`` (:func:`run_under_qemu`).

The sysroot is ``$NHMPC_SYSROOT``, by default ``${XDG_CACHE_HOME:-~/.cache}/nhcodegen/sysroot-aarch64``
(the same rule as the setup script and the toolchain file).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

from .errors import NhError
from .files import user_cache

SETUP_HINT = "run scripts/setup-aarch64.sh"


@dataclasses.dataclass(frozen=True)
class Target:
    name: str
    triple: str | None       # GNU triple of the cross tools, None for the host's own
    elf_machine: int         # e_machine of the ELF files it makes
    toolchain: str | None    # CMake toolchain file, relative to the repository

    def tool(self, name: str) -> str:
        return name if self.triple is None else f"{self.triple}-{name}"


EM_X86_64, EM_AARCH64, EM_ARM = 62, 183, 40
TARGETS = {
    "native": Target("native", None, 0, None),
    "aarch64-linux-gnu": Target("aarch64-linux-gnu", "aarch64-linux-gnu", EM_AARCH64, "cmake/aarch64-linux-gnu.cmake"),
    # bare metal: no sysroot, no C++; the firmware project baremetal/ makes the image (cortexm.py)
    "cortex-m7": Target("cortex-m7", "arm-none-eabi", EM_ARM, "cmake/arm-none-eabi-cortex-m7.cmake"),
}
BARE_METAL = ("cortex-m7",)
_BY_MACHINE = {t.elf_machine: t for t in TARGETS.values() if t.triple}


def get(name: str) -> Target:
    try:
        return TARGETS[name]
    except KeyError:
        raise NhError(f"--target {name}: unknown; choose one of {', '.join(TARGETS)}") from None


def default_sysroot() -> Path:
    return user_cache("sysroot-aarch64")


def sysroot() -> Path:
    """The arm64 sysroot (``$NHMPC_SYSROOT`` or the default), whether or not it exists."""
    env = os.environ.get("NHMPC_SYSROOT")
    return Path(env).expanduser() if env else default_sysroot()


def toolchain_file(name: str) -> Path | None:
    """The toolchain file, shipped with the package (cmake/ installs as nhcodegen.cmake)."""
    from importlib import resources

    target = get(name)
    if target.toolchain is None:
        return None
    return Path(str(resources.files("nhcodegen.cmake"))) / Path(target.toolchain).name


def qemu() -> str | None:
    return shutil.which("qemu-aarch64") or shutil.which("qemu-aarch64-static")


def missing(name: str, *, need_qemu: bool = False) -> str | None:
    """Why ``name`` cannot be built (or run, with ``need_qemu``) here; None when it can."""
    target = get(name)
    if target.triple is None:
        return None
    if name in BARE_METAL:
        from . import cortexm

        return cortexm.missing(need_qemu=need_qemu)
    for compiler in ("gcc", "g++"):
        if shutil.which(target.tool(compiler)) is None:
            return f"cross compiler {target.tool(compiler)} not found: {SETUP_HINT}"
    root = sysroot()
    if not (root / "usr/include/coin/IpStdCInterface.h").is_file() or not (root / "usr/lib/libipopt.so").exists():
        return f"no arm64 IPOPT in the sysroot {root}: {SETUP_HINT} (or set NHMPC_SYSROOT)"
    toolchain = toolchain_file(name)
    if not toolchain.is_file():
        return f"CMake toolchain file {toolchain} not found (a cross build needs the nhcodegen repository checkout)"
    if need_qemu and qemu() is None:
        return f"qemu-aarch64 not found: {SETUP_HINT}"
    return None


def check(name: str) -> None:
    reason = missing(name)
    if reason is not None:
        raise NhError(f"--target {name}: {reason}")


def cmake_args(name: str) -> list[str]:
    """Extra CMake configure arguments of a target (none for native); checks its tools first."""
    check(name)
    toolchain = toolchain_file(name)
    if toolchain is None:
        return []
    return [f"-DCMAKE_TOOLCHAIN_FILE={toolchain}", f"-DNHMPC_SYSROOT={sysroot()}"]


def describe(name: str) -> dict[str, Any]:
    """The manifest's record of the target a tree was built for."""
    target = get(name)
    if target.triple is None:
        return {"name": target.name, "triple": None}
    if name in BARE_METAL:
        from . import cortexm

        return {"name": target.name, "triple": target.triple, "toolchain_file": target.toolchain, "cpu_flags": list(cortexm.CPU_FLAGS),
                "machine": cortexm.MACHINE}
    return {"name": target.name, "triple": target.triple, "toolchain_file": target.toolchain, "sysroot": str(sysroot())}


# ---- the built files ------------------------------------------------------------------
def _elf_header_machine(head: bytes) -> int | None:
    if len(head) < 20 or head[:4] != b"\x7fELF":
        return None
    return int.from_bytes(head[18:20], "little" if head[5] == 1 else "big")


def elf_machine(path: str | Path) -> int:
    """ELF e_machine of a file, or of the first object in a static library (``ar`` archive)."""
    path = Path(path)
    with open(path, "rb") as fh:
        head = fh.read(8)
        if head != b"!<arch>\n":
            machine = _elf_header_machine(head + fh.read(12))
            if machine is None:
                raise NhError(f"{path}: not an ELF file")
            return machine
        while True:  # ar members: 60-byte header (size at 48..58, decimal), data padded to even
            header = fh.read(60)
            if len(header) < 60:
                raise NhError(f"{path}: archive without an ELF object")
            size = int(header[48:58].decode().strip())
            data = fh.read(size)
            machine = _elf_header_machine(data[:20])
            if machine is not None:
                return machine
            fh.read(size % 2)


def code_size(path: str | Path) -> dict[str, int]:
    """text / data / bss of an ELF file (summed over the objects of a ``.a``), measured by the
    ``size`` of the binary's own architecture (``aarch64-linux-gnu-size`` for arm64)."""
    target = _BY_MACHINE.get(elf_machine(path), TARGETS["native"])
    tool = target.tool("size")
    if shutil.which(tool) is None:
        hint = "run scripts/setup-cortex-m7.sh" if target.name in BARE_METAL else SETUP_HINT
        raise NhError(f"{tool} not found: " + (hint if target.triple else "apt-get install binutils"))
    proc = subprocess.run([tool, "-B", str(path)], capture_output=True, text=True)
    if proc.returncode != 0:
        raise NhError(f"{tool} {path}: {proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else 'failed'}")
    total = {"text": 0, "data": 0, "bss": 0}
    for line in proc.stdout.splitlines()[1:]:  # after the header: text data bss dec hex filename
        fields = line.split()
        if len(fields) >= 3 and all(f.isdigit() for f in fields[:3]):
            for key, value in zip(total, fields[:3]):
                total[key] += int(value)
    return total


def run_under_qemu(build_dir: str | Path, args: list[str] | tuple = (), *, program: str | None = None,
                   timeout: float | None = 600) -> str:
    """Run an arm64 program of a build directory under ``qemu-aarch64 -L SYSROOT``; its stdout.
    The program is by default the build's main_NAME (NAME from its manifest; nhmpc before --name).

    ``main_NAME`` exits 1 when the closed loop turns infeasible (its summary still printed),
    so 0 and 1 both return; anything else (a crash, a missing library) raises NhError."""
    if program is None:
        try:
            name = json.loads((Path(build_dir) / "manifest.json").read_text()).get("name", "nhmpc")
        except (OSError, ValueError):
            name = "nhmpc"
        program = f"main_{name}"
    exe = Path(build_dir) / program
    if not exe.is_file():
        raise NhError(f"{exe}: not found; build it with nhcodegen build --target aarch64-linux-gnu")
    if elf_machine(exe) == EM_ARM:  # a cortex-m7 firmware image: qemu-system-arm, its own closed loop (no args)
        from . import cortexm

        return cortexm.run(exe, timeout=timeout)
    if elf_machine(exe) != EM_AARCH64:
        raise NhError(f"{exe}: not an AArch64 program; build it with nhcodegen build --target aarch64-linux-gnu")
    reason = missing("aarch64-linux-gnu", need_qemu=True)
    if reason is not None:
        raise NhError(reason)
    cmd = [qemu(), "-L", str(sysroot()), str(exe), *map(str, args)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise NhError(f"{program} under qemu: no result within {timeout} s") from None
    if proc.returncode not in (0, 1):
        err = proc.stderr.strip().splitlines()
        raise NhError(f"{program} under qemu exited {proc.returncode}: {err[-1] if err else 'no message'}")
    return proc.stdout


def main(argv: list[str] | None = None) -> int:
    """``python -m nhcodegen.targets run BUILD_DIR [ARGS...]`` runs a cross build's main_nhmpc
    under qemu; ``python -m nhcodegen.targets size FILE...`` prints text/data/bss."""
    import sys

    argv = sys.argv[1:] if argv is None else argv
    try:
        if len(argv) >= 2 and argv[0] == "run":
            sys.stdout.write(run_under_qemu(argv[1], argv[2:], timeout=None))
            return 0
        if len(argv) >= 2 and argv[0] == "size":
            for path in argv[1:]:
                s = code_size(path)
                print(f"{path}: text {s['text']} data {s['data']} bss {s['bss']}")
            return 0
    except NhError as exc:
        print(f"nhcodegen.targets: error: {exc}", file=sys.stderr)
        return 1
    print(main.__doc__.replace("``", ""), file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
