"""One runner protocol: local processes and a Dask cluster give the same results.

datagen, train and robustness run on a local ``distributed.LocalCluster`` (two worker
processes) and on local processes, at small sizes and fixed seeds; the outputs must be equal.
"""

import json
import os

import numpy as np
import pytest

from conftest import run_cli
from nhcodegen.parallel import DaskRunner, LocalRunner

distributed = pytest.importorskip("distributed")

SEED = 5  # data set, training seeds and initial states of every test here


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=2, processes=True, dashboard_address=":0") as c:
        yield c.scheduler_address


_STATE = {}


def _init(offset, queue):
    _STATE.update(offset=offset, queue=queue, pid=os.getpid())


def _job(x):
    if _STATE["queue"] is not None:
        _STATE["queue"].put(x)
    return x * x + _STATE["offset"], _STATE["pid"]


@pytest.mark.parametrize("where", ["local", "local-1", "dask"])
def test_the_protocol(where, cluster):
    runner = {"local": lambda: LocalRunner(2), "local-1": lambda: LocalRunner(1), "dask": lambda: DaskRunner(cluster)}[where]()
    messages, done = [], []
    with runner:
        results = runner.map(_job, range(7), initializer=_init, initargs=(10,), on_message=messages.append,
                             on_done=lambda i, r: done.append(i))
    assert [r[0] for r in results] == [x * x + 10 for x in range(7)]  # in the order of the jobs
    assert sorted(done) == list(range(7)) and sorted(messages) == list(range(7))
    pids = {r[1] for r in results}
    assert (pids == {os.getpid()}) == (where == "local-1"), pids  # one worker: no process to spawn
    assert runner.workers == (1 if where == "local-1" else 2)


def _fails(x):
    if x == 2:
        raise ValueError("job 2 fails")
    return x


@pytest.mark.parametrize("where", ["local", "dask"])
def test_a_failing_job_raises_its_error(where, cluster):
    with (LocalRunner(2) if where == "local" else DaskRunner(cluster)) as runner:
        with pytest.raises(ValueError, match="job 2 fails"):
            runner.map(_fails, range(4))


@pytest.mark.slow  # six commands, each of which starts CasADi (and torch): ~3 min on this 2-core machine
def test_datagen_train_robustness_on_a_cluster_equal_local(cluster, tmp_path):
    print(f"seed {SEED}")
    data = {}
    for where, flags in (("local", ["--workers", 2]), ("dask", ["--scheduler", cluster])):
        out = tmp_path / where
        d = json.loads(run_cli("datagen", "--samples", 300, "--val", 20, "--seed", SEED, *flags, "-o", out / "d.npz", "--json",
                               check=True).stdout)
        t = json.loads(run_cli("train", "--data", out / "d.npz", "--seeds", 2, "--keep", 1, "--epochs", 15, *flags,
                               "-o", out / "models", "--json", check=True).stdout)
        r = json.loads(run_cli("robustness", "--controllers", "short", "--backend", "python", "--starts", 3, "--steps", 30,
                               "--seed", SEED, *flags, "-o", out / "rob", "--json", check=True).stdout)
        data[where] = d, t, r, out
    (dl, tl, rl, outl), (dd, td, rd, outd) = data["local"], data["dask"]
    assert dl["chains"] == 2  # a training and a validation chain, one on each worker
    assert dl["content_hash"] == dd["content_hash"]
    assert td["workers"] == 2 and [s["seed"] for s in td["seeds"]] == [0, 1]
    for a, b in zip(tl["seeds"], td["seeds"]):  # one torch thread, the same seed: the same network
        assert a == {**b, "train_seconds": a["train_seconds"]}
    with np.load(tl["best"]) as a, np.load(td["best"]) as b:
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            if k != "metadata":
                np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert rd["runner"].startswith(f"Dask cluster at {cluster}") and rl["runner"].startswith("local processes")
    timing = ("max_solve_ms", "max_solve_cpu_ms", "max_failed_solve_ms")
    strip = lambda runs: [{k: v for k, v in run.items() if k not in timing} for run in runs]  # noqa: E731
    assert {n: strip(v) for n, v in rl["runs"].items()} == {n: strip(v) for n, v in rd["runs"].items()}
