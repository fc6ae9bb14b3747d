import json
import sys

import pytest

from conftest import REPO, run_cli

SUMMARY_KEYS = {"controller", "backend", "horizon", "tail", "steps", "steps_taken", "feasible", "first_failure_step",
                "cost", "solve_ms", "iterations", "max_bound_violation", "final_state"}


def test_simulate_json_summary(baseline_loop, short_loop):
    """``simulate --json`` (conftest runs it once for the suite; tests/test_closed_loop.py checks the paper's figures)."""
    for s, controller in ((baseline_loop, "baseline"), (short_loop, "short")):
        assert SUMMARY_KEYS <= s.keys()
        assert set(s["solve_ms"]) >= {"median", "p95", "max", "mean"} and set(s["iterations"]) >= {"total", "max"}
        assert s["controller"] == controller and s["backend"] == "python" and s["steps"] == 250
        assert s["solve_ms"]["n"] == s["steps_taken"] + (0 if s["feasible"] else 1)


def test_simulate_text_summary_and_plot(tmp_path):
    png = tmp_path / "fig.png"
    proc = run_cli("simulate", "--controller", "short", "--steps", 80, "--plot", png, check=True)
    assert "INFEASIBLE at step 69 (t = 1.38 s)" in proc.stdout
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_second_model_through_simulate():
    model = REPO / "examples" / "models" / "torque_pendulum.py"
    s = json.loads(run_cli("simulate", "--problem", model, "--controller", "short", "--json", check=True).stdout)
    assert s["problem"] == "torque_pendulum" and s["horizon"] == 15 and s["steps_taken"] == 120


@pytest.mark.parametrize("command", ["simulate", "datagen", "train", "build"])
def test_help_shows_defaults(command):
    proc = run_cli(command, "--help", check=True)
    assert "default" in proc.stdout


@pytest.mark.parametrize("args, fragment", [
    (["simulate", "--horizon", "0"], "--horizon 0"),
    (["simulate", "--steps", "-3"], "--steps -3"),
    (["simulate", "--controller", "short", "--tail", "5"], "--tail 5"),
    (["simulate", "--problem", "nope.py"], "no such file"),
    (["simulate", "--controller", "nh", "--model", "/nonexistent.npz"], "does not exist"),
    (["simulate", "--backend", "c"], "--build DIR"),
    (["simulate", "--backend", "c", "--build", "/nonexistent"], "no manifest.json"),
    (["datagen", "--gamma", "3", "-o", "/tmp/never.npz"], "--gamma 3"),
    (["train", "--data", "/nonexistent.npz"], "does not exist"),
    (["build", "--horizon", "-1"], "--horizon -1"),
])
def test_bad_input_one_line_error_nonzero_exit(args, fragment):
    proc = run_cli(*args)
    assert proc.returncode != 0
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert fragment in lines[0] and "Traceback" not in proc.stderr


def test_unknown_controller_is_rejected_by_argparse():
    proc = run_cli("simulate", "--controller", "magic")
    assert proc.returncode == 2 and "invalid choice" in proc.stderr


def test_library_errors_speak_the_library_and_the_cli_maps_them_to_flags():
    """A Python user is told about the argument they passed; a CLI user about the flag."""
    from nhcodegen.errors import NhError
    from nhcodegen.ocp import OCPSpec

    with pytest.raises(NhError) as err:
        OCPSpec("nh", 8, 0)
    assert str(err.value).startswith("tail 0:") and "--" not in str(err.value)
    assert err.value.as_flags().startswith("--tail 0:")
    # a multi-word argument worded as words in the message is its flag too
    words = NhError("closed-loop weight 0.0: must be a finite number > 0", args_named=("closed_loop_weight",))
    assert words.as_flags() == "--closed-loop-weight 0.0: must be a finite number > 0"
    proc = run_cli("build", "--controller", "short", "--horizon", 8, "--tail", 3, "-o", "unused")
    assert proc.returncode == 1 and "error: --tail 3: the short controller has no network stages" in proc.stderr
