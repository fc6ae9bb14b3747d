"""scripts/costlier_starts.py: why a network controller's closed loop costs more than the baseline's."""

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO

from nhcodegen.problem import load_problem
from nhcodegen.robustness import initial_parameters, initial_states

SCRIPT = REPO / "scripts" / "costlier_starts.py"


def _records(path, problem, seed, starts, horizon, tail, costs=(2.0, 1.0)):
    """The two records of each start as nhcodegen robustness writes them (only what the script reads)."""
    x0s = initial_states(problem, max(starts) + 1, seed)
    p0s = initial_parameters(problem, max(starts) + 1, seed)
    rows = []
    for start in starts:
        extra = {} if p0s is None else {"p0": p0s[start].tolist()}
        rows += [{"start": start, "controller": "nh-soft", "backend": "c", "horizon": horizon, "tail": tail, "model": None,
                  "x0": x0s[start].tolist(), "cost": costs[0], **extra},
                 {"start": start, "controller": "baseline", "backend": "c", "horizon": horizon + tail, "tail": 0,
                  "model": None, "x0": x0s[start].tolist(), "cost": costs[1], **extra}]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def _run(*argv):
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, argv)], capture_output=True, text=True, timeout=600)


def test_a_worse_minimum_and_a_network_error_are_named_with_their_numbers(tmp_path):
    """Start 60 of seed 8 and start 9 of seed 7 on the pendulum (shipped network, nh-soft). At 60 the
    first solve from x0 ends at an NH objective above the one it reaches from the baseline's plan,
    and that minimum is truly the worse plan too. At 9 the NH objective is lowest at the
    controller's plan, which is truly the worse one: the network prices the baseline's tail too
    high, its own a little too low; the baseline's plan priced with the true tail costs what the
    baseline's own solve does."""
    pendulum = load_problem("pendulum")
    print("seeds 8 (start 60) and 7 (start 9)")
    rows = [_records(tmp_path / f"seed{seed}.jsonl", pendulum, seed, [start], 8, 22).read_text()
            for seed, start in ((8, 60), (7, 9))]
    records = tmp_path / "records.jsonl"
    records.write_text("".join(rows))
    out = tmp_path / "why.json"
    proc = _run(records, "--starts", "60,9", "--steps", 3, "--json", out)
    assert proc.returncode == 0, proc.stderr
    found = {f["start"]: f for f in json.loads(out.read_text())["starts"]}
    first, net = found[60], found[9]
    assert first["cause"] == "first solve" and first["step"] == 0
    own, base = first["own_plan"], first["baseline_plan"]
    assert first["nh_from_baseline_plan"] < 0.98 * own["nh_objective"]  # the script's tolerance, 2 %
    assert own["true_objective"] > base["true_objective"]  # the minimum it kept is the worse plan too
    assert net["cause"] == "network error" and net["step"] <= 2
    own, base = net["own_plan"], net["baseline_plan"]
    assert own["nh_objective"] < base["nh_objective"] and own["true_objective"] > base["true_objective"]
    assert base["nh_objective"] - base["true_objective"] > own["true_objective"] - own["nh_objective"] > 0
    assert net["larger_error"] == "pessimistic at the baseline's x_M"
    assert abs(base["true_objective"] - net["baseline_objective"]) < 0.02 * net["baseline_objective"]
    assert "first solve 1, warm solve 0, network error 1" in proc.stdout
    assert "pessimistic at the baseline's x_M 1, optimistic at its own 0" in proc.stdout


@pytest.mark.parametrize("model, horizon, tail", [("planar_quadrotor.py", 6, 14), ("pendulum_setpoint.py", 8, 22)])
def test_the_prices_of_both_plans_on_a_model_with_two_inputs_or_parameters(tmp_path, model, horizon, tail):
    """The two-input quadrotor (hover thrust as its reference input) and the setpoint pendulum (its
    parameters drawn per start): with no tolerance the first step is reported, and the NH
    objective the script prices the controller's plan at is the one its solver reported, so the
    plan, its parameters and the network's tail are the controller's own."""
    seed = 1
    print(f"seed {seed}")
    problem = load_problem(str(REPO / "examples" / "models" / model))
    records = _records(tmp_path / "records.jsonl", problem, seed, [3], horizon, tail)
    out = tmp_path / "why.json"
    proc = _run(records, "--problem", REPO / "examples" / "models" / model, "--steps", 1, "--tol", 0, "--json", out)
    assert proc.returncode == 0, proc.stderr
    (found,) = json.loads(out.read_text())["starts"]
    assert found["step"] == 0 and found["cause"] in ("first solve", "network error")
    own, base = found["own_plan"], found["baseline_plan"]
    assert own["nh_objective"] == pytest.approx(found["own_solver_objective"], rel=1e-9)
    for plan in (own, base):
        assert np.isfinite(plan["true_objective"]) and 0 < plan["network_tail"] < plan["nh_objective"]


def test_records_without_a_baseline_are_refused_in_one_line(tmp_path):
    records = tmp_path / "records.jsonl"
    records.write_text(json.dumps({"start": 0, "controller": "nh-soft", "backend": "c", "horizon": 8, "tail": 22,
                                   "model": None, "x0": [0, 3.1, 0, 0], "cost": 1.0}) + "\n")
    proc = _run(records, "--json", tmp_path / "out.json")
    assert proc.returncode == 1 and "run nhcodegen robustness --controllers nh-soft,baseline" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and not (tmp_path / "out.json").exists()
    both = _records(tmp_path / "both.jsonl", load_problem("pendulum"), 0, [0], 8, 22)
    for argv, message in (([tmp_path / "none.jsonl"], "cannot read it"), ([both, "--starts", "3,x"], "--starts 3,x"),
                          ([both, "--problem", tmp_path / "no_model.py"], "no such file")):
        proc = _run(*argv, "--json", tmp_path / "out.json")
        assert proc.returncode == 1 and message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "out.json").exists()
