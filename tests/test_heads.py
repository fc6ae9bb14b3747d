"""State networks of several heads: candidate tails whose soft minimum closes the problem."""

from __future__ import annotations

import dataclasses
import json

import casadi as ca
import numpy as np
import pytest

from conftest import REPO, run_cli
from nhcodegen.errors import NetworkFileError, NhError
from nhcodegen.network import MLP, load_network, with_heads
from nhcodegen.ocp import HEADS_TEMPERATURE, OCP, OCPSpec
from nhcodegen.problem import load_problem
from nhcodegen.models import default_model
from nhcodegen.train import TrainSpec, fit

SEED = 7


def objective(ocp: OCP, w: np.ndarray, x0: np.ndarray) -> float:
    return float(ca.Function("f", [ocp.w, ocp.p], [ocp.f])(w, x0))


def shifted(net: MLP, shift: np.ndarray) -> MLP:
    """The same network with its outputs moved by ``shift`` (one tail's worth, every stage)."""
    biases = [*net.biases[:-1], net.biases[-1] + np.tile(shift, net.n_out // shift.size) / net.out_std]
    return dataclasses.replace(net, biases=biases)


def costlier_first(problem, net: MLP) -> MLP:
    """Two heads: a copy whose tail sits 1 off the reference in every state (costlier near it),
    then the network itself. A controller that reads the first head as the tail fails the tests."""
    return with_heads([shifted(net, np.ones(problem.nx)), net], net.metadata)


def test_a_network_of_two_equal_heads_plans_as_its_one_head(pendulum):
    net = load_network(default_model(pendulum, "state", 8, 22))
    one = OCP(pendulum, OCPSpec("nh-soft", 8, 22), net)
    two = OCP(pendulum, OCPSpec("nh-soft", 8, 22), with_heads([net, net], net.metadata))
    rng = np.random.default_rng(SEED)
    print(f"seed {SEED}")
    for _ in range(5):
        w = 0.5 * rng.normal(size=one.n_w)
        x0 = w[:pendulum.nx]
        f1, f2 = (objective(o, w, x0) for o in (one, two))
        # the soft minimum of two equal costs is the cost less T log 2
        assert f2 == pytest.approx(f1 - HEADS_TEMPERATURE * np.log(2), rel=1e-12, abs=1e-9)
        np.testing.assert_array_equal(np.asarray(two.tail_function(w)), np.asarray(one.tail_function(w)))


def test_the_plan_takes_the_cheaper_head(pendulum):
    net = load_network(default_model(pendulum, "state", 8, 22))
    two = OCP(pendulum, OCPSpec("nh-soft", 8, 22), costlier_first(pendulum, net))
    one = OCP(pendulum, OCPSpec("nh-soft", 8, 22), net)
    w = np.zeros(one.n_w)  # at rest: the shifted head costs about 22 * 2 more
    np.testing.assert_allclose(np.asarray(two.tail_function(w)), np.asarray(one.tail_function(w)), atol=0)
    f1, f2 = (objective(o, w, np.zeros(pendulum.nx)) for o in (one, two))
    assert 0 <= f1 - f2 < 1e-9  # the costlier head counts T log(1 + exp(-44 / T)), nothing here


def test_heads_specialise_where_one_head_averages():
    """Labels drawn from two branches, +g(x) or -g(x): one head can only fit their mean; each
    of two heads takes a branch, so the nearer head fits every sample far better."""
    rng = np.random.default_rng(SEED)
    print(f"seed {SEED}")
    x = rng.uniform(-1, 1, size=(400, 2))
    g = np.hstack([np.sin(2 * x), 1 + x ** 2])
    y = np.where(rng.random((400, 1)) < 0.5, 1.0, -1.0) * g
    tail_cost = (np.zeros((400, 2)), np.stack([np.eye(2), np.eye(2)]))
    spec = TrainSpec("state", epochs=300, hidden=(16, 16), lr=1e-2, batch_size=100)
    one, two = (fit(x, y, dataclasses.replace(spec, heads=k), SEED, tail_cost=tail_cost) for k in (1, 2))
    out = two(x).reshape(400, 2, 4)
    nearest = np.min(np.mean((out - y[:, None, :]) ** 2, axis=2), axis=1).mean()
    assert two.heads == 2 and two.n_out == 8
    assert nearest < 0.5 * np.mean((one(x) - y) ** 2)


@pytest.mark.parametrize("spec, fragment", [
    (TrainSpec("cost", heads=2), "only for state networks"),
    (TrainSpec("state", heads=2, anchor=True), "without --anchor"),
    (TrainSpec("state", heads=0), "positive integer"),
])
def test_heads_refused_where_they_cannot_train(spec, fragment):
    with pytest.raises(NhError, match=fragment):
        spec.check()


def test_controllers_without_a_soft_minimum_refuse_heads(pendulum, tmp_path):
    net = load_network(default_model(pendulum, "state", 8, 22))
    heads = costlier_first(pendulum, net)
    with pytest.raises(NhError, match="hard tail bounds of 'nh' cannot take"):
        OCP(pendulum, OCPSpec("nh", 8, 22), heads)
    with pytest.raises(NhError, match="--solver ipopt"):
        OCP(pendulum, OCPSpec("nh-soft", 8, 22), heads).gauss_newton_hessian()
    path = heads.save(tmp_path / "two.npz")
    proc = run_cli("build", "--model", path, "--solver", "rti", "-o", tmp_path / "rti", cwd=tmp_path)
    assert proc.returncode != 0 and "--solver ipopt" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "rti").exists()


@pytest.mark.parametrize("meta, fragment", [
    ({"heads": 0}, "not a positive integer"),
    ({"heads": 3}, "do not split into 3 heads"),
    ({"heads": 2, "kind": "cost"}, "above 1 for state networks only"),
])
def test_a_file_with_bad_heads_is_refused(pendulum, tmp_path, meta, fragment):
    net = load_network(default_model(pendulum, "state", 8, 22))  # 88 outputs
    bad = dataclasses.replace(net, metadata={**net.metadata, **meta})
    if meta.get("kind") == "cost":
        bad = with_heads([net, net], {**net.metadata, **meta})
    path = bad.save(tmp_path / "bad.npz")
    with pytest.raises(NetworkFileError, match=fragment):
        load_network(path)


@pytest.mark.parametrize("model", ["planar_quadrotor", "pendulum_setpoint"])
def test_c_takes_the_same_head_as_python(model, tmp_path):
    """Two heads in C, the cheaper second: verify compares the plans' tails too, so a C tail
    read from the first head fails; on a two-input model with a non-zero equilibrium and on one
    with run-time parameters (the heads' costs depend on them)."""
    problem = load_problem(str(REPO / "examples" / "models" / f"{model}.py"))
    net = load_network(default_model(problem, "state", problem.short_horizon, problem.horizon - problem.short_horizon))
    path = costlier_first(problem, net).save(tmp_path / "two.npz")
    run_cli("build", "--problem", REPO / "examples" / "models" / f"{model}.py", "--model", path, "-o", tmp_path / "nh",
            check=True, cwd=tmp_path)
    proc = run_cli("verify", tmp_path / "nh", "--steps", 20, cwd=tmp_path)
    assert proc.returncode == 0 and "PASSED" in proc.stdout, proc.stdout + proc.stderr
    manifest = json.loads((tmp_path / "nh" / "manifest.json").read_text())
    assert manifest["network"]["digest"] == load_network(path).digest()


@pytest.mark.parametrize("model", ["pendulum", "pendulum_setpoint"])
def test_split_derivatives_of_two_heads_are_nlpsols(model):
    """The split functions' gradient and Hessian (the soft minimum's J' d2cost J from the n_x
    directions, plus the kernel's curvature) against CasADi's AD of the whole NLP."""
    problem = load_problem(model if model == "pendulum" else str(REPO / "examples" / "models" / f"{model}.py"))
    M, T = problem.short_horizon, problem.horizon - problem.short_horizon
    net = load_network(default_model(problem, "state", M, T))
    rng = np.random.default_rng(SEED)
    print(f"seed {SEED}")
    moved = dataclasses.replace(net, biases=[*net.biases[:-1], net.biases[-1] + 0.3 * rng.normal(size=net.n_out)])
    heads = with_heads([moved, net], net.metadata)
    ocp = OCP(problem, OCPSpec("nh-soft", M, T), heads)
    split, solver = ocp.split_functions(), ocp.nlpsol(expand=False)
    x_in = ca.MX.sym("x", net.n_in)
    y = heads.casadi_function("net")(x_in)
    c = ca.MX.sym("c", y.shape[0])
    value = ca.Function("value", [x_in], [y, ca.jacobian(y, x_in)])
    curvature = ca.Function("curvature", [x_in, c], [ca.hessian(ca.dot(c, y), x_in)[0]])
    for _ in range(3):
        w = 0.3 * rng.normal(size=ocp.n_w)
        params = None if not problem.n_p else problem.p_nominal + 0.1 * (problem.p_ub - problem.p_lb) * rng.uniform(-1, 1, problem.n_p)
        p = ocp.nlp_parameter(w[:problem.nx], params)
        lam = rng.normal(size=ocp.n_g)
        x_M = w[ocp.x_index[ocp.M]]
        net_in = x_M if not problem.n_p else np.concatenate([x_M, params])
        yv, Jv = value(net_in)
        extra = [p] if problem.n_p else []
        Hc = curvature(net_in, split["tail_adjoint"](yv, 0.7, lam, *extra))
        H = np.asarray(ca.DM(split["nlp_hess_l"](w, p, 0.7, lam, yv, Jv, Hc)).full())
        H_ref = np.asarray(ca.DM(solver.get_function("nlp_hess_l")(w, p, 0.7, lam)).full())
        np.testing.assert_allclose(H, H_ref, rtol=0, atol=1e-9 * max(1.0, np.abs(H_ref).max()))
        grad = np.asarray(split["nlp_grad_f"](w, p, yv, Jv)[1]).ravel()
        np.testing.assert_allclose(grad, np.asarray(solver.get_function("nlp_grad_f")(w, p)[1]).ravel(), rtol=1e-10, atol=1e-10)
        np.testing.assert_array_equal(np.asarray(ocp.tail_choice(yv, *extra)), np.asarray(ocp.tail_function(w, *extra)))


def test_train_heads_writes_a_network_of_heads_and_refuses_to_fine_tune_one(small_dataset, tmp_path):
    out = json.loads(run_cli("train", "--data", small_dataset, "--heads", 2, "--seeds", 1, "--keep", 1, "--epochs", 5,
                             "--workers", 1, "-o", tmp_path / "m", "--json", check=True, cwd=tmp_path).stdout)
    net = load_network(out["best"])
    assert net.heads == 2 and net.n_out == 2 * 4 * 22
    assert net.metadata["heads"] == 2 and net.metadata["training"]["heads"] == 2
    assert net.metadata["closed_loop"]["controller"] == "nh-soft"  # nh's hard bounds cannot take heads
    assert 0 < net.metadata["metrics"]["r2_val"] <= 1  # of the cheapest head: a one-tail score
    proc = run_cli("train", "--data", small_dataset, "--init", out["best"], "--epochs", 2, "--seeds", 1, "--keep", 1,
                   "-o", tmp_path / "ft", cwd=tmp_path)
    assert proc.returncode != 0 and "fine-tune a one-head network" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and not (tmp_path / "ft").exists()
