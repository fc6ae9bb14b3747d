"""Deterministic, atomic file output shared by every stage.

``np.savez`` stamps each zip member with the current time, so the same arrays give
different bytes; these writers fix the timestamp and write through a temporary file
that is renamed into place only when complete (an interrupted run leaves no half file).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Iterator

import numpy as np

from .errors import NhError

_EPOCH = (1980, 1, 1, 0, 0, 0)


def user_cache(*parts: str) -> Path:
    """nhcodegen's directory in the user cache (``$XDG_CACHE_HOME``, by default ~/.cache)."""
    root = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(root, "nhcodegen", *parts)


def content_digest(paths: list[Path]) -> str:
    """SHA-256 over the names and bytes of files (in the given order)."""
    h = hashlib.sha256()
    for path in paths:
        h.update(Path(path).name.encode() + b"\0")
        h.update(Path(path).read_bytes())
    return h.hexdigest()


def ensure_writable_dir(directory: Path, what: str) -> None:
    """Fail before any work starts when outputs could not be written to ``directory``."""
    directory = Path(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise NhError(f"{what} {directory}: a part of the path is a file, not a directory; choose another location") from None
    except OSError as exc:
        raise NhError(f"{what} {directory}: cannot create it ({exc.strerror}); choose a writable location") from None
    if not os.access(directory, os.W_OK | os.X_OK):
        raise NhError(f"{what} {directory}: not writable; choose a writable location")


def check_new_file(path: Path, what: str) -> None:
    """Fail before any work when ``path`` could not be written later: no directory in its
    place, and its nearest existing ancestor a directory that takes a file (probed by writing
    one: root ignores permission bits, a read-only mount does not)."""
    path = Path(path)
    if path.is_dir():
        raise NhError(f"{what} {path}: is a directory; give a file name")
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise NhError(f"{what} {path}: {parent} is a file, not a directory; choose another location")
    try:
        fd, probe = tempfile.mkstemp(prefix=".nhcodegen-probe.", dir=parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise NhError(f"{what} {path}: cannot write in {parent} ({exc.strerror}); choose a writable location") from None


@contextlib.contextmanager
def atomic_path(path: Path, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it into place on success only."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    except OSError as exc:
        raise NhError(f"cannot write {path}: {exc.strerror}; choose a writable output location") from None
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the file normal permissions
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except OSError as exc:
        raise NhError(f"cannot write {path}: {exc.strerror}; free space or choose another location") from None
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def savez_deterministic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Like ``np.savez`` (readable by ``np.load``), but byte-identical for identical arrays."""
    with atomic_path(Path(path)) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
            for key in sorted(arrays):
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.asarray(arrays[key]), allow_pickle=False)
                info = zipfile.ZipInfo(f"{key}.npy", date_time=_EPOCH)
                info.external_attr = 0o644 << 16
                zf.writestr(info, buf.getvalue())
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())


def write_text_atomic(path: Path, text: str) -> None:
    with atomic_path(Path(path)) as tmp:
        tmp.write_text(text)


def arrays_digest(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for key in sorted(arrays):
        a = np.ascontiguousarray(arrays[key])
        h.update(key.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()
