"""SIGINT and SIGTERM: workers die with their parent, temporary files go, a rerun is clean.

Each test waits for a marker (progress on stderr, a temporary directory on disk), never
for a fixed time, then signals the process and waits for it to end (bounded)."""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import NHCODEGEN

WAIT = 120  # bound of every wait for a marker (s); the markers come within seconds


def _interruptible():
    """In the child before exec: SIGINT at its default, as for a command run at a terminal. A
    suite started in the background of a non-interactive shell inherits SIGINT ignored, and a
    process that starts with SIGINT ignored keeps ignoring it (Python too), so the tests' Ctrl-C
    would not reach the command."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(args, tmp_path):
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "TMPDIR": str(tmp_path / "tmp")}
    (tmp_path / "tmp").mkdir(exist_ok=True)
    err = open(tmp_path / "stderr", "w")
    proc = subprocess.Popen([*NHCODEGEN, *map(str, args)], stdout=subprocess.DEVNULL, stderr=err, env=env,
                            preexec_fn=_interruptible)
    return proc, err


def _wait_for(what, predicate, proc):
    deadline = time.monotonic() + WAIT
    while not predicate():
        assert proc.poll() is None, f"ended (rc {proc.returncode}) before {what}"
        assert time.monotonic() < deadline, f"no {what} within {WAIT} s"
        time.sleep(0.05)


def _children(pid):
    try:
        return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _alive(pid):
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def _signal_when(what, predicate, proc, err, tmp_path, sig):
    """Wait for the marker, note the workers, send ``sig`` and wait (bounded) for the end;
    returns (exit code, stderr, the workers that were running)."""
    try:
        _wait_for(what, predicate, proc)
        workers = _children(proc.pid)
        proc.send_signal(sig)
        rc = proc.wait(timeout=WAIT)
    finally:
        if proc.poll() is None:
            proc.kill()
        err.close()
    return rc, (tmp_path / "stderr").read_text(), workers


def _assert_gone(workers, why):
    deadline = time.monotonic() + 10
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [w for w in workers if _alive(w)], why


def _datagen_progress(tmp_path):
    return lambda: any(f" {n}/" in (tmp_path / "stderr").read_text() for n in range(1, 20011))


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_datagen_stops_with_its_workers(tmp_path, sig):
    out = tmp_path / "out" / "d.npz"
    proc, err = _start(["datagen", "--samples", "20000", "--val", "10", "--workers", "2", "--progress", "-o", out], tmp_path)
    # a sample counted means the workers are solving
    rc, stderr, workers = _signal_when("progress", _datagen_progress(tmp_path), proc, err, tmp_path, sig)
    assert workers, "no worker processes"
    assert rc == (130 if sig == signal.SIGINT else 143), stderr
    assert "Traceback" not in stderr, stderr
    assert stderr.strip().splitlines()[-1].endswith("interrupted" if sig == signal.SIGINT else "terminated")
    _assert_gone(workers, "workers outlived their parent")
    assert list(out.parent.iterdir()) == [], list(out.parent.iterdir())


def test_killed_parent_takes_its_workers(tmp_path):
    """SIGKILL gives the parent no chance to clean up: the kernel ends the workers."""
    out = tmp_path / "out" / "d.npz"
    proc, err = _start(["datagen", "--samples", "20000", "--val", "10", "--workers", "2", "--progress", "-o", out], tmp_path)
    _, _, workers = _signal_when("progress", _datagen_progress(tmp_path), proc, err, tmp_path, signal.SIGKILL)
    _assert_gone(workers, "orphaned workers")


def test_terminated_build_leaves_nothing_and_reruns(tmp_path):
    out = tmp_path / "builds" / "s"
    args = ["build", "--controller", "short", "--horizon", "4", "-o", out]
    proc, err = _start(args, tmp_path)
    seen = []  # CMake is running: the temporary tree beside the output and the CMake directory exist

    def cmake_running():
        seen[:] = [p for p in out.parent.iterdir() if p.name.startswith(".s.")] if out.parent.is_dir() else []
        return list((tmp_path / "tmp").glob("nhmpc-cmake-*")) and seen

    rc, stderr, _ = _signal_when("the CMake directory", cmake_running, proc, err, tmp_path, signal.SIGTERM)
    assert seen
    assert rc == 143 and "Traceback" not in stderr, stderr
    assert list(out.parent.iterdir()) == [], list(out.parent.iterdir())
    assert list((tmp_path / "tmp").iterdir()) == [], list((tmp_path / "tmp").iterdir())
    proc, err = _start(args, tmp_path)
    assert proc.wait(timeout=900) == 0, (tmp_path / "stderr").read_text()
    err.close()
    assert (out / "libnhmpc.a").is_file() and [p.name for p in out.parent.iterdir()] == ["s"]


def test_terminated_train_ends_its_workers_and_leaves_no_directory(tmp_path, small_dataset):
    out = tmp_path / "models"
    proc, err = _start(["train", "--data", small_dataset, "--seeds", "2", "--keep", "1", "--epochs", "100000",
                        "--workers", "2", "--progress", "-o", out], tmp_path)
    progress = lambda: re.search(r"\| [1-9][0-9]*/", (tmp_path / "stderr").read_text())  # noqa: E731
    rc, stderr, workers = _signal_when("progress", progress, proc, err, tmp_path, signal.SIGTERM)
    assert rc == 143 and "Traceback" not in stderr, stderr
    _assert_gone(workers, "workers outlived their parent")
    assert not out.exists()
