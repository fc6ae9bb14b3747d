"""Table-driven: bad input to the CLI gives one line naming the problem, a non-zero exit,
no traceback, and no partial output."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO, run_cli
from nhcodegen.errors import NhError

SHIPPED = REPO / "nhcodegen" / "data" / "pendulum_state_8_22.npz"
SETPOINT = str(REPO / "examples" / "models" / "pendulum_setpoint.py")
SETPOINT_NET = str(REPO / "nhcodegen" / "data" / "pendulum_setpoint_state_8_22.npz")


def _files(tmp_path):
    (tmp_path / "truncated.npz").write_bytes(SHIPPED.read_bytes()[:4000])
    (tmp_path / "garbage.npz").write_bytes(b"\x00" * 100)
    (tmp_path / "raises.py").write_text("raise RuntimeError('model exploded')\n")
    (tmp_path / "bad_names.py").write_text(
        "import casadi as ca\nfrom nhcodegen import Problem\n"
        "def problem():\n    return Problem(name='toy', state_names=('x-1', 'v'), input_names=('u',),\n"
        "        dynamics=lambda x, u: ca.vertcat(x[1], u[0]), ts=0.1, Q=[1, 1], R=[1], x_lb=[-1, -1], x_ub=[1, 1],\n"
        "        u_lb=[-1], u_ub=[1], x_init=[0, 0])\n")
    (tmp_path / "bad_dims.py").write_text(
        "import casadi as ca\nfrom nhcodegen import Problem\n"
        "def problem():\n    return Problem(name='toy', state_names=('x', 'v'), input_names=('u',),\n"
        "        dynamics=lambda x, u: ca.vertcat(x[1], u[0], x[0]), ts=0.1, Q=[1, 1], R=[1], x_lb=[-1, -1], x_ub=[1, 1],\n"
        "        u_lb=[-1], u_ub=[1], x_init=[0, 0])\n")
    for name, dyn, extra in (("math_sin", "ca.vertcat(x[1], math.sin(x[0]) + u[0])", "x_init=[0, 0]"),
                             ("nan_part", "ca.vertcat(x[1], ca.sqrt(x[0] + 0.5) + u[0])", "x_init=[0, 0]"),
                             ("no_tail", "ca.vertcat(x[1], u[0])", "x_init=[0, 0], horizon=4, short_horizon=4"),
                             ("init_outside", "ca.vertcat(x[1], u[0])", "x_init=[2, 0]")):
        (tmp_path / f"{name}.py").write_text(
            "import math\nimport casadi as ca\nfrom nhcodegen import Problem\n"
            "def problem():\n    return Problem(name='toy', state_names=('x', 'v'), input_names=('u',),\n"
            f"        dynamics=lambda x, u: {dyn}, ts=0.1, Q=[1, 1], R=[1], x_lb=[-1, -1], x_ub=[1, 1],\n"
            f"        u_lb=[-1], u_ub=[1], {extra})\n")
    (tmp_path / "notadir").write_text("x")
    (tmp_path / "nomanifest").mkdir()
    (tmp_path / "badmanifest").mkdir()
    (tmp_path / "badmanifest" / "manifest.json").write_text("{broken")
    (tmp_path / "data.npz").write_bytes(b"PK\x03\x04 not really")
    (tmp_path / "exits.py").write_text("import sys\nsys.exit(0)\n")
    (tmp_path / "adir").mkdir()
    for name, content in (("listmanifest", "[1, 2]"), ("nohash", json.dumps({"settings": {}, "ocp": {}, "files": {}}))):
        (tmp_path / name).mkdir()
        (tmp_path / name / "manifest.json").write_text(content)


CASES = [
    # (id, argv, fragment of the one-line message, path that must not exist afterwards)
    ("corrupt network", ["simulate", "--controller", "nh", "--model", "{t}/garbage.npz"], "not a readable .npz network", None),
    ("truncated network", ["build", "--model", "{t}/truncated.npz", "-o", "{t}/out1"], "not a readable .npz network", "{t}/out1"),
    ("missing network", ["build", "--model", "{t}/nope.npz", "-o", "{t}/out2"], "does not exist", "{t}/out2"),
    ("network/horizon mismatch", ["build", "--horizon", "8", "--tail", "20", "-o", "{t}/out3"], "no shipped state network", "{t}/out3"),
    ("tail longer than the network", ["simulate", "--controller", "nh", "--tail", "30", "--model", str(SHIPPED)], "maps 4 -> 88", None),
    ("horizon 0", ["simulate", "--horizon", "0"], "--horizon 0", None),
    ("negative horizon", ["build", "--controller", "short", "--horizon", "-4", "-o", "{t}/out4"], "--horizon -4", "{t}/out4"),
    ("negative tail", ["simulate", "--controller", "nh", "--tail", "-1"], "--tail -1", None),
    ("tail on baseline", ["build", "--controller", "baseline", "--tail", "3", "-o", "{t}/out5"], "--tail 3", "{t}/out5"),
    ("gamma larger than a bound", ["datagen", "--gamma", "2.5", "--samples", "10", "--val", "2", "-o", "{t}/d1.npz"], "--gamma 2.5", "{t}/d1.npz"),
    ("negative gamma", ["datagen", "--gamma", "-0.1", "--samples", "10", "--val", "2", "-o", "{t}/d2.npz"], "--gamma -0.1", "{t}/d2.npz"),
    ("zero samples", ["datagen", "--samples", "0", "-o", "{t}/d3.npz"], "--samples 0", "{t}/d3.npz"),
    ("model file that raises", ["simulate", "--problem", "{t}/raises.py"], "RuntimeError: model exploded", None),
    ("non-identifier state name", ["build", "--problem", "{t}/bad_names.py", "--controller", "short", "-o", "{t}/out6"],
     "'x-1' is not a valid identifier", "{t}/out6"),
    ("wrong dynamics dimension", ["simulate", "--problem", "{t}/bad_dims.py"], "must return 2 derivatives", None),
    ("missing model file", ["simulate", "--problem", "{t}/absent.py"], "no such file", None),
    ("unwritable output", ["build", "--controller", "short", "-o", "{t}/notadir/sub"], "cannot create the output directory", None),
    ("output is a file", ["build", "--controller", "short", "-o", "{t}/notadir"], "exists and is not a directory", None),
    ("data output in a file", ["datagen", "--samples", "5", "--val", "1", "-o", "{t}/notadir/d.npz"], "is a file, not a directory", None),
    ("corrupt data file", ["train", "--data", "{t}/data.npz", "-o", "{t}/models"], "not a readable nhcodegen data set", "{t}/models"),
    ("missing data file", ["train", "--data", "{t}/none.npz", "-o", "{t}/models2"], "does not exist", "{t}/models2"),
    ("build dir without manifest", ["verify", "{t}/nomanifest"], "no manifest.json", None),
    ("corrupt manifest", ["simulate", "--backend", "c", "--build", "{t}/badmanifest"], "manifest.json is corrupt", None),
    ("c backend without build", ["simulate", "--backend", "c"], "--build DIR", None),
    ("bad hidden layers", ["train", "--data", "{t}/data.npz", "--hidden", "32,,32"], "--hidden", None),
    ("zero steps", ["simulate", "--steps", "0"], "--steps 0", None),
    ("math.sin on a symbol", ["simulate", "--problem", "{t}/math_sin.py"], "use CasADi functions", None),
    ("dynamics NaN in part of the box", ["build", "--problem", "{t}/nan_part.py", "--controller", "short", "-o", "{t}/out8"],
     "problem.dynamics: is not finite at x = [", "{t}/out8"),
    ("x_init outside the state box", ["simulate", "--problem", "{t}/init_outside.py"], "problem.x_init: x = 2 lies outside", None),
    ("datagen default tail empty", ["datagen", "--problem", "{t}/no_tail.py", "--samples", "5", "-o", "{t}/d4.npz"],
     "leaves no tail", "{t}/d4.npz"),
    ("model file that exits", ["simulate", "--problem", "{t}/exits.py"], "called sys.exit(0)", None),
    ("model file that exits (build)", ["build", "--problem", "{t}/exits.py", "-o", "{t}/out9"], "called sys.exit(0)", "{t}/out9"),
    ("manifest that is a list", ["verify", "{t}/listmanifest"], "not an nhcodegen manifest", None),
    ("manifest without input_hash", ["simulate", "--backend", "c", "--build", "{t}/nohash"], "no valid 'input_hash'", None),
    ("report --steps 0", ["report", "{t}/nomanifest", "--steps", "0", "-o", "{t}/rep"], "--steps 0", "{t}/rep"),
    ("robustness --steps 0", ["robustness", "--steps", "0", "-o", "{t}/rob"], "--steps 0", "{t}/rob"),
    ("robustness --starts 0", ["robustness", "--starts", "0", "-o", "{t}/rob2"], "--starts 0", "{t}/rob2"),
    ("plot where a file is the parent", ["simulate", "--steps", "2", "--plot", "{t}/notadir/p.png"], "is a file, not a directory", None),
    ("plot into a directory", ["simulate", "--steps", "2", "--plot", "{t}/adir"], "is a directory", None),
    ("plot with an unknown format", ["simulate", "--steps", "2", "--plot", "{t}/p.xyz"], "choose a file name ending in", "{t}/p.xyz"),
    ("scheduler not a url", ["reproduce", "--quick", "--scheduler", "not a url", "-o", "{t}/rp"], "not a scheduler address", "{t}/rp"),
    ("missing --reuse", ["reproduce", "--quick", "--reuse", "{t}/nothere", "-o", "{t}/rp2"], "--reuse", "{t}/rp2"),
    ("train --workers 0", ["train", "--data", "{t}/data.npz", "--workers", "0", "-o", "{t}/m3"], "--workers 0", "{t}/m3"),
    ("datagen into an existing directory", ["datagen", "--samples", "5", "--val", "1", "-o", "{t}/adir"], "is a directory", None),
    *[(f"-o with {c!r}", ["build", "--controller", "short", "-o", f"{{t}}/a{c}b"], "CMake and make cannot handle", f"{{t}}/a{c}b")
      for c in (";", '"', "#", "|", "\\")],
    ("robustness -o with ';'", ["robustness", "--controllers", "short", "--starts", "1", "-o", "{t}/r;b"], "CMake and make", "{t}/r;b"),
    ("reproduce -o with '#'", ["reproduce", "--quick", "-o", "{t}/r#b"], "CMake and make", "{t}/r#b"),
    ("bench -o with '|'", ["bench", "-o", "{t}/r|b"], "CMake and make", "{t}/r|b"),
    # sizes: each bound named with the variable that lifts it, refused before any work
    ("simulate --horizon 1000000", ["simulate", "--horizon", "1000000"], "NHCODEGEN_MAX_HORIZON=1000000", None),
    ("build --horizon 100000", ["build", "--controller", "baseline", "--horizon", "100000", "-o", "{t}/big"],
     "the limit 1000", "{t}/big"),
    ("train --hidden 100000000", ["train", "--data", "{t}/data.npz", "--hidden", "100000000", "-o", "{t}/m4"],
     "NHCODEGEN_MAX_HIDDEN", "{t}/m4"),
    ("datagen --samples 1e9", ["datagen", "--samples", "1000000000", "-o", "{t}/d5.npz"], "NHCODEGEN_MAX_SAMPLES", "{t}/d5.npz"),
    ("simulate --steps 1e7", ["simulate", "--steps", "10000000"], "NHCODEGEN_MAX_STEPS", None),
    ("robustness --starts 1e7", ["robustness", "--starts", "10000000", "-o", "{t}/rob3"], "NHCODEGEN_MAX_STARTS", "{t}/rob3"),
    ("negative seed", ["datagen", "--seed", "-1", "--samples", "5", "--val", "1", "-o", "{t}/d6.npz"], "--seed -1", "{t}/d6.npz"),
    ("negative seed (robustness)", ["robustness", "--seed", "-1", "-o", "{t}/rob4"], "--seed -1", "{t}/rob4"),
    ("train --batch-size 0", ["train", "--data", "{t}/data.npz", "--batch-size", "0", "-o", "{t}/m5"], "--batch-size 0", "{t}/m5"),
    ("bench --steps 1e7", ["bench", "--steps", "10000000", "-o", "{t}/bench"], "NHCODEGEN_MAX_STEPS", "{t}/bench"),
    ("bench --time-limit 0", ["bench", "--time-limit", "0", "-o", "{t}/tl"], "--time-limit 0.0: must be a positive", "{t}/tl"),
    ("bench --time-limit nan", ["bench", "--time-limit", "nan", "-o", "{t}/tl2"], "--time-limit nan", "{t}/tl2"),
    ("bench --starts 1e7", ["bench", "--time-limit", "0.01", "--starts", "10000000", "-o", "{t}/tl3"], "NHCODEGEN_MAX_STARTS", "{t}/tl3"),
    ("rti with parameters", ["build", "--solver", "rti", "--problem", SETPOINT,
                             "-o", "{t}/rtip"], "--solver rti: the pure-C controller has no run-time parameters", "{t}/rtip"),
    ("missing IPOPT", ["build", "--controller", "short", "-o", "{t}/out7"], "IPOPT headers not found", "{t}/out7"),
    # run-time parameters
    ("--param outside its box", ["simulate", "--problem", SETPOINT, "--param", "p_ref=1.5@3"], "outside its box [-1, 1]", None),
    ("--param NaN", ["simulate", "--problem", SETPOINT, "--param", "p_ref=nan@1"], "not a finite number", None),
    ("--param unknown name", ["simulate", "--problem", SETPOINT, "--param", "p_ref=0.2@1,p_x=0.5"], "has no parameter 'p_x'", None),
    ("--param malformed", ["simulate", "--problem", SETPOINT, "--param", "p_ref:0.5"], "expected NAME=VALUE", None),
    ("--param without parameters", ["simulate", "--param", "p_ref=0.5"], "has no run-time parameters", None),
    ("robustness --param outside its box", ["robustness", "--problem", SETPOINT, "--param", "p_ref=2", "-o", "{t}/rob5"],
     "outside its box", "{t}/rob5"),
    ("network without parameters, problem with", ["simulate", "--problem", SETPOINT, "--controller", "nh", "--model", str(SHIPPED)],
     "was trained without parameters, problem 'pendulum_setpoint' has p_ref", None),
    ("network with parameters, problem without", ["build", "--problem", "pendulum", "--model", SETPOINT_NET, "-o", "{t}/out10"],
     "was trained with parameters p_ref, problem 'pendulum' has none", "{t}/out10"),
]


@pytest.mark.parametrize("case, argv, fragment, absent", CASES, ids=[c[0] for c in CASES])
def test_bad_cli_input(tmp_path, case, argv, fragment, absent):
    _files(tmp_path)
    env = {"NHMPC_IPOPT_INCLUDE_DIR": str(tmp_path / "no-ipopt")} if case == "missing IPOPT" else None
    args = [a.format(t=tmp_path) for a in argv]
    if env:
        os.environ.update(env)
    try:
        proc = run_cli(*args)
    finally:
        for k in env or {}:
            os.environ.pop(k)
    assert proc.returncode != 0, proc.stdout
    lines = [line for line in proc.stderr.strip().splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert fragment in lines[0], lines[0]
    assert "Traceback" not in proc.stderr
    if absent:
        assert not Path(absent.format(t=tmp_path)).exists()
    # nothing half-written beside the outputs (temporary files are dot-prefixed)
    assert not [p for p in tmp_path.rglob(".*") if p.is_file() or p.is_dir()], list(tmp_path.rglob(".*"))


def test_disk_full_leaves_no_partial_file(tmp_path, monkeypatch):
    """Simulated ENOSPC while a network is written: a one-line NhError, no file, no temp file."""
    import errno
    import zipfile

    from nhcodegen.network import load_network

    net = load_network(SHIPPED)

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(zipfile.ZipFile, "writestr", full)
    with pytest.raises(NhError) as exc:
        net.save(tmp_path / "net.npz")
    assert "No space left on device" in str(exc.value) and "\n" not in str(exc.value)
    assert list(tmp_path.iterdir()) == []


def test_disk_full_during_datagen_write(tmp_path, monkeypatch):
    import errno

    from nhcodegen import files

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(files.np.lib.format, "write_array", full)
    with pytest.raises(NhError, match="No space left"):
        files.savez_deterministic(tmp_path / "d.npz", {"a": np.zeros(3)})
    assert list(tmp_path.iterdir()) == []


def _one_line_error(proc, fragment):
    assert proc.returncode != 0, proc.stdout
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and fragment in lines[0], proc.stderr


def _rehash(build):
    """Make the manifest agree with the files on disk: a consistent lie, not a corrupt file."""
    import hashlib

    path = build / "manifest.json"
    man = json.loads(path.read_text())
    for table in ("files", "artifact_digests"):
        for name in man.get(table, {}):
            man[table][name] = hashlib.sha256((build / name).read_bytes()).hexdigest()
    path.write_text(json.dumps(man))


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("_cffi"))
    return dst


def test_damaged_files_in_the_module_cache_are_made_again(tmp_path, short_build):
    """The cffi module cut short (a full disk, a killed copy: loading it would be a bus error) and
    the shared runtime library beside it overwritten: the next run drops both, links them again
    from the build, and the controller loads."""
    import shutil

    from nhcodegen.bind import _intact_elf

    build = tmp_path / "b"
    shutil.copytree(short_build, build)  # with its _cffi cache: the module and its runtime library
    runtime = list((build / "_cffi").glob("libnhmpc_runtime_*.so"))
    module = list((build / "_cffi").glob("_nhmpc_*.so"))
    assert len(runtime) == 1 and len(module) == 1, list((build / "_cffi").iterdir())
    runtime[0].write_bytes(b"not a shared library")
    with open(module[0], "r+b") as f:
        f.truncate(8192)
    proc = run_cli("verify", build, "--steps", "3")
    assert proc.returncode == 0, proc.stderr
    for lib in (*runtime, *module):
        assert lib.is_file() and _intact_elf(lib), lib


def test_damaged_builds_are_refused_in_one_line(tmp_path, short_build):
    """Empty library under a manifest that agrees with it, another build's files under this
    manifest, a file name with '/' in the manifest: each a one-line error from verify."""
    empty = _copy(short_build, tmp_path / "empty")
    (empty / "libnhmpc.a").write_bytes(b"")
    _rehash(empty)
    _one_line_error(run_cli("verify", empty, "--steps", "3"), "does not load")
    assert not list((empty / "_cffi").glob("*.so")), "a module that cannot load stays in the cache"

    other = tmp_path / "other"
    run_cli("build", "--controller", "short", "--horizon", "5", "-o", other, check=True)
    mixed = _copy(short_build, tmp_path / "mixed")
    for f in other.iterdir():
        if f.suffix in (".c", ".h", ".cpp", ".a"):
            (mixed / f.name).write_bytes(f.read_bytes())
    _rehash(mixed)
    _one_line_error(run_cli("verify", mixed, "--steps", "3"), "the manifest says")
    _one_line_error(run_cli("simulate", "--backend", "c", "--build", mixed, "--steps", "3"), "the manifest says")

    slash = _copy(short_build, tmp_path / "slash")
    man = json.loads((slash / "manifest.json").read_text())
    man["files"]["../nhmpc.c"] = man["files"].pop("nhmpc.c")
    (slash / "manifest.json").write_text(json.dumps(man))
    _one_line_error(run_cli("verify", slash, "--steps", "3"), "invalid file name '../nhmpc.c'")


def test_build_over_a_taken_backup_name(tmp_path):
    """A stale .NAME.old.PID (a killed run of the same pid) neither blocks the swap nor is touched."""
    from nhcodegen.build import build
    from nhcodegen.codegen import BuildSettings
    from nhcodegen.problem import load_problem

    out = tmp_path / "s"
    settings = BuildSettings("short", 4, 0, load_problem("pendulum"), None)
    build(settings, out)
    stale = tmp_path / f".s.old.{os.getpid()}"  # the name the swap used to take
    stale.mkdir()
    (stale / "f").write_text("stale")
    result = build(settings, out, force=True)
    assert not result["skipped"] and (out / "libnhmpc.a").is_file()
    assert (stale / "f").read_text() == "stale"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["s", stale.name])


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only directory")
def test_plot_into_read_only_directory_refused_before_the_run(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        _one_line_error(run_cli("simulate", "--steps", "2", "--plot", ro / "p.png"), "cannot write in")
    finally:
        ro.chmod(0o755)


def test_size_limit_lifted_by_its_variable(monkeypatch):
    from nhcodegen import limits

    with pytest.raises(NhError, match="NHCODEGEN_MAX_HORIZON=2000"):
        limits.check("horizon", 2000)
    monkeypatch.setenv("NHCODEGEN_MAX_HORIZON", "2000")
    assert limits.check("horizon", 2000) == 2000
    monkeypatch.setenv("NHCODEGEN_MAX_HORIZON", "lots")
    with pytest.raises(NhError, match="must be an integer"):
        limits.check("horizon", 5)
    for size, (low, high, what) in limits.LIMITS.items():
        assert low <= high and what, size
        with pytest.raises(NhError, match="must be"):
            limits.check(size, low - 1)
