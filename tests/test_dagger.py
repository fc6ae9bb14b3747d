"""scripts/dagger.py end to end on small sizes: one round, its seeds ranked by a robustness run."""

import json
import subprocess
import sys

from conftest import REPO


def _dagger(*argv):
    # a process of its own, as a user runs it (its worker processes import the script by its path)
    return subprocess.run([sys.executable, str(REPO / "scripts" / "dagger.py"), *argv], capture_output=True, text=True,
                          timeout=900)


def test_one_round_ranked_by_robustness(small_dataset, tmp_path):
    """Both seeds are kept and ranked by nh-soft's robustness run (seeded starts); the best by the
    rule (most stabilised, then most feasible, then lowest median J) is the round's network, and
    its metadata carries the ranking and the command."""
    from nhcodegen.network import load_network

    out = tmp_path / "dagger"
    argv = ["--base", str(small_dataset), "--rounds", "1", "--starts", "2", "--seed", "5", "--every", "50",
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


def test_sweep_and_rank_starts_are_refused_together(small_dataset, tmp_path):
    proc = _dagger("--base", str(small_dataset), "--sweep", "2", "--rank-starts", "3", "-o", str(tmp_path / "d"))
    assert proc.returncode == 2
    assert "--sweep and --rank-starts both rank the seeds: give one" in proc.stderr
    assert not (tmp_path / "d").exists()
