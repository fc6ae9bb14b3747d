import numpy as np
import pytest

from nhcodegen.dataset import DataSpec, generate, load_dataset
from nhcodegen.errors import NhError


def test_tail_states_satisfy_tightened_box(small_dataset, pendulum):
    data = load_dataset(small_dataset)
    for split in ("train", "val"):
        X, U = data.split(split)
        tail = X[:, 9:, :]
        assert (tail <= pendulum.x_ub - 0.25 + 1e-6).all() and (tail >= pendulum.x_lb + 0.25 - 1e-6).all()
        assert (np.abs(U) <= 80 + 1e-6).all()
        assert X.shape[1:] == (31, 4) and U.shape[1:] == (30, 1)
    assert data.split("train")[0].shape[0] == 600 and data.split("val")[0].shape[0] == 200


def test_sampling_scheme_fresh_and_continuation(small_dataset, pendulum):
    data = load_dataset(small_dataset)
    X = data.arrays["train_X"]
    fresh = data.arrays["train_fresh"]
    chain = data.arrays["train_chain"]
    assert 0.03 < fresh.mean() < 0.25  # 10 % fresh draws (plus failures)
    # a continuation starts from the previous solution's x_1 (within one chain)
    cont = np.nonzero(~fresh[1:] & (chain[1:] == chain[:-1]))[0] + 1
    assert len(cont) > 100
    np.testing.assert_allclose(X[cont, 0], X[cont - 1, 1], atol=1e-12)
    # fresh draws lie in the sampling box around the hanging position
    lo, hi = pendulum.sample_center - pendulum.sample_halfwidth, pendulum.sample_center + pendulum.sample_halfwidth
    x0 = X[fresh, 0]
    assert ((x0 >= lo) & (x0 <= hi)).all()


def test_same_seed_same_bytes_any_workers(tmp_path):
    spec = DataSpec("pendulum", 8, 22, 0.25, 60, 20, 7)
    a = generate(spec, tmp_path / "a.npz", workers=1, progress=False)
    b = generate(spec, tmp_path / "b.npz", workers=2, progress=False)
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    assert a["content_hash"] == b["content_hash"]
    c = generate(DataSpec("pendulum", 8, 22, 0.25, 60, 20, 8), tmp_path / "c.npz", workers=2, progress=False)
    assert c["content_hash"] != a["content_hash"]


@pytest.mark.parametrize("kwargs, fragment", [
    (dict(gamma=2.5), "^gamma 2.5"),
    (dict(gamma=-1.0), "^gamma -1.0"),
    (dict(samples=0), "^samples 0"),
])
def test_bad_specs(tmp_path, kwargs, fragment):
    """The library names its own arguments (the CLI turns them into flags)."""
    base = dict(problem="pendulum", horizon=8, tail=22, gamma=0.25, samples=10, val=5, seed=0)
    base.update(kwargs)
    with pytest.raises(NhError, match=fragment) as err:
        generate(DataSpec(**base), tmp_path / "x.npz", workers=1, progress=False)
    assert "--" not in str(err.value) and err.value.as_flags().startswith("--")
    assert not (tmp_path / "x.npz").exists()


def test_corrupt_data_file(tmp_path, small_dataset):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(small_dataset.read_bytes()[:1000])
    with pytest.raises(NhError, match="not a readable"):
        load_dataset(bad)


def test_c_engine_gives_the_python_engines_optima(tmp_path, monkeypatch):
    """The generated C controller of Phi_gamma as datagen engine: same chains, same optima to solver tolerance."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    spec = DataSpec("pendulum", 8, 22, 0.25, 40, 10, 5)
    py = generate(spec, tmp_path / "py.npz", workers=1, progress=False)
    c = generate(spec, tmp_path / "c.npz", workers=2, progress=False, engine="c")
    assert c["engine"] == "c" and py["engine"] == "python" and c["tightening_verified"]
    a, b = load_dataset(tmp_path / "py.npz"), load_dataset(tmp_path / "c.npz")
    for split in ("train", "val"):
        xa, ua = a.split(split)
        xb, ub = b.split(split)
        assert xa.shape == xb.shape == (len(xa), 31, 4) and len(xa) > 0
        # the optima agree to IPOPT's tolerance; late tail stages, where velocities weigh 1e-5 in
        # the cost, are flat directions and differ most (measured: 6e-5 in x, 3e-3 N in u)
        np.testing.assert_allclose(xb, xa, atol=1e-3)
        np.testing.assert_allclose(ub, ua, atol=1e-2)
        assert np.mean(np.abs(xb - xa)) < 1e-6
    with pytest.raises(NhError, match="--engine"):
        generate(spec, tmp_path / "x.npz", workers=1, progress=False, engine="matlab")


OFFPATH_SEED = 11


@pytest.mark.parametrize("model", ["pendulum", "quad_params"])
def test_offpath_states_are_labelled_by_the_tail_problem(tmp_path, model):
    """Off-path samples: x_M of a split's own samples moved within the drawn spread, labelled by the
    tail problem (Phi_gamma with M = 0). By the principle of optimality that problem, solved from a
    chain sample's x_M, gives back the chain's own tail, so it is the right label off the path too."""
    import dataclasses

    from nhcodegen.dataset import PythonEngine
    from nhcodegen.problem import load_problem
    from nhcodegen.train import features_labels

    if model == "pendulum":
        problem, (M, T, gamma) = load_problem("pendulum"), (8, 22, 0.25)
    else:  # several inputs, a non-zero equilibrium and run-time parameters
        from test_parameters import quad_with_parameters

        problem, (M, T, gamma) = quad_with_parameters(), (4, 6, 0.05)
    print(f"seed {OFFPATH_SEED}")
    spec = DataSpec(problem, M, T, gamma, 40, 10, OFFPATH_SEED, offpath_ratio=1.0, offpath_spread=(0.02, 0.1))
    result = generate(spec, tmp_path / "o.npz", workers=2, progress=False)
    data = load_dataset(tmp_path / "o.npz")
    assert data.meta["offpath_ratio"] == 1.0 and data.meta["offpath_spread"] == [0.02, 0.1]
    for split, n in (("train", 40), ("val", 10)):
        X, _ = data.split(split)
        OX, OU = data.arrays[f"{split}_offpath_X"], data.arrays[f"{split}_offpath_U"]
        source, spread = data.arrays[f"{split}_offpath_source"], data.arrays[f"{split}_offpath_spread"]
        assert 0.5 * n <= len(OX) <= n and OX.shape[1:] == (T + 1, problem.nx) and OU.shape[1:] == (T, problem.nu)
        assert set(np.unique(spread)) <= {0.02, 0.1}
        moved = np.abs(OX[:, 0] - X[source, M])
        assert (moved <= spread[:, None] * problem.sample_halfwidth + 1e-12).all() and moved.max() > 0
        assert (OX[:, 1:] <= problem.x_ub - gamma + 1e-6).all() and (OX[:, 1:] >= problem.x_lb + gamma - 1e-6).all()
        assert (OU >= problem.u_lb - 1e-6).all() and (OU <= problem.u_ub + 1e-6).all()
        if problem.n_p:
            np.testing.assert_array_equal(data.arrays[f"{split}_offpath_P"], data.parameters(split)[source])
    assert result["offpath_samples"] == len(data.arrays["train_offpath_X"]) + len(data.arrays["val_offpath_X"])
    # the training pairs: the chains' then the off-path ones
    x, y = features_labels(problem, data, "state", "train")
    n_off = len(data.arrays["train_offpath_X"])
    assert x.shape[0] == 40 + n_off and y.shape == (40 + n_off, T * problem.nx)
    np.testing.assert_array_equal(y[40:], data.arrays["train_offpath_X"][:, 1:].reshape(n_off, -1))
    # the tail problem from a chain sample's x_M gives back that sample's tail
    engine = PythonEngine(dataclasses.replace(spec, horizon=0), problem)
    X, _ = data.split("train")
    P = data.parameters("train")
    for i in range(0, 40, 8):
        states, _, info = engine.solve(X[i, M], True, None if P is None else P[i])
        assert info.success
        np.testing.assert_allclose(states, X[i, M:], atol=2e-4)
    # the validation metrics count the off-path samples, and apart the chains alone
    from nhcodegen.train import TrainSpec, evaluate, fit

    net = fit(x, y, TrainSpec("state", 1, (8,)), 0, None)
    metrics = evaluate(net, problem, data, "state", gamma)
    n_val_off = len(data.arrays["val_offpath_X"])
    assert metrics["val_offpath_samples"] == n_val_off > 0
    assert metrics["assumption1_max_inf_error"] >= metrics["assumption1_max_inf_error_chains"]
    if problem.n_p:
        for rows in metrics["over_parameters"].values():
            assert sum(r["samples"] for r in rows) == 10 + n_val_off


def test_offpath_off_keeps_the_file_and_bad_settings_are_refused(tmp_path):
    print(f"seed {OFFPATH_SEED}")
    a = generate(DataSpec("pendulum", 8, 22, 0.25, 20, 0, OFFPATH_SEED), tmp_path / "a.npz", workers=1, progress=False)
    b = generate(DataSpec("pendulum", 8, 22, 0.25, 20, 0, OFFPATH_SEED, offpath_ratio=0.0, offpath_spread=(0.5,)),
                 tmp_path / "b.npz", workers=1, progress=False)
    assert a["content_hash"] == b["content_hash"] and "offpath_ratio" not in load_dataset(tmp_path / "a.npz").meta
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    # with off-path samples the chains are those of before, sample for sample
    generate(DataSpec("pendulum", 8, 22, 0.25, 20, 0, OFFPATH_SEED, offpath_ratio=0.5), tmp_path / "c.npz", workers=1,
             progress=False)
    c = load_dataset(tmp_path / "c.npz")
    np.testing.assert_array_equal(c.arrays["train_X"], load_dataset(tmp_path / "a.npz").arrays["train_X"])
    assert len(c.arrays["train_offpath_X"]) > 0
    for bad, fragment in (({"offpath_ratio": -1.0}, "^offpath_ratio -1.0: must be in"),
                          ({"offpath_ratio": 1.0, "offpath_spread": (0.0,)}, r"^offpath_spread \[0.0\]: give"),
                          ({"offpath_ratio": 1.0, "offpath_spread": ()}, r"^offpath_spread \[\]: give")):
        with pytest.raises(NhError, match=fragment):
            generate(DataSpec("pendulum", 8, 22, 0.25, 10, 0, 0, **bad), tmp_path / "x.npz", workers=1, progress=False)
        assert not (tmp_path / "x.npz").exists()


def test_offpath_labels_stay_aligned_when_solves_fail(tmp_path, monkeypatch):
    """Every third tail-problem solve fails: the kept labels are exactly the other draws, each
    starting at its own perturbed state and pointing at its own source sample."""
    from types import SimpleNamespace

    from nhcodegen import dataset
    from nhcodegen.problem import load_problem

    original, calls = dataset.PythonEngine.solve, {"tail": 0}

    def flaky(self, x, fresh, params=None):
        if self.ocp.spec.horizon == 0:
            calls["tail"] += 1
            if calls["tail"] % 3 == 0:
                return None, None, SimpleNamespace(success=False, iterations=0)
        return original(self, x, fresh, params)

    monkeypatch.setattr(dataset.PythonEngine, "solve", flaky)
    print(f"seed {OFFPATH_SEED}")
    spec = DataSpec("pendulum", 8, 22, 0.25, 24, 0, OFFPATH_SEED, offpath_ratio=1.0, offpath_spread=(0.05, 0.2))
    result = generate(spec, tmp_path / "f.npz", workers=1, progress=False)
    data = load_dataset(tmp_path / "f.npz")
    # the draws, as datagen makes them: the off-path streams follow the chains' two
    root = np.random.SeedSequence(OFFPATH_SEED)
    root.spawn(2)
    source, spread, states = dataset._offpath_draws(spec, load_problem("pendulum"), {"X": data.split("train")[0]},
                                                    root.spawn(2)[0])
    kept = [i for i in range(len(states)) if (i + 1) % 3]
    assert calls["tail"] == len(states) == 24 and result["offpath_failures"] == 8
    np.testing.assert_array_equal(data.arrays["train_offpath_source"], source[kept])
    np.testing.assert_array_equal(data.arrays["train_offpath_spread"], spread[kept])
    np.testing.assert_allclose(data.arrays["train_offpath_X"][:, 0], states[kept], atol=1e-9)
    assert int(data.arrays["train_offpath_drawn"]) == 24


def test_offpath_c_engine_gives_the_python_engines_labels(tmp_path, monkeypatch):
    """The tail problem (Phi_gamma with M = 0) generated in C labels the same off-path states as Python."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    print(f"seed {OFFPATH_SEED}")
    spec = DataSpec("pendulum", 8, 22, 0.25, 20, 0, OFFPATH_SEED, offpath_ratio=1.0, offpath_spread=(0.05,))
    generate(spec, tmp_path / "py.npz", workers=1, progress=False)
    generate(spec, tmp_path / "c.npz", workers=1, progress=False, engine="c")
    a, b = load_dataset(tmp_path / "py.npz"), load_dataset(tmp_path / "c.npz")
    np.testing.assert_array_equal(a.arrays["train_offpath_source"], b.arrays["train_offpath_source"])
    assert len(a.arrays["train_offpath_X"]) >= 15
    np.testing.assert_allclose(b.arrays["train_offpath_X"], a.arrays["train_offpath_X"], atol=1e-3)
    np.testing.assert_allclose(b.arrays["train_offpath_U"], a.arrays["train_offpath_U"], atol=1e-2)
