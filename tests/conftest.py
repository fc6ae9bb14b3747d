import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
NHCODEGEN = [sys.executable, "-m", "nhcodegen.cli"]


def run_cli(*args, check=False, cwd=None, timeout=900):
    proc = subprocess.run([*NHCODEGEN, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=timeout,
                          env={**os.environ, "PYTHONWARNINGS": "ignore"})
    if check and proc.returncode != 0:
        raise AssertionError(f"nhcodegen {' '.join(map(str, args))} failed ({proc.returncode}):\n{proc.stderr}")
    return proc


@pytest.fixture(scope="session")
def pendulum():
    from nhcodegen.problem import load_problem

    return load_problem("pendulum")


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory):
    """A small Phi_gamma data set (the same code as the paper-size run)."""
    from nhcodegen.dataset import DataSpec, generate

    path = tmp_path_factory.mktemp("data") / "small.npz"
    generate(DataSpec("pendulum", 8, 22, 0.25, 600, 200, 3), path, workers=2, progress=False)
    return path


@pytest.fixture(scope="session")
def nh_build(tmp_path_factory):
    """The default (8, 22) neural horizon controller, built with the shipped network."""
    out = tmp_path_factory.mktemp("builds") / "nh"
    run_cli("build", "--horizon", 8, "--tail", 22, "-o", out, check=True)
    return out


@pytest.fixture(scope="session")
def short_build(tmp_path_factory):
    """The short M = 8 controller: the cheapest build, with the same C API."""
    out = tmp_path_factory.mktemp("builds") / "short"
    run_cli("build", "--controller", "short", "--horizon", 8, "-o", out, check=True)
    return out


def pytest_report_header(config):
    return ("randomised tests use fixed seeds (in each test; the fuzz gate: tests/test_reliability.py FUZZ_SEED); "
            "no assertion depends on wall-clock time")
