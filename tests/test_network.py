import json
import zipfile

import numpy as np
import pytest
import torch

from nhcodegen.errors import NetworkFileError
from nhcodegen.network import MLP, load_network
from nhcodegen.train import TrainSpec, fit


def _random_mlp(n_in=4, n_out=88, hidden=(32, 32, 32), seed=0, kind="state"):
    rng = np.random.default_rng(seed)
    sizes = [n_in, *hidden, n_out]
    W = [rng.normal(size=(b, a)) / np.sqrt(a) for a, b in zip(sizes[:-1], sizes[1:])]
    b = [rng.normal(size=s) * 0.1 for s in sizes[1:]]
    return MLP(W, b, rng.normal(size=n_in), rng.uniform(0.5, 2, n_in), rng.normal(size=n_out), rng.uniform(0.5, 2, n_out),
               {"kind": kind, "activation": "tanh", "horizon": 8, "tail": 22})


def test_casadi_rebuild_matches_torch_to_1e10():
    """Train a tiny net with torch, then compare the torch module (float64) with the CasADi rebuild."""
    rng = np.random.default_rng(1)
    x = rng.normal(size=(256, 4))
    y = np.concatenate([np.sin(x), np.cos(x[:, :2])], axis=1)
    net = fit(x, y, TrainSpec("state", epochs=5, batch_size=64), seed=0)
    layers = []
    for j, (W, b) in enumerate(zip(net.weights, net.biases)):
        lin = torch.nn.Linear(W.shape[1], W.shape[0]).double()
        lin.weight.data = torch.tensor(W)
        lin.bias.data = torch.tensor(b)
        layers += [lin] + ([torch.nn.Tanh()] if j < len(net.weights) - 1 else [])
    model = torch.nn.Sequential(*layers)
    f = net.casadi_function()
    pts = rng.normal(size=(100, 4)) * 3
    with torch.no_grad():
        ref = model(torch.tensor((pts - net.in_mean) / net.in_std)).numpy() * net.out_std + net.out_mean
    got = np.array([np.asarray(f(p)).ravel() for p in pts])
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-10)
    np.testing.assert_allclose(net(pts), ref, rtol=0, atol=1e-10)


def test_average_is_the_mean_of_the_networks_and_the_script_writes_it(tmp_path):
    """network.average (and scripts/average_networks.py) gives one MLP whose value is the mean of
    the networks' at every input, in numpy and in CasADi; networks of another scaling are refused
    and nothing is written."""
    import dataclasses
    import subprocess
    import sys

    from conftest import REPO

    from nhcodegen.network import average

    seed = 3
    print(f"seeds 0-2 (networks), {seed} (inputs)")
    first = _random_mlp(seed=0)
    nets = [first] + [dataclasses.replace(_random_mlp(seed=s), in_mean=first.in_mean, in_std=first.in_std,
                                          out_mean=first.out_mean, out_std=first.out_std) for s in (1, 2)]
    x = np.random.default_rng(seed).normal(size=(20, 4)) * 2
    mean = np.mean([n(x) for n in nets], axis=0)
    avg = average(nets)
    assert avg.metadata["hidden"] == [96, 96, 96] and avg.metadata["average_of"] == [n.digest() for n in nets]
    np.testing.assert_allclose(avg(x), mean, atol=1e-12)
    np.testing.assert_allclose(np.asarray(avg.casadi_function()(x[0])).ravel(), mean[0], atol=1e-12)
    assert np.abs(mean - first(x)).max() > 0.1  # the others do count
    flat = [dataclasses.replace(_random_mlp(hidden=(), seed=s), in_mean=first.in_mean, in_std=first.in_std,
                                out_mean=first.out_mean, out_std=first.out_std) for s in (0, 1)]
    np.testing.assert_allclose(average(flat)(x), np.mean([n(x) for n in flat], axis=0), atol=1e-12)  # no hidden layer
    paths = [n.save(tmp_path / f"n{i}.npz") for i, n in enumerate(nets)]
    script = [sys.executable, str(REPO / "scripts" / "average_networks.py")]
    done = subprocess.run([*script, str(tmp_path / "avg.npz"), *map(str, paths)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    saved = load_network(tmp_path / "avg.npz", kind="state")
    np.testing.assert_allclose(saved(x), mean, atol=1e-12)
    assert "scripts/average_networks.py" in saved.metadata["average_command"]
    other = _random_mlp(seed=4).save(tmp_path / "other.npz")
    refused = subprocess.run([*script, str(tmp_path / "bad.npz"), str(paths[0]), str(other)], capture_output=True, text=True)
    assert refused.returncode == 1 and "scaling differ" in refused.stderr and not (tmp_path / "bad.npz").exists()


def test_save_load_roundtrip_is_exact_and_deterministic(tmp_path):
    net = _random_mlp()
    a, b = net.save(tmp_path / "a.npz"), net.save(tmp_path / "b.npz")
    assert a.read_bytes() == b.read_bytes()
    loaded = load_network(a, kind="state", n_in=4, n_out=88)
    x = np.random.default_rng(0).normal(size=(10, 4))
    np.testing.assert_array_equal(loaded(x), net(x))
    assert loaded.digest() == net.digest()


def _rewrite(path, out, mutate):
    with np.load(path, allow_pickle=False) as d:
        arrays = {k: d[k] for k in d.files}
    mutate(arrays)
    np.savez(out, **arrays)
    return out


@pytest.mark.parametrize("case, fragment", [
    ("truncated", "not a readable .npz network"),
    ("garbage", "not a readable .npz network"),
    ("missing", "does not exist"),
    ("no_meta", "has no metadata"),
    ("bad_json", "not valid JSON"),
    ("wrong_format", "format"),
    ("missing_layer", "array W3 is missing"),
    ("nan", "contains NaN or Inf"),
    ("bad_shape", "inconsistent shapes"),
    ("tampered", "do not match the stored digest"),
    ("wrong_kind", "is a 'state' network"),
    ("wrong_outputs", "gives 88 outputs"),
])
def test_loading_errors_name_the_problem(tmp_path, case, fragment):
    good = _random_mlp().save(tmp_path / "good.npz")
    path = tmp_path / "bad.npz"
    kwargs = {}
    if case == "truncated":
        path.write_bytes(good.read_bytes()[:500])
    elif case == "garbage":
        path.write_bytes(b"not a zip at all")
    elif case == "missing":
        path = tmp_path / "nope.npz"
    elif case == "no_meta":
        _rewrite(good, path, lambda a: a.pop("metadata"))
    elif case == "bad_json":
        _rewrite(good, path, lambda a: a.__setitem__("metadata", np.array("{oops")))
    elif case == "wrong_format":
        _rewrite(good, path, lambda a: a.__setitem__("metadata", np.array(json.dumps({"format": "other"}))))
    elif case == "missing_layer":
        _rewrite(good, path, lambda a: a.pop("W3"))
    elif case == "nan":
        _rewrite(good, path, lambda a: a["W1"].__setitem__((0, 0), np.nan))
    elif case == "bad_shape":
        _rewrite(good, path, lambda a: a.__setitem__("W1", np.zeros((5, 5))))
    elif case == "tampered":
        _rewrite(good, path, lambda a: a["W1"].__setitem__((0, 0), 1.2345))
    elif case == "wrong_kind":
        path, kwargs = good, {"kind": "cost"}
    elif case == "wrong_outputs":
        path, kwargs = good, {"n_out": 40}
    with pytest.raises(NetworkFileError) as exc:
        load_network(path, **kwargs)
    assert fragment in str(exc.value) and "\n" not in str(exc.value)


def test_files_are_plain_arrays_no_pickle(tmp_path):
    path = _random_mlp().save(tmp_path / "n.npz")
    with zipfile.ZipFile(path) as zf:
        for name in zf.namelist():
            header = zf.read(name)[:128]
            assert b"'descr': '|O'" not in header  # no object arrays anywhere


def test_anchor_maps_the_reference_onto_its_own_tail(pendulum):
    """train --anchor: the network's tail at x_ref is exactly x_ref, ..., x_ref; nothing else moves."""
    from nhcodegen.train import anchor_at_reference

    net = _random_mlp(seed=3)  # seed 3: far from anchored
    x = np.random.default_rng(3).normal(size=(5, 4))
    before_ref, before = net(pendulum.x_ref), net(x)
    shift = anchor_at_reference(net, pendulum)
    tail = np.tile(pendulum.x_ref, 22)
    assert shift == pytest.approx(np.abs(before_ref - tail).max()) and shift > 0.1
    np.testing.assert_allclose(net(pendulum.x_ref), tail, atol=1e-12)
    np.testing.assert_allclose(net(x) - before, np.broadcast_to(tail - before_ref, before.shape), atol=1e-12)


def test_train_anchor_records_what_the_script_records(small_dataset, pendulum, tmp_path):
    """train --anchor and scripts/anchor_network.py leave the same record in the network file
    (metadata "anchor": the shift and the command), so the script refuses a network trained
    anchored as already anchored."""
    import subprocess
    import sys

    from conftest import REPO, run_cli

    out = tmp_path / "nets"
    run_cli("train", "--data", small_dataset, "--kind", "state", "--epochs", "3", "--seeds", "1", "--keep", "1",
            "--anchor", "-o", out, check=True)
    (path,) = out.glob("*.npz")
    net = load_network(path)
    record = net.metadata["anchor"]
    assert set(record) == {"shift", "command"} and record["shift"] > 0.0
    assert record["command"] == net.metadata["train_command"] and "--anchor" in record["command"]
    np.testing.assert_allclose(net(pendulum.x_ref), np.tile(pendulum.x_ref, 22), atol=1e-12)
    again = subprocess.run([sys.executable, str(REPO / "scripts" / "anchor_network.py"), str(path), str(tmp_path / "b.npz")],
                           capture_output=True, text=True)
    assert again.returncode != 0 and "already anchored" in again.stderr and not (tmp_path / "b.npz").exists()


def test_anchor_refused_where_it_cannot_hold():
    from nhcodegen.errors import NhError
    from nhcodegen.problem import load_problem
    from nhcodegen.train import anchor_at_reference

    with pytest.raises(NhError, match="only for state networks"):
        TrainSpec("cost", anchor=True).check()
    from conftest import REPO

    setpoint = load_problem(str(REPO / "examples" / "models" / "pendulum_setpoint.py"))
    with pytest.raises(NhError, match="run-time parameters"):
        anchor_at_reference(_random_mlp(n_in=4 + setpoint.n_p), setpoint)


def _under_prediction(net, x, refs, weights, y):
    """Mean relative shortfall of the predicted tail cost below the label's (what the penalty acts on)."""
    def cost(t):
        d = t.reshape(len(t), weights.shape[0], -1) - refs[:, None, :]
        return np.einsum("bsi,sij,bsj->b", d, weights, d)

    true, pred = cost(y), cost(net(x))
    return float(np.mean(np.maximum(true - pred, 0) / (true + np.median(true))))


def test_optimism_weight_cuts_the_predicted_tail_costs_below_the_labels(small_dataset, pendulum):
    """train --optimism-weight: the same seed and epochs, with the penalty on a predicted tail cost
    below the label's, fall short of the labels' tail costs less (on the training and the validation
    split), and the weight is recorded in the network's training settings."""
    from nhcodegen.dataset import load_dataset
    from nhcodegen.train import features_labels, tail_cost_terms

    data = load_dataset(small_dataset)
    x, y = features_labels(pendulum, data, "state", "train")
    xv, yv = features_labels(pendulum, data, "state", "val")
    terms, terms_val = tail_cost_terms(pendulum, data, "train"), tail_cost_terms(pendulum, data, "val")
    # the weights are the objective's: Q on every tail stage but the last, P on the last
    assert terms[1].shape == (22, 4, 4) and np.array_equal(terms[1][0], pendulum.Q) and np.array_equal(terms[1][-1], pendulum.P)
    shortfall = {}
    for weight in (0.0, 10.0):
        spec = TrainSpec("state", epochs=150, optimism_weight=weight)
        net = fit(x, y, spec, 0, tail_cost=terms if weight else None)
        shortfall[weight] = (_under_prediction(net, x, *terms, y), _under_prediction(net, xv, *terms_val, yv))
    print("shortfall (train, val) without and with the penalty:", shortfall)
    assert shortfall[10.0][0] < 0.5 * shortfall[0.0][0] and shortfall[10.0][1] < shortfall[0.0][1]


@pytest.mark.parametrize("spec, fragment", [
    (TrainSpec("state", optimism_weight=-1.0), "must be a finite number >= 0"),
    (TrainSpec("state", optimism_weight=float("nan")), "must be a finite number >= 0"),
    (TrainSpec("cost", optimism_weight=1.0), "only for state networks"),
])
def test_optimism_weight_refused_where_it_cannot_act(spec, fragment):
    from nhcodegen.errors import NhError

    with pytest.raises(NhError, match=fragment):
        spec.check()


def _train_one(data_path, spec, out_dir):
    from nhcodegen.train import train

    return train(data_path, spec, seeds=1, keep=1, out_dir=out_dir, workers=1, progress=False)


def test_fine_tune_starts_from_the_given_network(small_dataset, tmp_path):
    """train --init NET: at a vanishing learning rate the result is NET itself (its weights, its
    standardisation and its layer widths, whatever --hidden says), and its metadata names NET by
    digest and carries how NET was made."""
    from nhcodegen.models import default_model
    from nhcodegen.problem import load_problem

    shipped = default_model(load_problem("pendulum"), "state", 8, 22)
    init = load_network(shipped)
    report = _train_one(small_dataset, TrainSpec("state", epochs=1, hidden=(5,), lr=1e-12, init=str(shipped)), tmp_path / "m")
    net = load_network(report["best"])
    assert [W.shape for W in net.weights] == [W.shape for W in init.weights]
    for a, b in zip(net.weights + net.biases, init.weights + init.biases):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
    for name in ("in_mean", "in_std", "out_mean", "out_std"):
        assert np.array_equal(getattr(net, name), getattr(init, name))
    assert net.metadata["training"]["hidden"] == [32, 32, 32]
    assert net.metadata["init_network"]["digest"] == init.digest()
    assert net.metadata["init_network"]["recipe"] == init.metadata["recipe"]


@pytest.mark.parametrize("init, fragment", [
    (("pendulum", "cost", 8, 22), "is a 'cost' network, training makes a 'state' one"),
    (("planar_quadrotor", "state", 6, 14), "was trained for another problem"),
])
def test_fine_tune_refuses_a_network_that_does_not_fit_the_data(small_dataset, tmp_path, init, fragment):
    from nhcodegen.errors import NhError
    from nhcodegen.models import SHIPPED
    from importlib import resources

    path = str(resources.files("nhcodegen.data").joinpath(SHIPPED[init]))
    with pytest.raises(NhError, match=fragment):
        _train_one(small_dataset, TrainSpec("state", epochs=1, init=path), tmp_path / "m")
    assert not (tmp_path / "m").exists()


def test_hold_init_keeps_a_fine_tune_near_the_network_it_starts_from(small_dataset, pendulum, tmp_path):
    """--hold-init W: beside the labels' error, the outputs are held at the init network's own. From a
    briefly trained init, the same fine-tune then ends closer to the init and farther from the labels
    than without the hold; a hold without an init, or a negative one, is refused."""
    from nhcodegen.dataset import load_dataset
    from nhcodegen.errors import NhError
    from nhcodegen.train import features_labels

    x, y = features_labels(pendulum, load_dataset(small_dataset), "state", "train")
    init = fit(x, y, TrainSpec("state", epochs=3, hidden=(8,), lr=1e-2), 0)
    init_path = str(init.save(tmp_path / "init.npz"))
    start = init(x)
    moved, label_error = {}, {}
    for hold in (0.0, 30.0):
        spec = TrainSpec("state", epochs=40, hidden=(8,), lr=1e-2, init=init_path, hold_init=hold)
        spec.check()
        net = fit(x, y, spec, 0, init=init)
        moved[hold] = float(np.mean(((net(x) - start) / init.out_std) ** 2))
        label_error[hold] = float(np.mean(((net(x) - y) / init.out_std) ** 2))
    print("moved from the init, error against the labels (hold 0, hold 30):", moved, label_error)
    assert moved[0.0] > 0.0 and moved[30.0] < 0.5 * moved[0.0] and label_error[30.0] > label_error[0.0]
    with pytest.raises(NhError, match="needs a network to hold to"):
        TrainSpec("state", hold_init=1.0).check()
    with pytest.raises(NhError, match="needs the network to hold to"):
        fit(x, y, TrainSpec("state", epochs=1, hidden=(8,), init=init_path, hold_init=1.0), 0)
    with pytest.raises(NhError, match="must be a finite number >= 0"):
        TrainSpec("state", init=init_path, hold_init=-1.0).check()


def test_closed_loop_weight_fits_the_closed_loop_samples_closer(small_dataset, pendulum):
    """--closed-loop-weight W: the samples a closed loop labelled (chain id < 0) weigh W in the loss;
    the same seed and epochs then fit them closer than at W = 1, and the others less close. A data
    set without any is refused."""
    from nhcodegen.dataset import load_dataset
    from nhcodegen.errors import NhError
    from nhcodegen.train import closed_loop_sample_weights, features_labels

    data = load_dataset(small_dataset)
    with pytest.raises(NhError, match="no samples labelled on closed loops"):
        closed_loop_sample_weights(data, "state", "train", 3.0)
    assert closed_loop_sample_weights(data, "state", "train", 1.0) is None
    chain = data.arrays["train_chain"].copy()
    marked = chain % 4 == 0  # a quarter of the chains, as if a closed loop had labelled them
    chain[marked] = -1
    data.arrays["train_chain"] = chain
    x, y = features_labels(pendulum, data, "state", "train")
    sel = np.r_[marked, np.zeros(len(x) - len(chain), dtype=bool)]  # the off-path samples follow the chains'
    w = closed_loop_sample_weights(data, "state", "train", 30.0)
    assert w.shape == (len(x),) and np.isclose(w.mean(), 1.0) and np.allclose(w[sel] / w[~sel][0], 30.0)
    err = {}
    for weight, sample_weight in ((1.0, None), (30.0, w)):
        net = fit(x, y, TrainSpec("state", epochs=400, hidden=(8,), lr=1e-2), 0, sample_weight=sample_weight)
        sq = np.mean(((net(x) - y) / net.out_std) ** 2, axis=1)  # the loss's units
        err[weight] = (float(sq[sel].mean()), float(sq[~sel].mean()))
    print("MSE on the closed-loop samples and on the others, at weight 1 and 30:", err)
    # the network is too small for these data: the weight moves its fit towards the closed-loop samples
    assert err[30.0][0] < 0.9 * err[1.0][0] and err[30.0][1] > err[1.0][1]
