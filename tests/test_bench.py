"""The bench runs and its output is well formed (its numbers are not asserted: no timed tests)."""

import json
import math

import numpy as np
import pytest

from conftest import REPO, run_cli


def test_bench_json_is_well_formed(tmp_path):
    shipped = REPO / "nhcodegen" / "data" / "pendulum_state_8_22.npz"
    proc = run_cli("bench", "--steps", 15, "--datagen-samples", 40, "--train-epochs", 2, "-o", tmp_path / "b", "--json",
                   "--problem", "pendulum", "--model", shipped, "--instructions", check=True, timeout=900)
    r = json.loads(proc.stdout)
    assert r["problem"] == "pendulum" and r["horizons"] == {"N": 30, "M": 8} and r["model"] == str(shipped)
    # the IPOPT floor: per step the solve minus the time in the generated functions
    assert set(r["ipopt_floor"]) == {"c_nh", "c_baseline"}
    for name, f in r["ipopt_floor"].items():
        assert 0 < f["floor_ms"]["median"] <= r["closed_loops"][name]["solve_ms"]["median"], name
        assert 0 < f["function_share"] < 1 and f["functions_ms"]["median"] > 0, name
    assert set(r["closed_loops"]) == {"c_nh", "c_nh_primal", "c_nh_mumps", "c_nh_mumps_primal", "c_baseline",
                                      "c_baseline_primal", "c_baseline_mumps", "python_baseline", "c_nh_tol6",
                                      "python_baseline_tol6", "c_nh_rows", "c_nh_rti", "c_nh_sqp", "c_baseline_rti",
                                      "c_baseline_sqp", "c_nh_soft"}
    for name, c in r["closed_loops"].items():
        s = c["solve_ms"]
        assert c["steps"] == 15 and 0 < s["median"] <= s["p95"] <= s["p99"] <= s["max"], name
        assert s["max_after_first"] <= s["max"]
        assert c["iterations"] > 0 and math.isfinite(c["cost"])
    loops = r["closed_loops"]
    # the same controller whatever the warm start and linear solver: the closed loops agree
    for a, b in (("c_nh", "c_nh_primal"), ("c_nh", "c_nh_mumps"), ("c_nh_primal", "c_nh_mumps_primal"),
                 ("c_baseline", "c_baseline_primal"), ("c_baseline", "c_baseline_mumps"), ("c_baseline_primal", "python_baseline"),
                 ("c_nh", "c_nh_tol6"), ("python_baseline", "python_baseline_tol6"), ("c_nh", "c_nh_rows"),
                 ("c_nh", "c_nh_sqp"), ("c_baseline", "c_baseline_sqp"),  # SQP to convergence: the same optimum
                 ("c_nh", "c_nh_soft")):  # the default's soft tail bounds are inactive on the swing-up
        assert abs(loops[a]["cost"] - loops[b]["cost"]) < 1e-6 * loops[b]["cost"], (a, b)
    # the dual warm start takes fewer IPOPT iterations than the primal one
    assert loops["c_nh"]["iterations"] < loops["c_nh_primal"]["iterations"]
    assert all(v > 0 for v in r["ratios"].values())
    assert {"c_baseline_over_c_nh", "c_baseline_over_c_nh_soft", "c_nh_soft_over_c_nh"} <= set(r["ratios"])
    assert set(r["datagen"]) == {"c", "python"} and r["training"]["epochs"] == 2
    assert all(d["samples"] == 40 and d["projected"] and d["seconds"] > 0 for d in r["datagen"].values())
    assert r["build_from_scratch_s"] > 0 and r["machine"]["cores"] >= 1
    # the network at zero cost: the short controller and the baseline solved at the nh's 15 states
    ceiling = r["network_ceiling"]
    per = ceiling["per_iteration_ms"]
    assert ceiling["steps"] == 15 and set(per) == {"c_nh", "c_baseline", "c_short"} and all(v > 0 for v in per.values())
    assert ceiling["baseline_over_free"] == per["c_baseline"] / per["c_short"]
    assert ceiling["network_terms_per_iteration_ms"] == per["c_nh"] - per["c_short"]
    # instructions per warm solve (callgrind): every C build, the pure-C solvers far below IPOPT's
    ins = r["instructions"]
    assert ins["steps"] == 15 and set(ins["per_warm_solve"]) == {"c_nh", "c_baseline", "c_nh_rti", "c_baseline_rti",
                                                                 "c_nh_sqp", "c_baseline_sqp", "c_nh_soft"}
    per = ins["per_warm_solve"]
    assert 0 < per["c_nh_rti"] < per["c_nh_sqp"] < per["c_nh"] and 0 < per["c_baseline_rti"] < per["c_baseline"]
    assert ins["ratios"] == {f"{a}_over_{b}": per[a] / per[b] for a, b in
                             (("c_baseline", "c_nh"), ("c_baseline", "c_nh_soft"), ("c_baseline_rti", "c_nh_rti"),
                              ("c_baseline_sqp", "c_nh_sqp"))}
    # the table of a result read back, with a loop that stopped at its first solve (no largest
    # solve after it): printed with a dash, not a crash
    from nhcodegen.bench import format_table

    loops["c_nh_rti"]["solve_ms"]["max_after_first"] = None
    row = next(line for line in format_table(r).splitlines() if line.startswith("c_nh_rti "))
    assert row.split()[5] == "-"
    assert "c_baseline_rti_over_c_nh_rti" in format_table(r).split("instructions per warm solve")[1]
    assert f"c_baseline / c_short {ceiling['baseline_over_free']:.2f}x" in format_table(r)
    text = run_cli("bench", "--steps", 0).stderr
    assert "--steps 0" in text
    one = run_cli("bench", "--steps", 1, "--instructions", "-o", tmp_path / "one")
    assert one.returncode != 0 and "needs at least 2" in one.stderr and not (tmp_path / "one").exists()


def test_scaling_only_takes_the_horizons_from_each_network(tmp_path):
    shipped = REPO / "nhcodegen" / "data" / "pendulum_state_8_22.npz"
    wrong = run_cli("bench", "--scaling-only", "--scaling", f"40={shipped}", "-o", tmp_path / "w")
    assert wrong.returncode != 0 and "M = 8, tail 22, not a full horizon of N = 40" in wrong.stderr
    assert not (tmp_path / "w").exists()  # refused before any build
    full = run_cli("bench", "--scaling", f"40={shipped}", "-o", tmp_path / "f", timeout=120)
    assert full.returncode != 0 and "not a full horizon of N = 40" in full.stderr  # the whole bench too, before its loops
    assert not (tmp_path / "f").exists()
    assert "needs --scaling" in run_cli("bench", "--scaling-only", "-o", tmp_path / "n").stderr
    proc = run_cli("bench", "--scaling-only", "--scaling", f"30={shipped}", "--steps", 6, "-o", tmp_path / "s", "--json",
                   check=True)
    (row,) = json.loads(proc.stdout)["horizon_scaling"]
    assert (row["N"], row["M"]) == (30, 8) and row["ratio"] > 0
    for name in ("c_baseline", "c_nh"):
        assert row[name]["feasible"] and row[name]["iterations"] > 0 and 0 < row[name]["floor_median_ms"] <= row[name]["median_ms"]
    assert row["c_nh"]["cost"] != row["c_baseline"]["cost"]


@pytest.fixture(scope="module")
def time_limit_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("time_limit") / "tl"


def test_time_limit_study_bounds_every_solve(time_limit_dir):
    """bench --time-limit: every solve returned within the limit plus two time-check gaps (the
    identity the controller's time checks guarantee), and the figures add up."""
    proc = run_cli("bench", "--time-limit", 0.002, "--starts", 40, "--seed", 3, "--controller", "baseline",
                   "-o", time_limit_dir, "--json", check=True, timeout=900)
    r = json.loads(proc.stdout)
    print(f"seed {r['seed']}: statuses {r['statuses']}")
    assert r["clock"] == "wall" and r["starts"] == 40 and sum(r["statuses"].values()) == 40
    assert r["past_limit"] > 0 and r["statuses"].get("max_cpu_time", 0) > 0  # the limit acted
    assert r["within_bound"] == 40
    assert 0 < r["gap_ms"]["median"] <= r["gap_ms"]["p99_9"] <= r["gap_ms"]["max"]


def test_time_limit_study_sets_apart_the_solves_switched_out(time_limit_dir, monkeypatch):
    """The context switches of the thread are read before and after each solve and after the
    unit of work that follows it: a switch inside a solve sets that solve apart, a switch inside
    the unit sets the unit apart, and neither touches the other (scripted switch counts, the
    build of the test above)."""
    from nhcodegen import bench
    counts = []
    for i in range(40):
        base = 100 * i
        after = base + (1 if i % 4 == 1 else 0)
        counts += [base, after, after + (1 if i % 5 == 2 else 0)]
    sequence = iter(counts)
    monkeypatch.setattr(bench, "thread_context_switches", lambda: next(sequence))
    r = bench.time_limit_study(time_limit_dir, 0.002, 40, seed=3, controller="baseline", progress=False)
    assert r["switched_out"] == 10 and r["unswitched"]["solves"] == 30
    assert r["machine_stall"]["units"] == 32 and r["machine_stall"]["unit_min_us"] > 0
    text = bench.format_time_limit(r)
    assert "10 solves switched out by the scheduler; the other 30" in text and "the 32 units without a context switch" in text


def test_time_limit_figures_when_every_solve_was_switched_out():
    from nhcodegen import bench
    empty = np.array([])
    assert bench._unswitched(empty, empty, empty) == {"solves": 0} and bench._stalls(empty) == {"units": 0}
    assert "every solve was switched out" in bench._format_unswitched({"unswitched": {"solves": 0}, "switched_out": 7})
    assert "no unit of work ran without a context switch" in bench._format_stalls({"units": 0})


def test_verdict_splits_a_slower_nh_into_iterations_and_cost_per_solve():
    from nhcodegen.bench import by_iterations, nh_verdict

    runs = {"c_nh": {"ms": np.array([9.0, 0.3, 0.3, 0.2]), "iters": np.array([20, 2, 2, 1])},
            "c_baseline": {"ms": np.array([9.0, 0.25, 0.26, 0.4]), "iters": np.array([20, 1, 1, 2])}}
    floor = {n: {"floor_per_iteration_ms": 0.1, "functions_per_iteration_ms": 0.02, "by_iterations": by_iterations(r)}
             for n, r in runs.items()}
    assert floor["c_nh"]["by_iterations"] == {"1": {"steps": 1, "median_ms": 0.2}, "2": {"steps": 2, "median_ms": 0.3}}
    r = {"ratios": {"c_baseline_over_c_nh": 0.9}, "ipopt_floor": floor,
         "closed_loops": {"c_nh": {"iterations": 25}, "c_baseline": {"iterations": 24}}}
    line = nh_verdict(r)
    assert "0.90x" in line and "1: baseline 0.255 vs nh 0.200, 2: baseline 0.400 vs nh 0.300" in line
    assert nh_verdict({**r, "ratios": {"c_baseline_over_c_nh": 1.2}}) == ""
