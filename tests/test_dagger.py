"""scripts/dagger.py end to end on small sizes: one round, its seeds ranked by a robustness run."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO


def _dagger(*argv):
    # a process of its own, as a user runs it (its worker processes import the script by its path)
    return subprocess.run([sys.executable, str(REPO / "scripts" / "dagger.py"), *argv], capture_output=True, text=True,
                          timeout=900)


@pytest.fixture(scope="module")
def base_and_first(tmp_path_factory):
    """A small data set at horizons (6, 20), not the pendulum's default (8, 22), and a first network
    for it (no shipped network at (6, 20): the first round's loops need one)."""
    from nhcodegen.dataset import DataSpec, generate
    from nhcodegen.train import TrainSpec, train

    work = tmp_path_factory.mktemp("dagger_base")
    base = work / "base.npz"
    generate(DataSpec("pendulum", 6, 20, 0.25, 200, 60, 3), base, workers=2, progress=False, engine="c")
    first = train(base, TrainSpec("state", 3, (16, 16)), seeds=1, keep=1, out_dir=work / "first", workers=1,
                  progress=False)["best"]
    return base, first


def test_one_round_ranked_by_robustness(tmp_path, base_and_first):
    """Both seeds are kept and ranked by nh-soft's robustness run (seeded starts); the best by the
    rule (most stabilised, then most feasible, then lowest median J) is the round's network, and
    its metadata carries the ranking and the command. The loops and the ranking both take the
    data set's horizons."""
    from nhcodegen.network import load_network

    base, first = base_and_first
    out = tmp_path / "dagger"
    argv = ["--base", str(base), "--model", first, "--rounds", "1", "--starts", "2", "--seed", "5", "--every", "50",
            "--controller", "nh-soft", "--rank-starts", "3", "--rank-seed", "0", "--epochs", "3", "--seeds", "2",
            "--workers", "2", "-o", str(out)]
    print("seeds: starts 5, ranking 0")
    proc = _dagger(*argv)
    assert proc.returncode == 0, proc.stderr
    (round0,) = json.loads((out / "dagger.json").read_text())["rounds"]
    ranks = round0["robustness_ranks"]
    assert len(ranks) == 2 and all(0.0 <= r["stabilised_rate"] <= 1.0 for r in ranks.values())
    best = min(ranks, key=lambda q: (-ranks[q]["stabilised_rate"], -ranks[q]["feasible_rate"], ranks[q]["median_cost"]))
    assert round0["new_model"] == best
    meta = load_network(best).metadata["robustness_rank"]
    assert meta["controller"] == "nh-soft" and meta["starts"] == 3 and meta["median_cost"] == ranks[best]["median_cost"]
    assert "--rank-starts 3" in meta["command"]
    assert round0["labels_added"] > 0
    (manifest_file,) = (out / "models_round0" / (Path(best).stem + "_rank")).glob("*/manifest.json")
    manifest = json.loads(manifest_file.read_text())
    assert (manifest["ocp"]["horizon"], manifest["ocp"]["tail"]) == (6, 20)


def test_sweep_and_rank_starts_are_refused_together(small_dataset, tmp_path):
    proc = _dagger("--base", str(small_dataset), "--sweep", "2", "--rank-starts", "3", "-o", str(tmp_path / "d"))
    assert proc.returncode == 2
    assert "--sweep and --rank-starts both rank the seeds: give one" in proc.stderr
    assert not (tmp_path / "d").exists()


def test_a_fine_tuning_round_starts_from_its_closed_loop_network(tmp_path, base_and_first):
    """--finetune: the round trains from the network whose closed loops it labelled (its weights,
    its layer widths over --hidden's default), the closed-loop labels weighted by
    --closed-loop-weight; the new network's metadata names the one it started from."""
    from nhcodegen.dataset import load_dataset
    from nhcodegen.network import load_network

    base, first = base_and_first
    out = tmp_path / "dagger"
    print("seeds: starts 7")
    proc = _dagger("--base", str(base), "--model", first, "--rounds", "1", "--starts", "2", "--seed", "7", "--every", "50",
                   "--controller", "nh-soft", "--finetune", "--closed-loop-weight", "3", "--lr", "1e-3", "--epochs", "2",
                   "--seeds", "1", "--workers", "2", "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    (round0,) = json.loads((out / "dagger.json").read_text())["rounds"]
    assert round0["labels_added"] > 0
    assert (load_dataset(out / "data_round0.npz").arrays["train_chain"] < 0).any()
    net, init = load_network(round0["new_model"]), load_network(first)
    assert net.metadata["init_network"]["digest"] == init.digest()
    training = net.metadata["training"]
    assert training["init"] == first and training["closed_loop_weight"] == 3.0 and training["lr"] == 1e-3
    assert [W.shape for W in net.weights] == [W.shape for W in init.weights]  # (16, 16), not the default 32,32,32
    assert not all(np.array_equal(a, b) for a, b in zip(net.weights, init.weights))  # and it trained
