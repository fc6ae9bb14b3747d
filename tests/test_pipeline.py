"""datagen -> train -> closed loop, end to end at small sizes (the same code as paper size)."""

import json

import numpy as np
import pytest

from conftest import run_cli
from nhcodegen.dataset import load_dataset
from nhcodegen.network import load_network
from nhcodegen.train import features_labels, r2_score, rank_key


@pytest.fixture(scope="module")
def trained(small_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("models")
    reports = {}
    for kind, epochs in (("state", 150), ("cost", 60), ("imitation", 60)):
        proc = run_cli("train", "--data", small_dataset, "--kind", kind, "--seeds", 2, "--keep", 1, "--epochs", epochs,
                       "-o", out, "--json", check=True)
        reports[kind] = json.loads(proc.stdout)
    return out, reports


def test_reports_and_saved_files(trained, small_dataset):
    out, reports = trained
    data = load_dataset(small_dataset)
    for kind, rep in reports.items():
        assert len(rep["seeds"]) == 2 and sum(s["kept"] for s in rep["seeds"]) == 1
        net = load_network(rep["best"], kind=kind)
        meta = net.metadata
        assert meta["data_hash"] == data.meta["content_hash"] and meta["train_command"].startswith("nhcodegen train")
        assert meta["training"]["epochs"] > 0 and "r2_val" in meta["metrics"]
        assert (out / f"pendulum_{kind}_8_22_train.json").is_file()
        # the reported R^2 is the one of the saved network on the validation split
        x, y = features_labels(data_problem(), data, kind, "val")
        assert r2_score(y, net(x)) == pytest.approx(meta["metrics"]["r2_val"], rel=1e-9)
    state = reports["state"]["seeds"][0]
    assert state["assumption1_gamma"] == 0.25 and state["assumption1_max_inf_error"] > 0
    assert net.n_out == 1
    assert load_network(reports["state"]["best"]).n_out == 88


def data_problem():
    from nhcodegen.problem import load_problem

    return load_problem("pendulum")


def test_kept_seed_is_best_by_closed_loop(trained):
    _, reports = trained
    for rep in reports.values():
        kept = [s for s in rep["seeds"] if s["kept"]][0]
        for s in rep["seeds"]:
            assert rank_key(kept["closed_loop"]) <= rank_key(s["closed_loop"])


def test_rank_feasible_before_failed():
    feasible = {"feasible": True, "steps_taken": 250, "cost": 300.0}
    failed_early = {"feasible": False, "steps_taken": 10, "cost": 50.0}
    failed_late = {"feasible": False, "steps_taken": 200, "cost": 250.0}
    assert sorted([failed_early, feasible, failed_late], key=rank_key) == [feasible, failed_late, failed_early]
    # among feasible loops, one that ends at the regulated point first, even at a higher J
    short = {"feasible": True, "steps_taken": 250, "cost": 280.0, "final_state_norm": 0.06}
    there = {"feasible": True, "steps_taken": 250, "cost": 300.0, "final_state_norm": 0.01}
    assert sorted([short, there, failed_late], key=rank_key) == [there, short, failed_late]


@pytest.mark.parametrize("controller, kind", [("nh", "state"), ("nh-nobounds", "state"), ("cost", "cost"), ("imitation", "imitation")])
def test_every_network_controller_runs(trained, controller, kind):
    out, reports = trained
    proc = run_cli("simulate", "--controller", controller, "--horizon", 8, "--tail", 22, "--model", reports[kind]["best"],
                   "--steps", 60, "--json", check=True)
    s = json.loads(proc.stdout)
    assert s["controller"] == controller and s["steps_taken"] >= 1
    assert np.isfinite(s["cost"])


def test_wrong_network_kind_is_rejected(trained):
    _, reports = trained
    proc = run_cli("simulate", "--controller", "nh", "--model", reports["cost"]["best"])
    assert proc.returncode == 1 and "is a 'cost' network" in proc.stderr


def test_train_rejects_bad_arguments(small_dataset):
    proc = run_cli("train", "--data", small_dataset, "--seeds", 2, "--keep", 3)
    assert proc.returncode == 1 and "--keep" in proc.stderr
    proc = run_cli("train", "--data", small_dataset, "--hidden", "32,x")
    assert proc.returncode == 1 and "--hidden" in proc.stderr
