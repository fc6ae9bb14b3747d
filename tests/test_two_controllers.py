"""Two controllers with their own --name link into one C program through their pkg-config files
(examples/two_controllers/main.c) and run as they do alone."""

import os
import re
import shutil
import subprocess

import pytest

from conftest import REPO, run_cli


def _cost(text, label):
    m = re.search(label, text)
    assert m, text[-500:]
    return float(m.group(1))


@pytest.fixture(scope="module")
def two_builds(tmp_path_factory):
    root = tmp_path_factory.mktemp("two")
    nh, base = root / "nh", root / "base"
    run_cli("build", "--name", "nh", "-o", nh, check=True)
    run_cli("build", "--name", "base", "--controller", "baseline", "--horizon", 30, "--tail", 0, "-o", base, check=True)
    return nh, base


def test_two_named_controllers_link_into_one_program(two_builds, tmp_path):
    nh, base = two_builds
    for d, name in ((nh, "nh"), (base, "base")):
        # the runtime is its own library: the controller's archive holds none of its objects
        members = subprocess.run(["ar", "t", str(d / f"lib{name}.a")], capture_output=True, text=True, check=True).stdout
        assert "nhmpc_runtime" not in members and "nhmpc_ipopt" not in members and "nhmpc_kkt" not in members, members
        assert "nhmpc_ipopt" in subprocess.run(["ar", "t", str(d / "libnhmpc_runtime.a")], capture_output=True, text=True).stdout
    flags = subprocess.run(["pkg-config", "--cflags", "--libs", "nh", "base"], capture_output=True, text=True, check=True,
                           env={**os.environ, "PKG_CONFIG_PATH": f"{nh}:{base}"}).stdout.split()
    exe = tmp_path / "two_controllers"
    cc = shutil.which("cc") or "gcc"
    subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2",
                    str(REPO / "examples/two_controllers/main.c"), *flags, "-o", str(exe)], check=True)
    proc = subprocess.run([str(exe)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    # each controller in the shared program gives the closed loop of its own main_NAME (same plant, same cost)
    alone_nh = subprocess.run([str(nh / "main_nh")], capture_output=True, text=True, timeout=300).stdout
    alone_base = subprocess.run([str(base / "main_base")], capture_output=True, text=True, timeout=300).stdout
    j_nh, j_base = _cost(proc.stdout, r"# nh .* feasible 1 J (\S+)"), _cost(proc.stdout, r"# base .* feasible 1 J (\S+)")
    assert abs(j_nh - _cost(alone_nh, r"# cost (\S+)")) <= 1e-9 * j_nh
    assert abs(j_base - _cost(alone_base, r"# cost (\S+)")) <= 1e-9 * j_base
    assert j_nh != j_base  # two different controllers ran, not one twice


def test_installed_runtime_and_two_trees_in_one_cmake_project(two_builds, tmp_path):
    """`cmake --install` of the top-level project gives find_package(nhmpc); a firmware project adds
    both generated trees after it, which reuse the installed runtime instead of building their own."""
    nh, base = two_builds
    top, prefix, app = tmp_path / "top", tmp_path / "prefix", tmp_path / "app"
    subprocess.run(["cmake", "-S", str(REPO), "-B", str(top), f"-DCMAKE_INSTALL_PREFIX={prefix}"], check=True, capture_output=True)
    subprocess.run(["cmake", "--build", str(top), "--target", "nhmpc_runtime", "--parallel", "2"], check=True, capture_output=True)
    subprocess.run(["cmake", "--install", str(top)], check=True, capture_output=True)
    assert (prefix / "lib" / "cmake" / "nhmpc" / "nhmpcConfig.cmake").is_file()
    app.mkdir()
    (app / "CMakeLists.txt").write_text(
        "cmake_minimum_required(VERSION 3.13)\nproject(app C CXX)\nfind_package(nhmpc REQUIRED)\n"
        f"add_subdirectory({nh} nh)\nadd_subdirectory({base} base)\n"
        f"add_executable(two {REPO / 'examples/two_controllers/main.c'})\ntarget_link_libraries(two PRIVATE nh base)\n")
    subprocess.run(["cmake", "-S", str(app), "-B", str(app / "b"), f"-DCMAKE_PREFIX_PATH={prefix}"], check=True, capture_output=True)
    subprocess.run(["cmake", "--build", str(app / "b"), "--target", "two", "--parallel", "2"], check=True, capture_output=True)
    assert not list((app / "b").rglob("libnhmpc_runtime.a"))  # the installed one was linked
    proc = subprocess.run([str(app / "b" / "two")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout.count("feasible 1") == 2, proc.stdout + proc.stderr
