"""cffi binding (API mode) of a built controller, behind the common Controller interface.

Each build gets its own extension module named after the controller and the content of what it
wraps (``_NAME_<digest of libNAME.a, the runtime and the headers>``): a cffi module cannot be reloaded under
one name in one process, distinct names let several controllers live side by side, and a
library that changed on disk can never be served by a module compiled from the old one. The
compiled module is cached in ``BUILD/_cffi``, or in the user cache when the build directory is
read-only. The C functions are reached through the build's name (manifest ``name``, default
``nhmpc``) in one place, :class:`CApi`.

The runtime (libnhmpc_runtime.a: the IPOPT adapter, the KKT solver, the MLP kernel) is not
linked into each module but into a shared library beside it, named after the archive's content
(``libnhmpc_runtime_<digest>.so``, also its soname): the dynamic linker loads one library per
soname, so every module of a process whose runtime is the same shares one copy. That matters for
the adapter's replacements of IPOPT's timers and option lookups: IPOPT binds its calls to them once,
to the first copy loaded, and a copy answers only for the solves it runs (see nhmpc_ipopt.cpp). With
one copy per module, every controller loaded after the first solved through IPOPT's own lookups and
timers, 25-30 % slower per solve.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import shlex
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from .controllers import SolveInfo
from .errors import NhError
from .files import content_digest, user_cache

SUCCESS = (0, 1)  # NHMPC_OK, NHMPC_OK_ACCEPTABLE
DEFAULT_NAME = "nhmpc"  # builds from before --name
# Modules built from different runtimes have their own copies of it, so their own C-side solve
# locks; MUMPS' global state is shared by all of them. One Python lock serialises the
# solves of every controller loaded in this process (cffi releases the GIL meanwhile).
_SOLVE_LOCK = threading.Lock()


KKT_SOLVERS = ("nhcodegen", "mumps")
_REQUIRED = {"input_hash": str, "settings": dict, "ocp": dict, "files": dict, "problem_digest": str}


def read_manifest(build_dir: Path) -> dict[str, Any]:
    """The manifest of a build directory, checked for the fields every consumer relies on."""
    path = Path(build_dir) / "manifest.json"
    if not path.is_file():
        raise NhError(f"--build {build_dir}: no manifest.json; make the directory with nhcodegen build")
    try:
        man = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise NhError(f"--build {build_dir}: manifest.json is corrupt; rebuild with nhcodegen build --force") from None
    if not isinstance(man, dict):
        raise NhError(f"--build {build_dir}: manifest.json is not an nhcodegen manifest; rebuild with nhcodegen build --force")
    for field, kind in _REQUIRED.items():
        if not isinstance(man.get(field), kind):
            raise NhError(f"--build {build_dir}: manifest.json has no valid {field!r}; rebuild with nhcodegen build --force")
    for field in ("controller", "horizon", "tail"):
        if field not in man["ocp"]:
            raise NhError(f"--build {build_dir}: manifest.json has no ocp.{field}; rebuild with nhcodegen build --force")
    return man


def check_build(build_dir: Path, man: dict[str, Any]) -> None:
    """Every file the manifest lists is on disk with the content it records: a build directory
    that was edited, truncated or mixed with another build's files is refused, not used."""
    build_dir = Path(build_dir)
    recorded = {**man["files"], **man.get("artifact_digests", {})}
    for name, digest in sorted(recorded.items()):
        if not isinstance(name, str) or "/" in name or name.startswith("."):
            raise NhError(f"--build {build_dir}: manifest.json lists an invalid file name {name!r}; rebuild with nhcodegen build --force")
        path = build_dir / name
        if not path.is_file():
            raise NhError(f"--build {build_dir}: {name} is missing; rebuild with nhcodegen build --force")
        if hashlib.sha256(path.read_bytes()).hexdigest() != digest:
            raise NhError(f"--build {build_dir}: {name} differs from what the manifest records (edited or corrupted); "
                          "rebuild with nhcodegen build --force")
    kkt = man["ocp"].get("kkt_solver")
    if kkt is not None and kkt not in KKT_SOLVERS:
        raise NhError(f"--build {build_dir}: manifest.json names an unknown KKT solver {kkt!r}; rebuild with nhcodegen build --force")


def build_problem(build_dir: Path, man: dict[str, Any]):
    """The problem a build was made for, from its manifest (no model file needed)."""
    from .problem import Problem, load_problem

    where = f"build {build_dir}"
    if "problem_description" in man:
        problem = Problem.from_description(man["problem_description"], source=where)
    else:  # older manifests stored only the spelling of --problem
        problem = load_problem(man["settings"]["problem"])
    if problem.digest() != man.get("problem_digest"):
        raise NhError(f"{where}: built from a different definition of problem {problem.name!r}; rebuild it")
    return problem


def ipopt_include_dirs() -> list[str]:
    """IPOPT's include directories, from its pkg-config file (Debian: /usr/include/coin)."""
    try:
        out = subprocess.run(["pkg-config", "--cflags-only-I", "ipopt"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return ["/usr/include/coin"]
    return [flag[2:] for flag in out.split() if flag.startswith("-I")] or ["/usr/include/coin"]


def _module_cache(build_dir: Path) -> Path:
    """BUILD/_cffi where it can be written, else the user cache (a read-only build directory)."""
    for cache in (build_dir / "_cffi", user_cache("cffi")):
        try:
            cache.mkdir(parents=True, exist_ok=True)
            if os.access(cache, os.W_OK):
                return cache
        except OSError:
            continue
    raise NhError(f"--build {build_dir}: no writable place for the compiled cffi module "
                  f"({build_dir / '_cffi'} nor {user_cache('cffi')}); set XDG_CACHE_HOME to a writable directory")


def build_name(man: dict[str, Any]) -> str:
    """The controller's name (prefix of its C symbols and files) a manifest records."""
    name = man.get("name", DEFAULT_NAME)
    if not isinstance(name, str) or not name.isidentifier() or name != name.lower():
        raise NhError(f"manifest.json has an invalid controller name {name!r}; rebuild with nhcodegen build --force")
    return name


def main_program(build_dir: str | Path) -> Path:
    """The build's standalone closed loop, main_NAME (the problem's plant from x_init)."""
    build_dir = Path(build_dir)
    return _files(build_dir, build_name(read_manifest(build_dir)))["main"]


def _files(build_dir: Path, name: str) -> dict[str, Path]:
    """The files of a build the binding wraps (the runtime archive only in builds that have one)."""
    return {"library": build_dir / f"lib{name}.a", "runtime": build_dir / "libnhmpc_runtime.a",
            "cdef": build_dir / f"{name}_cdef.h", "header": build_dir / f"{name}.h", "main": build_dir / f"main_{name}"}


# how a module links its runtime, in its name: a module cached by an nhcodegen that linked the
# runtime into it is not served
_LINKING = "runtime as a shared library\0"


def _publish(built: Path, target: Path) -> None:
    """Copy a compiled file into the cache atomically: another process (or thread) may be looking for it."""
    partial = target.parent / f".{target.name}.{os.getpid()}.{threading.get_ident()}.partial"
    try:
        shutil.copy2(built, partial)
        os.replace(partial, target)
    except OSError as exc:
        partial.unlink(missing_ok=True)
        raise NhError(f"cannot write {target} ({exc.strerror or exc}); free space there or set XDG_CACHE_HOME "
                      "to a writable directory") from None


def _intact_elf(path: Path) -> bool:
    """Whether a shared library is as long as its ELF header says: loading a truncated one is a
    bus error, not an exception (a copy cut short by a full disk or a killed process)."""
    try:
        with open(path, "rb") as f:
            head = f.read(64)
        size = path.stat().st_size
    except OSError:
        return False
    if len(head) < 52 or head[:4] != b"\x7fELF" or head[4] not in (1, 2):
        return False
    order = "little" if head[5] == 1 else "big"
    # e_shoff, e_shentsize, e_shnum: where the section headers end, the file's last part
    fields = ((32, 36), (46, 48), (48, 50)) if head[4] == 1 else ((40, 48), (58, 60), (60, 62))
    shoff, shentsize, shnum = (int.from_bytes(head[a:b], order) for a, b in fields)
    return size >= shoff + shentsize * shnum


def runtime_library_path(archive: Path, cache: Path) -> Path:
    """Where the shared library of a runtime archive goes in ``cache`` (also its soname)."""
    return cache / f"libnhmpc_runtime_{content_digest([archive])[:16]}.so"


def shared_runtime(archive: Path, cache: Path, libraries: list[str]) -> Path:
    """The shared library of a runtime archive in ``cache`` (made once), its soname named after
    the archive's content, so that the modules of one runtime share one copy in a process."""
    target = runtime_library_path(archive, cache)
    soname = target.name
    if target.is_file():
        return target
    compiler = shlex.split(sysconfig.get_config_var("CC") or "cc")
    work = Path(tempfile.mkdtemp(prefix="nhmpc-runtime-"))
    try:
        built = work / soname
        try:
            proc = subprocess.run([*compiler, "-shared", "-o", str(built), f"-Wl,-soname,{soname}", "-Wl,--whole-archive",
                                   str(archive), "-Wl,--no-whole-archive", *(f"-l{lib}" for lib in libraries)],
                                  capture_output=True, text=True)
        except OSError as exc:
            raise NhError(f"no C compiler to link the runtime ({compiler[0]}: {exc.strerror or exc}); "
                          "install gcc (scripts/setup.sh does, as run.sh and test.sh call it)") from None
        if proc.returncode != 0:
            lines = proc.stderr.strip().splitlines() or ["no message"]
            why = next((line for line in lines if "error" in line.lower()), lines[0])
            raise NhError(f"linking {archive.name} into a shared library failed ({why.strip()}); "
                          "rebuild with nhcodegen build --force")
        _publish(built, target)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return target


class _CacheFault(Exception):
    """A cached module or runtime library that cannot be linked or loaded (the message for the user)."""


def _link_module(build_dir: Path, man: dict[str, Any], files: dict[str, Path], name: str, cache: Path) -> Path:
    """The module's shared object in the cache, compiled (and its runtime library linked) if missing."""
    so = next(iter(cache.glob(f"{name}*.so")), None)
    if so is not None:
        return so
    import cffi

    pure_c = man["ocp"].get("solver", "ipopt") != "ipopt"  # rti / sqp: no IPOPT, no C++
    libraries = ["m"] if pure_c else ["ipopt", "stdc++", "m", "dl"]
    objects = [str(files["library"])]
    if files["runtime"].is_file():  # before IPOPT on the link line: IPOPT's calls bind to it
        objects.append(str(shared_runtime(files["runtime"], cache, libraries)))
    ffi = cffi.FFI()
    ffi.cdef(files["cdef"].read_text())
    ffi.set_source(name, f'#include "{files["header"].name}"',
                   include_dirs=[str(build_dir), *([] if pure_c else ipopt_include_dirs())],
                   extra_objects=objects, libraries=libraries, extra_link_args=["-Wl,-rpath,$ORIGIN"])
    work = Path(tempfile.mkdtemp(prefix="nhmpc-cffi-"))
    try:
        built = Path(ffi.compile(tmpdir=str(work), verbose=False))
    except Exception as exc:
        raise _CacheFault(f"compiling the cffi module of {build_dir} failed ({type(exc).__name__}); "
                          f"is {files['library'].name} intact? rebuild with nhcodegen build --force") from None
    else:
        so = cache / built.name
        _publish(built, so)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return so


def _import(build_dir: Path, name: str, so: Path, runtime: Path | None):
    for lib in (so, runtime):
        if lib is not None and lib.is_file() and not _intact_elf(lib):
            raise _CacheFault(f"--build {build_dir}: {lib.name} in the module cache is cut short; rebuild with nhcodegen build --force")
    spec = importlib.util.spec_from_file_location(name, so)
    try:  # an extension module is loaded (and its symbols resolved) by module_from_spec already
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    except ImportError as exc:
        raise _CacheFault(f"--build {build_dir}: the compiled controller does not load ({str(exc).splitlines()[0]}); "
                          "rebuild with nhcodegen build --force") from None
    return module


def compile_module(build_dir: str | Path):
    """Compile (once) and import the cffi module of a build directory."""
    build_dir = Path(build_dir).resolve()
    man = read_manifest(build_dir)
    prefix = build_name(man)
    files = _files(build_dir, prefix)
    target = (man.get("target") or {}).get("name", "native")
    if target != "native":
        raise NhError(f"--build {build_dir}: was cross-compiled for {target} and cannot load into this Python; "
                      f"run its main_{prefix} under qemu (python -m nhcodegen.targets run DIR) or report it with nhcodegen report --cross")
    for role in ("library", "cdef", "header"):
        if not files[role].is_file():
            raise NhError(f"--build {build_dir}: {files[role].name} is missing; rebuild with nhcodegen build --force")
    wrapped = [files[r] for r in ("library", "runtime", "cdef", "header")] + [build_dir / "nhmpc_runtime.h"]
    digest = hashlib.sha256((_LINKING + content_digest([f for f in wrapped if f.is_file()])).encode()).hexdigest()
    name = f"_{prefix}_{digest[:16]}"
    if name in sys.modules:
        return sys.modules[name]
    cache = _module_cache(build_dir)
    runtime = runtime_library_path(files["runtime"], cache) if files["runtime"].is_file() else None
    # A cached file may be damaged, or the runtime library removed by another process after a
    # failure of its own: once, both are made again from the build; a second failure is the build's.
    for attempt in (1, 2):
        so = None
        try:
            so = _link_module(build_dir, man, files, name, cache)
            module = _import(build_dir, name, so, runtime)
            break
        except _CacheFault as fault:
            for stale in (so, runtime):  # a file that cannot load is no cache entry
                if stale is not None:
                    stale.unlink(missing_ok=True)
            if attempt == 2:
                raise NhError(str(fault)) from None
    sys.modules[name] = module
    return module


class CApi:
    """The C API of one build through its name: ``api.fn("solve")`` is ``lib.NAME_solve``,
    ``api.const("NX")`` is ``NAME_NX``, ``api.ctype("info")`` is ``"NAME_info"``. The shared
    runtime's own functions (``nhmpc_status_name``) keep their names."""

    def __init__(self, module, name: str):
        self.ffi, self.lib, self.name = module.ffi, module.lib, name

    def fn(self, role: str):
        return getattr(self.lib, f"{self.name}_{role}")

    def has(self, role: str) -> bool:
        return hasattr(self.lib, f"{self.name}_{role}")

    def const(self, role: str) -> int:
        return getattr(self.lib, f"{self.name.upper()}_{role}")

    def ctype(self, role: str) -> str:
        return f"{self.name}_{role}"

    def status_name(self, status: int) -> str:
        return self.ffi.string(self.lib.nhmpc_status_name(status)).decode()


class CController:
    """The compiled C controller; ``close()`` (or ``with``) frees the handle deterministically."""

    backend = "c"

    def __init__(self, build_dir: str | Path):
        self.build_dir = Path(build_dir)
        self.manifest = read_manifest(self.build_dir)
        check_build(self.build_dir, self.manifest)
        self.module = compile_module(self.build_dir)
        self.api = CApi(self.module, build_name(self.manifest))
        self.ffi, self.lib = self.module.ffi, self.module.lib
        ocp = self.manifest["ocp"]
        self.name, self.horizon, self.tail = ocp["controller"], ocp["horizon"], ocp["tail"]
        self.nx, self.nu = self.api.const("NX"), self.api.const("NU")
        # the library's own dimensions against what the manifest claims it is
        lib_dims = (self.api.const("M"), self.api.const("NW"), self.api.const("NG"))
        man_dims = (self.horizon, ocp.get("n_w"), ocp.get("n_g"))
        if lib_dims != man_dims:
            raise NhError(f"--build {self.build_dir}: the library has (horizon, variables, constraints) = {lib_dims}, "
                          f"the manifest says {man_dims}; rebuild with nhcodegen build --force")
        handle = self.ffi.new(self.api.ctype("solver **"))
        status = self.api.fn("init")(handle)
        if status != 0:
            raise NhError(f"{self.api.ctype('init')} failed with status {status} ({self.status_name(status)})")
        self._handle = handle[0]
        # run-time parameters: NAME_NP exists only in builds of a problem with parameters
        self.n_p = self.api.const("NP") if hasattr(self.lib, f"{self.api.name.upper()}_NP") else 0
        self._p = self.ffi.new("double[]", max(1, self.n_p))
        self._x = self.ffi.new("double[]", self.nx)
        self._u = self.ffi.new("double[]", self.nu)
        self._info = self.ffi.new(self.api.ctype("info *"))

    def problem(self):
        """The problem this controller was built for, rebuilt from the manifest alone."""
        return build_problem(self.build_dir, self.manifest)

    def status_name(self, status: int) -> str:
        return self.api.status_name(status)

    @property
    def handle(self):
        if self._handle is None:
            raise NhError("controller already closed")
        return self._handle

    def close(self) -> None:
        if getattr(self, "_handle", None) is not None:
            self.api.fn("free")(self._handle)
            self._handle = None

    def __enter__(self) -> "CController":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        self.close()

    def reset(self) -> None:
        self.api.fn("reset")(self.handle)

    def set_parameters(self, p) -> None:
        """NAME_set_parameters; a refused vector (NaN, Inf, outside the box) raises, naming the
        first bad value, and the controller keeps its parameters (as the C call does)."""
        if not self.n_p:
            raise NhError(f"--build {self.build_dir}: the controller has no run-time parameters; drop the parameter schedule")
        status = self.set_parameters_status(p)
        if status != 0:
            self.problem().check_parameters(p)  # names the bad value
            raise NhError(f"{self.api.ctype('set_parameters')} refused {list(p)}: {self.status_name(status)}")

    def set_parameters_status(self, p) -> int:
        """The C call itself: its status, nothing raised (for the tests of its validation)."""
        arr = np.ascontiguousarray(np.asarray(p, dtype=float).reshape(-1))
        if arr.size != self.n_p:
            raise NhError(f"parameters: {arr.size} values, the controller has {self.n_p}")
        self.ffi.memmove(self._p, arr.tobytes(), arr.nbytes)
        return int(self.api.fn("set_parameters")(self.handle, self._p))

    def parameters(self) -> np.ndarray:
        """The parameters in force (NAME_get_parameters)."""
        out = self.ffi.new("double[]", max(1, self.n_p))
        if self.n_p:
            self.api.fn("get_parameters")(self.handle, out)
        return np.frombuffer(self.ffi.buffer(out), dtype=float)[: self.n_p].copy()

    def set_option(self, name: str, value: float) -> int:
        return self.api.fn("set_option")(self.handle, name.encode(), float(value))

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, SolveInfo]:
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape != (self.nx,):
            raise NhError(f"state has {x.size} values, the controller needs {self.nx}")
        self.ffi.memmove(self._x, x.tobytes(), x.nbytes)
        with _SOLVE_LOCK:
            cpu0 = time.thread_time()
            status = self.api.fn("solve")(self.handle, self._x, self._u, self._info)
            cpu = time.thread_time() - cpu0
        u = np.frombuffer(self.ffi.buffer(self._u), dtype=float).copy()
        info = self._info
        return u, SolveInfo(success=status in SUCCESS, status=self.status_name(status), iterations=int(info.iterations),
                            solve_time=float(info.solve_time), objective=float(info.objective), cpu_time=cpu)

    def _seconds(self, accessor: str) -> float:
        if not self.api.has(accessor):  # a build from before this accessor
            return float("nan")
        seconds = self.ffi.new("double *")
        return float(seconds[0]) if self.api.fn(accessor)(self.handle, seconds) == 0 else float("nan")

    def callback_time(self) -> float:
        """Seconds the last solve spent in the generated NLP functions (the rest is IPOPT's)."""
        return self._seconds("get_callback_time")

    def time_check_gap(self) -> float:
        """The longest stretch [s] of the last solve between two checks of its time limits: with
        max_wall_time L the solve returned within L plus twice this."""
        return self._seconds("get_time_check_gap")

    def set_lazy_tail_rows(self, on: bool) -> int:
        """Lazy tail bounds on or off (the option lazy_tail_rows of controllers with tail rows)."""
        return self.set_option("lazy_tail_rows", 1 if on else 0)

    def last_status(self) -> tuple[int, int]:
        return int(self._info.status), int(self._info.ipopt_status)

    def predicted(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(states incl. the network tail, inputs) of the last successful solve."""
        xs = self.ffi.new("double[]", self.api.const("N_STATES") * self.nx)
        us = self.ffi.new("double[]", self.api.const("M") * self.nu)
        if self.api.fn("get_trajectory")(self.handle, xs, us) != 0:
            return None
        return (np.frombuffer(self.ffi.buffer(xs), dtype=float).reshape(-1, self.nx).copy(),
                np.frombuffer(self.ffi.buffer(us), dtype=float).reshape(-1, self.nu).copy())


def load_controller(build_dir: str | Path) -> CController:
    return CController(build_dir)
