import json

import numpy as np
import pytest

from nhcodegen import robustness, variants
from nhcodegen.problem import load_problem
from nhcodegen.robustness import ControllerSpec

SEED = 0  # the initial states of every test here: initial_states(problem, n, SEED)


def test_statuses_of_both_backends_map_to_the_same_causes():
    pairs = [("ok", "Solve_Succeeded", None), ("ok_acceptable", "Solved_To_Acceptable_Level", None),
             ("infeasible", "Infeasible_Problem_Detected", "infeasible"),
             ("max_iter", "Maximum_Iterations_Exceeded", "iter_limit"),
             ("max_cpu_time", "Maximum_WallTime_Exceeded", "time_limit"),
             ("numeric_error", "Invalid_Number_Detected", "numerical"),
             ("solver_failed", "Restoration_Failed", "other"),
             ("x0_out_of_bounds", "X0_Out_Of_Bounds", "x0_out")]
    for c_status, py_status, cause in pairs:
        assert robustness.cause(c_status) == robustness.cause(py_status) == cause, (c_status, py_status)


def test_horizons_are_the_problems_own():
    tp = load_problem("examples/models/torque_pendulum.py")
    assert variants.default_horizons("baseline", tp) == (60, 0)
    assert variants.default_horizons("short", tp) == (15, 0)
    assert variants.default_horizons("nh", tp) == (15, 45)
    assert variants.default_horizons("nh-soft", load_problem("pendulum")) == (8, 22)


def test_records_and_table_of_c_controllers(nh_build, pendulum, tmp_path):
    from nhcodegen.build import build
    from nhcodegen.codegen import BuildSettings

    base = tmp_path / "baseline"
    build(BuildSettings("baseline", 30, 0, "pendulum", None), base)
    specs = {"nh": ControllerSpec("nh", 8, 22, "c", str(nh_build)), "baseline": ControllerSpec("baseline", 30, 0, "c", str(base))}
    records = tmp_path / "records.jsonl"
    print(f"seed {SEED}")
    r = robustness.run(pendulum, specs, starts=3, seed=SEED, workers=2, records=records)
    lines = [json.loads(line) for line in records.read_text().splitlines()]
    assert len(lines) == 6 and {(d["label"], d["start"]) for d in lines} == {(n, i) for n in specs for i in range(3)}
    for name, runs in r["runs"].items():
        t = r["table"][name]
        assert [run["start"] for run in runs] == [0, 1, 2]
        for run in runs:
            assert run["stabilised"] == (run["final_state_norm"] < robustness.STABLE_TOL)
            assert sum(run["failures_by_cause"].values()) == run["failures"]
            assert run["feasible"] == (run["failures"] == 0) == (run["first_failure_cause"] is None)
            assert run["max_solve_cpu_ms"] > 0.0  # every solve is timed on the thread's CPU clock too
        assert t["median_cost"] == pytest.approx(np.median([run["cost"] for run in runs]))
        assert t["max_solve_cpu_ms"] == max(run["max_solve_cpu_ms"] for run in runs)
        assert t["stabilised_rate"] == np.mean([run["stabilised"] for run in runs])
        assert t["failed_solves"] == {c: sum(run["failures_by_cause"][c] for run in runs) for c in robustness.CAUSES}
        assert t["inputs_always_in_bounds"] and t["states_in_bounds_after_success"], name
    # the N = 30 baseline swings the pole up from each of these starts
    assert r["table"]["baseline"]["stabilised_starts"] == [0, 1, 2]
    np.testing.assert_array_equal([run["x0"] for run in r["runs"]["nh"]], robustness.initial_states(pendulum, 3, SEED))
    text = robustness.format_table(r)
    assert f"(seed {SEED})" in text and "median J" in text and str(records) in text


def test_python_and_c_agree_start_by_start(pendulum, tmp_path):
    specs = robustness.build_specs(pendulum, "pendulum", ["short"], ["c", "python"], tmp_path)
    assert sorted(specs) == ["short (8, 0) [c]", "short (8, 0) [python]"]
    print(f"seed {SEED}")
    r = robustness.run(pendulum, specs, starts=2, seed=SEED, steps=30, workers=1)
    c, py = (r["runs"][f"short (8, 0) [{b}]"] for b in ("c", "python"))
    for a, b in zip(c, py):
        assert a["failures"] == b["failures"] and a["stabilised"] == b["stabilised"]
        if a["feasible"]:
            assert a["cost"] == pytest.approx(b["cost"], rel=1e-5)
    assert r["agreement"]["short (8, 0)"]["same_stabilised_set"]


def test_soft_tail_bounds_penalise_only_the_violation(pendulum):
    import casadi as ca

    from nhcodegen.models import controller_network
    from nhcodegen.ocp import OCP, SOFT_TAIL_EPS, SOFT_TAIL_PENALTY, OCPSpec

    net = controller_network(pendulum, "nh", 8, 22, None)
    soft, free = (OCP(pendulum, OCPSpec(c, 8, 22), net) for c in ("nh-soft", "nh-nobounds"))
    assert soft.n_g == free.n_g == 4 * 9  # no tail constraint that could make the problem infeasible
    f_soft, f_free = (ca.Function("f", [o.w, o.p], [o.f]) for o in (soft, free))
    half = (pendulum.x_ub - pendulum.x_lb) / 2
    for x in (pendulum.x_init, np.array([1.99, 3.14, 10.0, 0.0])):  # the second drives the tail off the rail
        w = soft.initial_guess(x)
        tail = soft.states(w)[9:]
        v = (np.maximum(0, tail - pendulum.x_ub) + np.maximum(0, pendulum.x_lb - tail)) / half
        expected = SOFT_TAIL_PENALTY * np.sum(np.sqrt(v**2 + SOFT_TAIL_EPS**2) - SOFT_TAIL_EPS)
        assert float(f_soft(w, x)) - float(f_free(w, x)) == pytest.approx(expected, rel=1e-9, abs=1e-9)
    assert expected > 0  # the second state's predicted tail does leave the box


def test_reseed_starts_reaches_both_backends(nh_build, pendulum, tmp_path):
    """--reseed-starts K is the runtime option of every controller of the run: a C spec with 0
    makes the same loop as the controller with the option set to 0, which is not the default's
    (seed 0, start 0 re-seeds in its first steps); the Python spec takes it too; a value out of
    range is refused before anything is built."""
    from conftest import run_cli

    from nhcodegen.bind import CController
    from nhcodegen.simulate import run_closed_loop

    print(f"seed {SEED}")
    x0 = robustness.initial_states(pendulum, 1, SEED)[0]

    def iterations(c):
        return run_closed_loop(pendulum, c, steps=10, x_init=x0, stop_on_failure=False).iterations.tolist()

    off = iterations(ControllerSpec("nh-soft", 8, 22, "c", str(nh_build), reseed_starts=0).make(pendulum))
    with CController(nh_build) as c:
        default = iterations(c)
        assert c.set_option("reseed_starts", 0) == 0
        assert iterations(c) == off != default
    assert ControllerSpec("nh-soft", 8, 22, "python", reseed_starts=0).make(pendulum).reseed_starts == 0
    assert ControllerSpec("nh-soft", 8, 22, "python").make(pendulum).reseed_starts == 2
    assert ControllerSpec("baseline", 30, 0, "python").make(pendulum).reseed_starts == 0  # no network: off
    out = tmp_path / "rob"
    p = run_cli("robustness", "--reseed-starts", 5, "--starts", 2, "-o", out)
    assert p.returncode == 1 and not out.exists()
    assert p.stderr.strip().splitlines()[-1] == "nhcodegen robustness: error: --reseed-starts 5: must be an integer in [0, 4]"


def test_timing_runs_time_each_solve_as_its_fastest_run_of_the_same_loop(nh_build, pendulum, tmp_path, monkeypatch):
    """--timing-runs R: the loop runs R times and each solve is timed as its fastest run, so the
    record equals a single run's but for times no longer than that run's; a controller whose runs
    part is refused, and so is R > 1 under a time limit."""
    from conftest import run_cli

    from nhcodegen.bind import CController
    from nhcodegen.errors import NhError

    print(f"seed {SEED}")
    x0 = robustness.initial_states(pendulum, 1, SEED)[0]
    timing = ("max_solve_ms", "max_solve_cpu_ms", "max_failed_solve_ms")
    with CController(nh_build) as c:
        once = robustness.run_start(pendulum, c, x0, 20)
        calls = []
        loop = robustness.run_closed_loop

        def loop_and_keep(*args, **kwargs):
            calls.append(loop(*args, **kwargs))
            return calls[-1]

        with monkeypatch.context() as m:
            m.setattr(robustness, "run_closed_loop", loop_and_keep)
            thrice = robustness.run_start(pendulum, c, x0, 20, timing_runs=3)
        assert len(calls) == 3 and {k: v for k, v in thrice.items() if k not in timing} == \
            {k: v for k, v in once.items() if k not in timing}
        for clock, key in (("solve_time", "max_solve_ms"), ("solve_cpu_time", "max_solve_cpu_ms")):
            fastest = np.min([getattr(r, clock) for r in calls], axis=0)
            assert thrice[key] == pytest.approx(fastest.max() * 1e3) and fastest.max() <= getattr(calls[0], clock).max()
            assert (fastest > 0).all()  # every solve timed on both clocks
        with pytest.raises(NhError, match="--timing-runs 0: must be a positive integer"):
            robustness.run_start(pendulum, c, x0, 5, timing_runs=0)

        class Drifting:  # a controller whose second loop differs from its first
            name, backend, loops = "drifting", "c", 0

            def reset(self):
                self.loops += 1
                c.reset()

            def __call__(self, x):
                u, info = c(x)
                return u + 1e-3 * (self.loops > 1), info

        with pytest.raises(NhError, match="made different solves"):
            robustness.run_start(pendulum, Drifting(), x0, 5, timing_runs=2)
    out = tmp_path / "rob"
    p = run_cli("robustness", "--timing-runs", 2, "--max-wall-time", 0.02, "--starts", 2, "-o", out)
    assert p.returncode == 1 and not out.exists()
    assert "--timing-runs 2: drop --max-wall-time" in p.stderr.strip().splitlines()[-1]
