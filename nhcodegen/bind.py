"""cffi binding (API mode) of a built controller, behind the common Controller interface.

Each build gets its own extension module named after the build's input hash
(``_nhmpc_<hash>``): a cffi module cannot be reloaded under one name in one process,
and distinct names let several controllers live side by side.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

import numpy as np

from .controllers import SolveInfo
from .errors import NhError

SUCCESS = (0, 1)  # NHMPC_OK, NHMPC_OK_ACCEPTABLE
# Every cffi module links its own copy of libnhmpc.a, so each has its own C-side solve
# lock; MUMPS' global state is shared by all of them. One Python lock serialises the
# solves of every controller loaded in this process (cffi releases the GIL meanwhile).
_SOLVE_LOCK = threading.Lock()


def _read_manifest(build_dir: Path) -> dict[str, Any]:
    path = build_dir / "manifest.json"
    if not path.is_file():
        raise NhError(f"--build {build_dir}: no manifest.json; make the directory with nhcodegen build")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        raise NhError(f"--build {build_dir}: manifest.json is corrupt; rebuild with nhcodegen build --force") from None


def compile_module(build_dir: str | Path):
    """Compile (once) and import the cffi module of a build directory."""
    build_dir = Path(build_dir).resolve()
    man = _read_manifest(build_dir)
    target = (man.get("target") or {}).get("name", "native")
    if target != "native":
        raise NhError(f"--build {build_dir}: was cross-compiled for {target} and cannot load into this Python; "
                      "run its main_nhmpc under qemu (python -m nhcodegen.targets run DIR) or report it with nhcodegen report --cross")
    for needed in ("libnhmpc.a", "nhmpc_cdef.h", "nhmpc.h"):
        if not (build_dir / needed).is_file():
            raise NhError(f"--build {build_dir}: {needed} is missing; rebuild with nhcodegen build --force")
    name = f"_nhmpc_{man['input_hash'][:16]}"
    if name in sys.modules:
        return sys.modules[name]
    cache = build_dir / "_cffi"
    so = next(iter(cache.glob(f"{name}*.so")), None) if cache.is_dir() else None
    if so is None:
        import cffi

        ffi = cffi.FFI()
        ffi.cdef((build_dir / "nhmpc_cdef.h").read_text())
        ffi.set_source(name, '#include "nhmpc.h"', include_dirs=[str(build_dir), "/usr/include/coin"],
                       extra_objects=[str(build_dir / "libnhmpc.a")], libraries=["ipopt", "stdc++", "m"])
        work = Path(tempfile.mkdtemp(prefix="nhmpc-cffi-"))
        try:
            built = Path(ffi.compile(tmpdir=str(work), verbose=False))
            cache.mkdir(exist_ok=True)
            so = cache / built.name
            # atomic: another process may be globbing for the module right now
            partial = cache / f".{built.name}.{os.getpid()}.partial"
            shutil.copy2(built, partial)
            os.replace(partial, so)
        except Exception as exc:
            raise NhError(f"compiling the cffi module of {build_dir} failed: {str(exc).splitlines()[0]}") from None
        finally:
            shutil.rmtree(work, ignore_errors=True)
    spec = importlib.util.spec_from_file_location(name, so)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    sys.modules[name] = module
    return module


class CController:
    """The compiled C controller; ``close()`` (or ``with``) frees the handle deterministically."""

    backend = "c"

    def __init__(self, build_dir: str | Path):
        self.build_dir = Path(build_dir)
        self.manifest = _read_manifest(self.build_dir)
        self.module = compile_module(self.build_dir)
        self.ffi, self.lib = self.module.ffi, self.module.lib
        ocp = self.manifest["ocp"]
        self.name, self.horizon, self.tail = ocp["controller"], ocp["horizon"], ocp["tail"]
        self.nx, self.nu = self.lib.NHMPC_NX, self.lib.NHMPC_NU
        handle = self.ffi.new("nhmpc_solver **")
        status = self.lib.nhmpc_init(handle)
        if status != 0:
            raise NhError(f"nhmpc_init failed with status {status} ({self.status_name(status)})")
        self._handle = handle[0]
        self._x = self.ffi.new("double[]", self.nx)
        self._u = self.ffi.new("double[]", self.nu)
        self._info = self.ffi.new("nhmpc_info *")

    def status_name(self, status: int) -> str:
        return self.ffi.string(self.lib.nhmpc_status_name(status)).decode()

    @property
    def handle(self):
        if self._handle is None:
            raise NhError("controller already closed")
        return self._handle

    def close(self) -> None:
        if getattr(self, "_handle", None) is not None:
            self.lib.nhmpc_free(self._handle)
            self._handle = None

    def __enter__(self) -> "CController":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        self.close()

    def reset(self) -> None:
        self.lib.nhmpc_reset(self.handle)

    def set_option(self, name: str, value: float) -> int:
        return self.lib.nhmpc_set_option(self.handle, name.encode(), float(value))

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, SolveInfo]:
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape != (self.nx,):
            raise NhError(f"state has {x.size} values, the controller needs {self.nx}")
        self.ffi.memmove(self._x, x.tobytes(), x.nbytes)
        with _SOLVE_LOCK:
            status = self.lib.nhmpc_solve(self.handle, self._x, self._u, self._info)
        u = np.frombuffer(self.ffi.buffer(self._u), dtype=float).copy()
        info = self._info
        return u, SolveInfo(success=status in SUCCESS, status=self.status_name(status), iterations=int(info.iterations),
                            solve_time=float(info.solve_time), objective=float(info.objective))

    def callback_time(self) -> float:
        """Seconds the last solve spent in the generated NLP functions (the rest is IPOPT's)."""
        if not hasattr(self.lib, "nhmpc_get_callback_time"):  # a build from before this accessor
            return float("nan")
        seconds = self.ffi.new("double *")
        return float(seconds[0]) if self.lib.nhmpc_get_callback_time(self.handle, seconds) == 0 else float("nan")

    def set_lazy_tail_rows(self, on: bool) -> int:
        """Lazy tail bounds on or off (nhmpc_set_lazy_tail_rows); -1 for a build without them."""
        if not hasattr(self.lib, "nhmpc_set_lazy_tail_rows"):
            return -1
        return int(self.lib.nhmpc_set_lazy_tail_rows(self.handle, 1 if on else 0))

    def last_status(self) -> tuple[int, int]:
        return int(self._info.status), int(self._info.ipopt_status)

    def predicted(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(states incl. the network tail, inputs) of the last successful solve."""
        xs = self.ffi.new("double[]", self.lib.NHMPC_N_STATES * self.nx)
        us = self.ffi.new("double[]", self.lib.NHMPC_M * self.nu)
        if self.lib.nhmpc_get_trajectory(self.handle, xs, us) != 0:
            return None
        return (np.frombuffer(self.ffi.buffer(xs), dtype=float).reshape(-1, self.nx).copy(),
                np.frombuffer(self.ffi.buffer(us), dtype=float).reshape(-1, self.nu).copy())


def load_controller(build_dir: str | Path) -> CController:
    return CController(build_dir)
