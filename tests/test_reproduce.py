"""``nhcodegen reproduce --quick`` end to end, its cache, its reuse rule and a Dask cluster.

The report's tables are recomputed here from the raw records in report.json (per-step
solve times, closed-loop summaries, network metrics) with code independent of
nhcodegen.reproduce, and compared cell by cell with report.md.
"""

import dataclasses
import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import run_cli
from nhcodegen.reproduce import QUICK
from nhcodegen.simulate import STABILISED_TOL

pytestmark = pytest.mark.slow

NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?")
PNG = b"\x89PNG\r\n\x1a\n"
OPTIMISING = ("baseline", "short", "cost", "nh", "nh-nobounds")
LABELS = {"Baseline": "baseline", "Short Horizon": "short", "Cost-Estimation": "cost", "Neural Horizon": "nh",
          "Neural Horizon w/o s.b.": "nh-nobounds", "Imitation Controller": "imitation"}


def numbers(cell: str) -> list[float]:
    return [float(x) for x in NUMBER.findall(cell)]


def close(parsed: float, value: float) -> bool:
    """report.md prints 5 significant digits."""
    return math.isclose(parsed, value, rel_tol=1.1e-4, abs_tol=1e-12)


def md_table(md: str, heading: str) -> list[dict[str, str]]:
    lines = md.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("## ") and heading in line)
    body = []
    for line in lines[start + 1:]:
        if line.startswith("## "):
            break
        if line.startswith("|"):
            body.append(line)
    head = [c.strip() for c in body[0].strip("|").split("|")]
    rows = []
    for line in body[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert len(cells) == len(head), line
        rows.append(dict(zip(head, cells)))
    return rows


def recompute_ms(runs):
    ms = np.concatenate([np.asarray(r["solve_ms"]) for r in runs])
    return ms.mean(), ms.std(), np.median(ms)


def check_ms_cell(cell, runs):
    mean, std, median = recompute_ms(runs)
    got = numbers(cell)
    assert len(got) == 3 and close(got[0], mean) and close(got[1], std) and close(got[2], median), (cell, mean, std, median)


def check_range_cell(cell, values):
    got = numbers(cell)
    assert close(got[0], min(values)) and close(got[-1], max(values)), (cell, values)


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce") / "report"
    run_cli("reproduce", "--quick", "-o", out, "--no-reuse", "--workers", 2, check=True, timeout=900)
    return out, json.loads((out / "report.json").read_text()), (out / "report.md").read_text()


def test_quick_report_structure(quick):
    out, rep, md = quick
    assert rep["format"] == "nhcodegen-reproduce" and rep["mode"] == "quick"
    assert rep["phases"] == ["data", "train", "build", "closed", "sweep"]
    for name in ("report.md", "report.json", *rep["figures"]):
        assert (out / name).is_file(), name
    assert set(rep["figures"]) == {"fig2_horizon_sweep.png", "fig3_short_baseline_nh.png", "fig4_approximation_based.png",
                                   "fig_solve_times.png", "fig_assumption1.png"}
    for name in rep["figures"]:
        assert (out / name).read_bytes()[:8] == PNG and f"]({name})" in md
    s = rep["settings"]
    assert s == QUICK.as_dict()
    # every controller with every kept network; the optimising ones in both backends
    runs = rep["closed_loops"]
    ids = [r["id"] for r in runs]
    assert len(ids) == len(set(ids))
    for ctrl in OPTIMISING:
        assert {r["backend"] for r in runs if r["controller"] == ctrl} == {"python", "c"}, ctrl
    assert {r["backend"] for r in runs if r["controller"] == "imitation"} == {"python"}
    for kind, ctrls in (("state", ("nh", "nh-nobounds")), ("cost", ("cost",)), ("imitation", ("imitation",))):
        kept = rep["training"][kind]["kept"]
        assert len(kept) == 1 and len(rep["training"][kind]["seeds"]) == 2
        for ctrl in ctrls:
            assert {r["network"]["digest"] for r in runs if r["controller"] == ctrl} == {k["digest"] for k in kept}
    # one C build per optimising controller and network, inside the report's cache
    assert len(rep["builds"]) == 5
    for b in rep["builds"].values():
        assert str(out / "cache" / "builds") in b["output"] and (out / "cache" / "builds").is_dir()
    # C and Python runs of one controller interleave in one task
    for ctrl in OPTIMISING:
        order = next(r["order"] for r in runs if r["controller"] == ctrl)
        assert sorted(order) == ["c", "python"]
    # the facts that hold at any data size: the paper's baseline and short horizon
    base = next(r for r in runs if r["controller"] == "baseline" and r["backend"] == "python")["summary"]
    short = next(r for r in runs if r["controller"] == "short" and r["backend"] == "python")["summary"]
    assert base["feasible"] and abs(base["cost"] - 105.23) < 0.01
    assert not short["feasible"] and short["first_failure_step"] == 69 and abs(short["cost"] - 203.67) < 0.01
    assert rep["discussion"] and "quick" in rep["discussion"][0]
    assert "## Discussion" in md and all(d in md for d in rep["discussion"])


def test_every_closed_loop_record_is_consistent(quick):
    _, rep, _ = quick
    for r in rep["closed_loops"]:
        s, ms = r["summary"], np.asarray(r["solve_ms"])
        assert s["controller"] == r["controller"] and s["backend"] == r["backend"]
        n_expected = s["steps_taken"] + (0 if s["feasible"] else 1)  # the failed solve is timed too
        assert ms.size == n_expected
        assert math.isclose(ms.mean(), s["solve_ms"]["mean"], rel_tol=1e-9)
        assert math.isclose(np.median(ms), s["solve_ms"]["median"], rel_tol=1e-9)
        assert r["stabilised"] == (s["feasible"] and s["final_state_norm"] < STABILISED_TOL)


def test_table3_cells_recomputed_from_json(quick):
    _, rep, md = quick
    runs = rep["closed_loops"]
    table_ids = {i for row in rep["tables"]["table3"] for i in row["runs"]}
    assert table_ids == {r["id"] for r in runs}  # every run is in a row, every row's run exists
    rows = md_table(md, "Table III:")
    assert [LABELS[r["controller"]] for r in rows] == ["baseline", "short", "cost", "nh", "nh-nobounds", "imitation"]
    for row in rows:
        ctrl = LABELS[row["controller"]]
        sel = [r for r in runs if r["controller"] == ctrl and r["backend"] == "python"]
        first = [r for r in sel if r["repeat"] == 0]
        check_ms_cell(row["ours ms"], sel)
        check_range_cell(row["ours J"], [r["summary"]["cost"] for r in first])
        feasible = sum(r["summary"]["feasible"] for r in first)
        if feasible == len(first):
            assert row["ours feasibility"] == f"feasible {feasible}/{len(first)}"
        else:
            steps = sorted({r["summary"]["first_failure_step"] for r in first if not r["summary"]["feasible"]})
            assert row["ours feasibility"] == f"infeasible {len(first) - feasible}/{len(first)} (steps {', '.join(map(str, steps))})"
        stab = sum(r["summary"]["feasible"] and r["summary"]["final_state_norm"] < STABILISED_TOL for r in first)
        assert row["stabilised"] == f"{stab}/{len(first)}"
        for col, key, held in (("max input viol. (nets)", "max_input_violation", "inputs_in_bounds"),
                               ("max state viol. (nets)", "max_state_violation", "states_in_bounds")):
            worst = max(r["summary"][key] for r in sel)
            violating = sum(not r["summary"][held] for r in first)
            got = numbers(row[col])
            assert close(got[0], worst) and row[col].endswith(f"({violating}/{len(first)})"), (row[col], worst)
        paper = rep["paper"]["table3"][ctrl]
        assert numbers(row["paper ms"]) == [paper["ms_mean"], paper["ms_std"]]


def test_backend_table_recomputed_from_json(quick):
    _, rep, md = quick
    runs = rep["closed_loops"]
    rows = md_table(md, "Table III-b")
    assert [LABELS[r["controller"]] for r in rows] == list(OPTIMISING)
    for row in rows:
        ctrl = LABELS[row["controller"]]
        c = [r for r in runs if r["controller"] == ctrl and r["backend"] == "c"]
        py = [r for r in runs if r["controller"] == ctrl and r["backend"] == "python"]
        check_ms_cell(row["C ms"], c)
        check_ms_cell(row["Python ms"], py)
        ratios = []
        for rc in c:
            rp = next(r for r in py if r["task"] == rc["task"] and r["repeat"] == rc["repeat"])
            k = min(len(rc["solve_ms"]), len(rp["solve_ms"]))
            ratios.append(np.asarray(rp["solve_ms"][:k]) / np.asarray(rc["solve_ms"][:k]))
        assert close(numbers(row["Python/C (median per step)"])[0], float(np.median(np.concatenate(ratios))))
        assert close(numbers(row["Python/C (means)"])[0], recompute_ms(py)[0] / recompute_ms(c)[0])
        check_range_cell(row["C J"], [r["summary"]["cost"] for r in c if r["repeat"] == 0])
        rel = max(abs(rc["summary"]["cost"] - rp["summary"]["cost"]) / abs(rp["summary"]["cost"])
                  for rc in c for rp in py if rp["task"] == rc["task"] and rp["repeat"] == rc["repeat"])
        assert close(numbers(row["max rel. J diff"])[0], rel) or rel < 1e-12
    # baseline and short horizon: C and Python solve the same problem
    for ctrl in ("baseline", "short"):
        row = next(r for r in rep["tables"]["backends"] if r["controller"] == ctrl)
        assert row["same_feasibility"] and row["J_max_rel_diff"] < 1e-6


def test_table2_and_sweep_recomputed_from_json(quick):
    from nhcodegen.network import load_network

    out, rep, md = quick
    rows = md_table(md, "Table II")
    assert [r["network"] for r in rows] == ["State approximation f_s", "Cost approximation f_c", "Imitation f_imit"]
    for row, kind, outputs in zip(rows, ("state", "cost", "imitation"), (88, 2, 1)):
        t = rep["training"][kind]
        assert row["outputs"] == str(outputs)
        check_range_cell(row["R^2 val (kept)"], [k["metrics"]["r2_val"] for k in t["kept"]])
        check_range_cell(row["R^2 train (kept)"], [k["metrics"]["r2_train"] for k in t["kept"]])
        assert numbers(row["paper R^2"]) == rep["paper"]["r2"][kind]
        feas = sum(s["closed_loop"]["feasible"] for s in t["seeds"])
        assert row["feasible closed loops (all seeds)"] == f"{feas}/{len(t['seeds'])}"
        # the kept networks are real files whose stored metrics are the ones reported
        for k in t["kept"]:
            net = load_network(k["file"], kind=kind)
            assert net.digest() == k["digest"] and net.metadata["metrics"] == k["metrics"]
            assert str(out / "cache") in k["file"]
        kept_seeds = sorted(s["seed"] for s in t["seeds"] if s["kept"])
        assert kept_seeds == sorted(k["seed"] for k in t["kept"])
    a1 = rep["training"]["state"]["kept"][0]["metrics"]
    assert f"gamma = {a1['assumption1_gamma']}" in md
    sweep = md_table(md, "Figure 2")
    assert [int(r["N"]) for r in sweep] == [r["horizon"] for r in rep["sweep"]] == [20, 27, 30]
    for row, rec in zip(sweep, rep["sweep"]):
        s = rec["summary"]
        assert close(numbers(row["J"])[0], s["cost"]) and close(numbers(row["‖x_T‖∞"])[0], s["final_state_norm"])
        assert row["stabilised"] == ("yes" if s["feasible"] and s["final_state_norm"] < STABILISED_TOL else "no")
        assert row["feasible"] == "yes" if s["feasible"] else row["feasible"].startswith("no")
        assert close(numbers(row["mean ms"])[0], float(np.mean(rec["solve_ms"])))
    n30 = next(r for r in rep["sweep"] if r["horizon"] == 30)["summary"]
    assert abs(n30["cost"] - 105.23) < 0.01


def test_rerun_is_served_from_the_cache(quick):
    out, rep, _ = quick
    proc = run_cli("reproduce", "--quick", "-o", out, "--no-reuse", "--workers", 2, "--json", check=True, timeout=600)
    again = json.loads(proc.stdout)
    for phase, counts in again["cache"].items():
        assert not any(k.endswith("computed") and v for k, v in counts.items()), (phase, counts)
    assert again["tables"]["table3"] == rep["tables"]["table3"]
    assert again["tables"]["table2"] == rep["tables"]["table2"]
    assert [r["summary"] for r in again["sweep"]] == [r["summary"] for r in rep["sweep"]]


def test_prior_work_reused_only_when_provably_the_same(quick, tmp_path):
    from nhcodegen.dataset import load_dataset
    from nhcodegen.network import load_network
    from nhcodegen.parallel import LocalRunner
    from nhcodegen.reproduce import QUICK, Study

    out, rep, _ = quick
    prior = tmp_path / "prior"
    prior.mkdir()
    # a prior run laid out like `nhcodegen datagen` + `nhcodegen train` output
    shutil.copyfile(rep["dataset"]["path"], prior / "pendulum_quick.npz")
    for kind in ("state", "cost", "imitation"):
        for f in Path(rep["training"][kind]["dir"]).iterdir():
            shutil.copyfile(f, prior / f.name)
    new = tmp_path / "new"
    again = json.loads(run_cli("reproduce", "--quick", "--phases", "train", "-o", new, "--reuse", prior, "--json",
                               check=True, timeout=600).stdout)
    assert again["phases"] == ["data", "train"] and "closed_loops" in again and not again["closed_loops"]
    assert again["dataset"]["reused_from"] == str(prior / "pendulum_quick.npz")
    assert again["dataset"]["content_hash"] == rep["dataset"]["content_hash"]
    for kind in ("state", "cost", "imitation"):
        t = again["training"][kind]
        assert t["status"] == "reused" and t["reused_from"].startswith(str(prior))
        assert [k["digest"] for k in t["kept"]] == [k["digest"] for k in rep["training"][kind]["kept"]]
    assert again["cache"]["train"] == {"reused": 3} and again["cache"]["data"] == {"reused": 1}

    # not the same: other data (seed), other training settings, a different data hash
    study = Study(QUICK, tmp_path / "probe", LocalRunner(1), workers=1, reuse=[prior], progress=False, command=None)
    spec = study.data_spec()
    assert study._find_prior_data(spec) == prior / "pendulum_quick.npz"
    assert study._find_prior_data(dataclasses.replace(spec, seed=spec.seed + 1)) is None
    assert study._find_prior_data(dataclasses.replace(spec, samples=spec.samples + 1)) is None
    study.data = {"content_hash": load_dataset(prior / "pendulum_quick.npz").meta["content_hash"]}
    assert study._find_prior_training("state") is not None
    study.data = {"content_hash": "0" * 64}
    assert study._find_prior_training("state") is None
    study.data = {"content_hash": rep["dataset"]["content_hash"]}
    kept = prior / Path(json.loads((prior / "pendulum_state_8_22_train.json").read_text())["kept"][0]).name
    net = load_network(kept)
    net.metadata["training"]["epochs"] += 1  # trained differently: must not be reused
    net.save(kept)
    assert study._find_prior_training("state") is None
    assert study._find_prior_training("cost") is not None
    from nhcodegen.reproduce import Settings

    other = Study(Settings(**{**dataclasses.asdict(QUICK), "hidden": (16, 16), "sweep": (30,)}), tmp_path / "probe2",
                  LocalRunner(1), workers=1, reuse=[prior], progress=False, command=None)
    other.data = study.data
    assert other._find_prior_training("cost") is None


def test_tasks_on_a_dask_cluster_resume_the_interrupted_phases(quick, tmp_path):
    distributed = pytest.importorskip("distributed")
    out, rep, _ = quick
    work = tmp_path / "report"
    shutil.copytree(out, work)
    # an interrupted run: two closed-loop tasks and one sweep point never finished
    cache = work / "cache"
    removed = []
    for f in cache.glob("closed-*.json"):
        rec = json.loads(f.read_text())
        if rec["id"] == "baseline" or rec["id"].startswith("nh/"):
            removed.append(rec["id"])
            f.unlink()
    assert len(removed) == 2, removed
    sweep_file = next(f for f in cache.glob("sweep-*.json") if json.loads(f.read_text())["horizon"] == 27)
    sweep_file.unlink()
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        proc = run_cli("reproduce", "--quick", "-o", work, "--no-reuse", "--phases", "closed,sweep",
                       "--scheduler", cluster.scheduler_address, "--json", check=True, timeout=600)
    again = json.loads(proc.stdout)
    assert again["runner"].startswith(f"Dask cluster at {cluster.scheduler_address}") and "2 workers" in again["runner"]
    assert again["cache"]["closed"] == {"cached": 4, "computed": 2}
    assert again["cache"]["sweep"] == {"cached": 2, "computed": 1}
    assert again["cache"]["build"] == {"cached": 5}  # build tasks ran on the cluster and found the builds up to date
    # the recomputed runs (on the cluster) agree with the original local ones
    before = {r["id"]: r["summary"] for r in rep["closed_loops"]}
    for r in again["closed_loops"]:
        s0 = before[r["id"]]
        assert r["summary"]["feasible"] == s0["feasible"] and r["summary"]["first_failure_step"] == s0["first_failure_step"]
        assert math.isclose(r["summary"]["cost"], s0["cost"], rel_tol=1e-9), r["id"]
    for a, b in zip(again["sweep"], rep["sweep"]):
        assert a["horizon"] == b["horizon"] and math.isclose(a["summary"]["cost"], b["summary"]["cost"], rel_tol=1e-9)
