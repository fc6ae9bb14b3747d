"""Packaging rules: ranges in pyproject.toml, exact pins only in requirements.lock, torch only
where networks are trained."""

import subprocess
import sys
import tomllib

from conftest import REPO


def _requirements():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    extras = project.get("optional-dependencies", {})
    return project["dependencies"], extras


def test_pyproject_has_ranges_and_the_lock_has_pins():
    deps, extras = _requirements()
    for req in deps + [r for group in extras.values() for r in group]:
        assert "==" not in req, f"pyproject.toml pins {req!r}: pins belong in requirements.lock"
    assert not any(r.startswith("torch") for r in deps), "torch is the 'train' extra, not a core dependency"
    assert any(r.startswith("torch") for r in extras["train"])
    lock = [line.strip() for line in (REPO / "requirements.lock").read_text().splitlines()
            if line.strip() and not line.startswith("#")]
    assert all("==" in line for line in lock), [line for line in lock if "==" not in line]
    assert "torch==2.13.0" in lock  # the CPU build on this machine's disk; an open range pulls CUDA


def test_building_and_verifying_never_import_torch():
    code = ("import sys; import nhcodegen.cli as cli, nhcodegen.build, nhcodegen.verify, nhcodegen.bind, "
            "nhcodegen.simulate, nhcodegen.report, nhcodegen.bench; cli.build_parser(); "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"
