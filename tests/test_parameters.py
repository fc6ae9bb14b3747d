"""Run-time parameters: in the problem, the data, the schedule, and the C controller.

The cart-pole with a setpoint (examples/models/pendulum_setpoint.py) and a planar quadrotor
with two parameters (an altitude setpoint and the mass, which moves the hover thrust u_ref):
several inputs, a non-zero equilibrium that depends on p. Small sizes throughout.
"""

import json
import math
import pickle

import casadi as ca
import numpy as np
import pytest

from conftest import REPO, _build, assert_solve_max_iter_cuts_the_runs_as_python_does, run_cli, shared
from nhcodegen.errors import NhError, ProblemError
from nhcodegen.parameters import parse_schedule
from nhcodegen.problem import Problem, load_problem

SETPOINT = REPO / "examples" / "models" / "pendulum_setpoint.py"
SEED = 11


@pytest.fixture(scope="module")
def setpoint():
    return load_problem(str(SETPOINT))


def quad_with_parameters() -> Problem:
    """The planar quadrotor with an altitude setpoint z_ref and its mass as parameters."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("quad_model", REPO / "examples" / "models" / "planar_quadrotor.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    base = mod.problem()
    g, arm, inertia = 9.81, 0.2, 0.01

    def dynamics(x, u, p):
        theta, vx, vz, omega = x[2], x[3], x[4], x[5]
        thrust, mass = u[0] + u[1], p[1]
        return ca.vertcat(vx, vz, omega, -thrust * ca.sin(theta) / mass, thrust * ca.cos(theta) / mass - g,
                          arm * (u[1] - u[0]) / inertia)

    fields = {f: getattr(base, f) for f in ("state_names", "input_names", "ts", "substeps", "Q", "R", "x_lb", "x_ub",
                                             "u_lb", "u_ub", "x_init", "horizon", "short_horizon", "steps", "sample_halfwidth")}
    return Problem(name="quad_params", dynamics=dynamics, parameters=("z_ref", "mass"), p_lb=[0.5, 0.4], p_ub=[1.5, 0.6],
                   p_nominal=[1.0, 0.5], x_ref=lambda p: ca.vertcat(0, p[0], 0, 0, 0, 0),
                   u_ref=lambda p: ca.vertcat(p[1] * g / 2, p[1] * g / 2), **fields)


def test_parameters_travel_with_the_problem(setpoint):
    quad = quad_with_parameters()
    for p in (setpoint, quad):
        again = Problem.from_description(json.loads(json.dumps(p.describe())))
        assert again.digest() == p.digest()
        assert pickle.loads(pickle.dumps(p)).digest() == p.digest()
        assert again.parameters == p.parameters
        np.testing.assert_array_equal(again.p_lb, p.p_lb)
        pv = (p.p_lb + p.p_ub) / 2 + 0.1 * (p.p_ub - p.p_lb)
        for a, b in zip(again.reference_at(pv), p.reference_at(pv)):
            np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(quad.reference_at([1.2, 0.6])[1], [0.6 * 9.81 / 2] * 2)
    np.testing.assert_allclose(setpoint.reference_at([0.5])[0], [0.5, 0, 0, 0])
    # the parameters change the dynamics: a heavier quadrotor falls at full thrust where a light one climbs
    x, u = np.zeros(6), np.full(2, 2.6)
    step = quad.plant()
    assert step(x, u, [1.0, 0.4])[4] > 0 > step(x, u, [1.0, 0.6])[4]
    # a problem without parameters keeps its description (and so its digest) as before
    pend = load_problem("pendulum")
    assert "parameters" not in pend.describe() and "reference" not in pend.describe() and pend.n_p == 0
    # the digest covers the parameter box
    wider = Problem.from_description({**setpoint.describe(), "p_ub": [1.2]})
    assert wider.digest() != setpoint.digest()


@pytest.mark.parametrize("changes, fragment", [
    (dict(p_lb=[1.0], p_ub=[-1.0]), "problem.p_lb: lower bound"),
    (dict(p_nominal=[2.0]), "problem.p_nominal: p_ref = 2 lies outside"),
    (dict(p_ub=[math.inf]), "must be finite"),
    (dict(parameters=("p ref",)), "not a valid identifier"),
    (dict(parameters=(), p_lb=None, p_ub=None, p_nominal=None, x_ref=None), "problem.dynamics"),
    (dict(parameters=(), p_lb=None, p_ub=None, p_nominal=None), "problem.x_ref: a function of the parameters"),
    (dict(x_ref=lambda p: ca.vertcat(p[0], 0)), "problem.x_ref: must give 4 values"),
    (dict(dynamics=lambda x, u: ca.vertcat(x[2], x[3], u[0], u[0])), "problem.dynamics"),
])
def test_invalid_parameter_definitions(setpoint, changes, fragment):
    fields = {f: getattr(setpoint, f) for f in ("name", "state_names", "input_names", "ts", "Q", "R", "x_lb", "x_ub",
                                                 "u_lb", "u_ub", "x_init", "parameters", "p_lb", "p_ub", "p_nominal")}
    fields.update(dynamics=setpoint.dynamics, x_ref=lambda p: ca.vertcat(p[0], 0, 0, 0))
    fields.update(changes)
    with pytest.raises(ProblemError) as exc:
        Problem(**fields)
    assert fragment in str(exc.value) and "\n" not in str(exc.value), exc.value


def test_schedule_parser(setpoint):
    s = parse_schedule("p_ref=0.5@3,p_ref=0.2@1", setpoint)
    assert [s.at(t)[0] for t in (0.0, 0.98, 1.0, 2.99, 3.0, 10.0)] == [0.0, 0.0, 0.2, 0.2, 0.5, 0.5]
    assert parse_schedule("p_ref=-0.25", setpoint).at(0.0)[0] == -0.25
    assert parse_schedule(None, setpoint).at(5.0)[0] == 0.0  # nominal throughout
    assert parse_schedule("p_ref = 1 @ 0.5", setpoint).at(0.5)[0] == 1.0  # box edges are inside
    for text, fragment in (("p_ref=1.5@3", "outside its box [-1, 1]"), ("p_ref=nan", "not a finite number"),
                           ("p_ref=inf@1", "not a finite number"), ("p_x=0.5", "has no parameter 'p_x'"),
                           ("p_ref:0.5", "expected NAME=VALUE"), ("p_ref=abc", "'abc' is not a number"),
                           ("p_ref=0.5@-1", "must be a finite number of seconds"), ("p_ref=0.5@soon", "not a number of seconds")):
        with pytest.raises(NhError) as exc:
            parse_schedule(text, setpoint)
        assert fragment in str(exc.value) and "\n" not in str(exc.value), (text, exc.value)
    with pytest.raises(NhError, match="has no run-time parameters"):
        parse_schedule("p_ref=0.5", load_problem("pendulum"))


def test_python_controller_parameters_validated_and_warm_start_kept(setpoint):
    from nhcodegen.controllers import PythonMPC
    from nhcodegen.ocp import OCP, OCPSpec

    mpc = PythonMPC(OCP(setpoint, OCPSpec("baseline", 12)))
    u0, info = mpc(setpoint.x_init)
    assert info.success
    for bad in ([float("nan")], [1.01], [0.1, 0.2]):
        with pytest.raises(ProblemError):
            mpc.set_parameters(bad)
    np.testing.assert_array_equal(mpc.params, [0.0])  # a refused vector changes nothing
    w_before = mpc.w_opt.copy()
    mpc.set_parameters([0.5])
    assert mpc.w_opt is not None and np.array_equal(mpc.w_opt, w_before)  # the warm start survives
    _, info = mpc(setpoint.x_init)
    assert info.success


def test_dataset_samples_parameters_over_their_box(tmp_path):
    """datagen draws p with every fresh state and keeps it along a chain; each stored optimum is
    the optimum at its own p; the training features are (x_M, p)."""
    from nhcodegen.controllers import PythonMPC
    from nhcodegen.dataset import DataSpec, generate, load_dataset
    from nhcodegen.ocp import OCP, OCPSpec
    from nhcodegen.train import features_labels

    quad = quad_with_parameters()
    print(f"seed {SEED}")
    generate(DataSpec(quad, 4, 6, 0.05, 40, 10, SEED, fresh_prob=0.5), tmp_path / "q.npz", workers=1, progress=False)
    data = load_dataset(tmp_path / "q.npz")
    P = data.parameters("train")
    X, U = data.split("train")
    assert P.shape == (len(X), 2)
    assert ((P >= quad.p_lb) & (P <= quad.p_ub)).all() and np.ptp(P[:, 0]) > 0.3 and np.ptp(P[:, 1]) > 0.05
    fresh = data.arrays["train_fresh"]
    chain_p = [P[i] for i in range(1, len(P)) if not fresh[i]]
    assert chain_p and all(np.array_equal(P[i], P[i - 1]) for i in range(1, len(P)) if not fresh[i])
    assert data.problem().digest() == quad.digest()
    i = int(np.argmax(np.abs(P[:, 0] - 1.0)))  # the sample farthest from the nominal setpoint
    mpc = PythonMPC(OCP(quad, OCPSpec("phi_gamma", 4, 6, 0.05)))
    sol, info = mpc.solve(X[i, 0], None, P[i])
    assert info.success
    np.testing.assert_allclose(mpc.ocp.states(np.asarray(sol["x"]).reshape(-1)), X[i], atol=1e-5)
    sol_nominal, _ = mpc.solve(X[i, 0], None, quad.p_nominal)
    assert np.abs(mpc.ocp.states(np.asarray(sol_nominal["x"]).reshape(-1)) - X[i]).max() > 1e-3  # p mattered
    x, y = features_labels(quad, data, "state", "train")
    np.testing.assert_array_equal(x, np.hstack([X[:, 4], P]))
    assert y.shape == (len(X), 6 * 6)


def test_reference_starts_lie_near_the_equilibria_of_other_parameters(tmp_path):
    """datagen's reference_prob: fresh states start near x_ref(p') for a p' of their own (the quadrotor
    hovering at another altitude), while the OCP's p is drawn as before; 0 keeps the file of before."""
    from nhcodegen.dataset import REFERENCE_SPREAD, DataSpec, generate, load_dataset

    quad = quad_with_parameters()
    print(f"seed {SEED}")
    for bad, fragment in (({"reference_prob": 1.5}, "^reference_prob 1.5: must be in"),
                          ({"reference_prob": 0.5, "reference_spread": -0.1}, "^reference_spread -0.1: must be in")):
        with pytest.raises(NhError, match=fragment):
            generate(DataSpec(quad, 4, 6, 0.05, 10, 0, SEED, **bad), tmp_path / "bad.npz", workers=1, progress=False)
    generate(DataSpec(quad, 4, 6, 0.05, 30, 0, SEED, fresh_prob=0.5, reference_prob=1.0), tmp_path / "r.npz",
             workers=1, progress=False)
    data = load_dataset(tmp_path / "r.npz")
    assert data.meta["reference_prob"] == 1.0 and data.meta["reference_spread"] == REFERENCE_SPREAD
    X, _ = data.split("train")
    fresh, P = data.arrays["train_fresh"], data.parameters("train")
    x0, spread = X[fresh, 0], REFERENCE_SPREAD * quad.sample_halfwidth
    assert fresh.sum() >= 5
    # hovering (everything but the altitude within the spread of 0) at an altitude in z_ref's box ...
    assert (np.abs(np.delete(x0, 1, axis=1)) <= np.delete(spread, 1) + 1e-12).all()
    assert ((x0[:, 1] >= quad.p_lb[0] - spread[1]) & (x0[:, 1] <= quad.p_ub[0] + spread[1])).all()
    # ... that is not the setpoint the OCP was solved for
    assert np.abs(x0[:, 1] - P[fresh, 0]).max() > 2 * spread[1]
    # without it, the metadata and the file are those of a spec that never heard of it
    generate(DataSpec(quad, 4, 6, 0.05, 30, 0, SEED, fresh_prob=0.5), tmp_path / "a.npz", workers=1, progress=False)
    generate(DataSpec(quad, 4, 6, 0.05, 30, 0, SEED, fresh_prob=0.5, reference_prob=0.0), tmp_path / "b.npz",
             workers=1, progress=False)
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    assert "reference_prob" not in load_dataset(tmp_path / "a.npz").meta and "reference_spread" not in load_dataset(tmp_path / "a.npz").meta


@pytest.fixture(scope="module")
def quad_nh(tmp_path_factory):
    """datagen -> train -> C build of the nh controller for the two-parameter quadrotor (small)."""
    from nhcodegen.build import build
    from nhcodegen.codegen import BuildSettings
    from nhcodegen.dataset import DataSpec, generate
    from nhcodegen.train import TrainSpec, train

    work = tmp_path_factory.mktemp("quadp")
    quad = quad_with_parameters()
    print(f"seed {SEED}")
    generate(DataSpec(quad, 6, 14, 0.1, 120, 30, SEED), work / "q.npz", workers=2, progress=False)
    report = train(work / "q.npz", TrainSpec("state", epochs=60, hidden=(16, 16)), seeds=1, keep=1,
                   out_dir=work / "models", workers=1, progress=False)
    build(BuildSettings("nh", 6, 14, quad, report["best"]), work / "nh")
    return quad, work, report


def test_c_set_parameters_validated_and_mid_run_change_equals_python(quad_nh):
    """NAME_set_parameters refuses NaN/Inf/outside with a status and keeps the parameters; a change
    in the middle of a warm-started run gives the same solves in C and Python (verify's lockstep)."""
    from nhcodegen.bind import CController
    from nhcodegen.network import load_network
    from nhcodegen.verify import verify

    quad, work, report = quad_nh
    net = load_network(report["best"])
    assert net.n_in == 6 + 2 and net.metadata["parameters"] == ["z_ref", "mass"]
    assert "over_parameters" in report["seeds"][0] and len(report["seeds"][0]["over_parameters"]["mass"]) == 4
    header = (work / "nh" / "nhmpc.h").read_text()
    assert "#define NHMPC_NP 2" in header and '{ "z_ref", "mass" }' in header
    assert "#define NHMPC_P_LB { 0.5, 0.4 }" in header and "#define NHMPC_P_NOMINAL { 1.0, 0.5 }" in header
    with CController(work / "nh") as c:
        assert c.n_p == 2
        np.testing.assert_array_equal(c.parameters(), [1.0, 0.5])
        for bad in ([float("nan"), 0.5], [1.0, float("inf")], [1.6, 0.5], [1.0, 0.39]):
            assert c.set_parameters_status(bad) == 26, bad  # NHMPC_INVALID_PARAMETER
            np.testing.assert_array_equal(c.parameters(), [1.0, 0.5])
        with pytest.raises(ProblemError, match="mass = 0.39 lies outside its box"):
            c.set_parameters([1.0, 0.39])
        assert c.set_parameters_status([1.5, 0.6]) == 0
        np.testing.assert_array_equal(c.parameters(), [1.5, 0.6])
        # the plan's tail is the network at (x_M, the parameters in force)
        x = np.asarray(quad.x_init, dtype=float)
        for k in range(6):
            if k == 3:
                assert c.set_parameters_status([1.2, 0.45]) == 0
            u, info = c(x)
            assert info.success
            xs, _ = c.predicted()
            np.testing.assert_allclose(xs[7:].ravel(), net(np.concatenate([xs[6], c.parameters()])), rtol=1e-12, atol=1e-12)
            x = xs[1]
    r = verify(work / "nh", steps=40, param="z_ref=1.4@0.5,mass=0.58@1")
    assert [e["name"] for e in r["parameter_schedule"]] == ["z_ref", "mass"]
    assert r["passed"], r["failed_checks"]
    assert r["solved_fraction"] == 1.0 and r["max_u0_diff"] < 1e-6
    # verify's own default schedule also changes the parameters half way
    r = verify(work / "nh", steps=30)
    assert r["parameter_schedule"] and r["parameter_schedule"][0]["time"] == pytest.approx(15 * quad.ts) and r["passed"]


def test_fine_tune_of_a_network_over_parameters(quad_nh):
    """train --init on the 2-input quadrotor with parameters (inputs x_M and p, a hover thrust off
    zero): at a vanishing learning rate the fine-tune is the network it started from, and a
    --closed-loop-weight on data without closed-loop labels is refused before any training."""
    from nhcodegen.network import load_network
    from nhcodegen.train import TrainSpec, train

    quad, work, report = quad_nh
    init = load_network(report["best"])
    assert init.n_in == quad.nx + quad.n_p
    tuned = train(work / "q.npz", TrainSpec("state", epochs=1, lr=1e-12, init=report["best"]), seeds=1, keep=1,
                  out_dir=work / "tuned", workers=1, progress=False)
    net = load_network(tuned["best"])
    for a, b in zip(net.weights + net.biases, init.weights + init.biases):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
    assert net.metadata["init_network"]["digest"] == init.digest() and net.metadata["training"]["hidden"] == [16, 16]
    with pytest.raises(NhError, match="no samples labelled on closed loops"):
        train(work / "q.npz", TrainSpec("state", epochs=1, init=report["best"], closed_loop_weight=3.0), seeds=1, keep=1,
              out_dir=work / "refused", workers=1, progress=False)
    assert not (work / "refused").exists()


def test_closed_loop_follows_the_schedule_on_both_backends(quad_nh):
    """The altitude setpoint steps from 1.0 to 1.4 m: both backends move the quadrotor up, and the
    cost is taken against the reference in force."""
    from nhcodegen.bind import CController
    from nhcodegen.controllers import make_python_controller
    from nhcodegen.simulate import run_closed_loop

    quad, work, report = quad_nh
    schedule = parse_schedule("z_ref=1.4@2", quad)
    py, _ = make_python_controller(quad, "nh", 6, 14, report["best"], warm_start="primal-dual")
    loop_py = run_closed_loop(quad, py, steps=80, schedule=schedule)
    with CController(work / "nh") as c:
        loop_c = run_closed_loop(quad, c, steps=80, schedule=schedule)
    assert loop_py.feasible and loop_c.feasible
    assert abs(loop_c.cost - loop_py.cost) <= 1e-4 * loop_py.cost
    assert loop_py.parameters[0, 0] == 1.0 and loop_py.parameters[-1, 0] == 1.4
    i = int(round(2 / quad.ts))
    assert loop_py.states[i - 1, 1] < 1.2 and loop_py.states[-1, 1] > 1.25  # it climbs towards the new setpoint


def test_cli_param_on_simulate_and_robustness(setpoint, tmp_path):
    proc = run_cli("simulate", "--problem", SETPOINT, "--controller", "baseline", "--horizon", 12, "--steps", 20,
                   "--param", "p_ref=0.3@0.1", "--json", check=True)
    s = json.loads(proc.stdout)
    assert s["final_parameters"] == {"p_ref": 0.3} and s["parameter_schedule"] == [{"time": 0.1, "name": "p_ref", "value": 0.3}]
    from nhcodegen.robustness import initial_parameters, initial_states

    p0 = initial_parameters(setpoint, 50, 0)
    assert p0.shape == (50, 1) and (np.abs(p0) <= 1).all() and np.ptp(p0) > 1.0
    np.testing.assert_array_equal(initial_states(setpoint, 5, 0), initial_states(load_problem("pendulum"), 5, 0))
    out = json.loads(run_cli("robustness", "--problem", SETPOINT, "--controllers", "short", "--backend", "python",
                             "--starts", 2, "--steps", 5, "--workers", 1, "-o", tmp_path / "rob", "--json", check=True).stdout)
    assert out["parameters"] == "drawn per start from the box"
    assert [r["p0"] for r in out["runs"]["short (8, 0) [python]"]] == p0[:2].tolist()


SHIPPED_SETPOINT = REPO / "nhcodegen" / "data" / "pendulum_setpoint_state_8_22.npz"
CART_TOL = 0.02  # m, at t = 6 s: the example's acceptance criterion


@pytest.fixture(scope="module")
def setpoint_nh_build(tmp_path_factory):
    """The nh (8, 22) controller of pendulum_setpoint with its shipped network (no --model)."""
    out = tmp_path_factory.mktemp("setpoint") / "nh"
    run_cli("build", "--problem", SETPOINT, "-o", out, check=True)
    return out


def test_setpoint_step_response_of_the_shipped_network(setpoint, setpoint_nh_build, tmp_path):
    """Swing-up from hanging, then p_ref 0 -> 0.5 m at t = 3 s: at t = 6 s the pole is upright
    (|theta| < 0.05) and the cart within CART_TOL = 0.02 m of 0.5 m, in Python and in C (through
    the CLI, with its plot), and J is within 5 % of the N = 30 baseline's on the same schedule
    (the shipped network: cart at 0.5103 m, J 1.6 % below the baseline's, docs/parameters.md)."""
    from nhcodegen.controllers import PythonMPC, make_python_controller
    from nhcodegen.network import load_network
    from nhcodegen.ocp import OCP, OCPSpec
    from nhcodegen.simulate import run_closed_loop

    assert load_network(SHIPPED_SETPOINT).metadata["parameters"] == ["p_ref"]
    schedule = parse_schedule("p_ref=0.5@3", setpoint)
    py, _ = make_python_controller(setpoint, "nh", 8, 22, None, warm_start="primal-dual")
    loop = run_closed_loop(setpoint, py, schedule=schedule)
    base = run_closed_loop(setpoint, PythonMPC(OCP(setpoint, OCPSpec("baseline", 30))), schedule=schedule)
    assert base.feasible and loop.feasible
    t6 = int(round(6.0 / setpoint.ts))
    assert len(loop.states) == t6 + 1
    assert abs(loop.states[t6, 0] - 0.5) < CART_TOL and abs(loop.states[t6, 1]) < 0.05, loop.states[t6]
    assert abs(loop.cost - base.cost) <= 0.05 * base.cost, (loop.cost, base.cost)
    png = tmp_path / "step.png"
    c = json.loads(run_cli("simulate", "--backend", "c", "--build", setpoint_nh_build, "--param", "p_ref=0.5@3",
                           "--plot", png, "--json", check=True).stdout)
    assert c["feasible"] and c["final_parameters"] == {"p_ref": 0.5} and png.stat().st_size > 10_000
    assert abs(c["final_state"][0] - 0.5) < CART_TOL and abs(c["final_state"][1]) < 0.05
    assert abs(c["cost"] - loop.cost) <= 1e-4 * loop.cost  # C equals Python


def test_dagger_tail_problem_gives_phi_gammas_tail(setpoint):
    """scripts/dagger.py labels a planned x_M with the optimum of its tail problem (Phi_gamma's last
    T stages, all tightened; controllers.tail_problem, which scripts/costlier_starts.py prices plans
    with too): from the x_M of a Phi_gamma optimum it is that optimum's tail (the principle of
    optimality), at a setpoint away from the nominal one. Seeded start."""
    from nhcodegen.controllers import PythonMPC, tail_problem
    from nhcodegen.ocp import OCP, OCPSpec

    M, T, gamma, p = 4, 10, 0.25, np.array([0.6])
    x0 = np.random.default_rng(SEED).uniform(-0.1, 0.1, 4)  # near upright, 0.6 m from the setpoint
    print("seed", SEED, "x0", x0)
    phi = PythonMPC(OCP(setpoint, OCPSpec("phi_gamma", M, T, gamma)))
    sol, info = phi.solve(x0, None, p)
    assert info.success
    X = phi.ocp.states(np.asarray(sol["x"]).reshape(-1), p)
    tail = tail_problem(setpoint, T, gamma)
    assert np.all(tail.ocp.lbw[tail.ocp.x_index[1]] == setpoint.x_lb + gamma)  # stage 1 is tightened too
    sol_t, info_t = tail.solve(X[M], None, p)
    assert info_t.success
    X_t = tail.ocp.states(np.asarray(sol_t["x"]).reshape(-1), p)
    np.testing.assert_allclose(X_t[1:], X[M + 1:], atol=1e-4)
    assert np.abs(X[M + 1:, 0] - X[M, 0]).max() > 0.01  # a tail that moves, not a trivial one


# steps from 0 across the box that the shipped network settles at by t = 12 s (the step at 3 s);
# after a step to 1 m it stays near 0 m (docs/parameters.md: not met)
SWEEP_REACHED = (-1.0, -0.75, -0.5, -0.25, 0.25, 0.5, 0.75)


def test_setpoint_steps_across_the_box_in_c(setpoint, setpoint_nh_build):
    """Steps of p_ref from 0 at t = 3 s to values across its box, the C controller with the shipped
    network, 600 steps: each loop ends with the cart within 0.03 m of its setpoint and the pole
    upright (the network shipped before stayed near 0.05 and 0.11 m after the steps to 0.75... 1 m)."""
    from nhcodegen.bind import CController
    from nhcodegen.simulate import run_closed_loop

    with CController(setpoint_nh_build) as c:
        for p_ref in SWEEP_REACHED:
            loop = run_closed_loop(setpoint, c, steps=600, schedule=parse_schedule(f"p_ref={p_ref}@3", setpoint))
            x = loop.states[-1]
            assert loop.feasible and abs(x[0] - p_ref) < 0.03 and abs(x[1]) < 0.05, (p_ref, x)


def test_mass_network_generalises_over_its_box():
    """The shipped pendulum_mass network (no --model): the pole mass jumps from the lightest to the
    heaviest in its box during the swing-up, and the controller still swings up and stabilises."""
    from nhcodegen.controllers import make_python_controller
    from nhcodegen.simulate import run_closed_loop

    mass = load_problem(str(REPO / "examples" / "models" / "pendulum_mass.py"))
    nh, net = make_python_controller(mass, "nh", 8, 22, None, warm_start="primal-dual")
    assert net.metadata["parameters"] == ["m_pole"]
    loop = run_closed_loop(mass, nh, schedule=parse_schedule("m_pole=0.05@0,m_pole=0.2@1.5", mass))
    s = loop.summary()
    assert s["feasible"] and s["stabilised"] and s["bounds_respected"], s
    assert loop.parameters[0, 0] == 0.05 and loop.parameters[-1, 0] == 0.2


MASS = REPO / "examples" / "models" / "pendulum_mass.py"


def test_mass_network_in_c_equals_python_when_the_mass_changes(tmp_path_factory):
    """The pole-mass example through the generated C (its shipped network, no --model): the header
    names m_pole and its box, and with the mass jumping from the lightest to the heaviest in the box
    at t = 0.3 s of a warm-started swing-up, C equals Python (verify's lockstep and closed loops)."""
    from nhcodegen.verify import verify

    args = ("--problem", MASS)
    build_dir = shared(tmp_path_factory, "mass_nh_build", _build(*args), *args)
    header = (build_dir / "nhmpc.h").read_text()
    assert "#define NHMPC_NP 1" in header and "#define NHMPC_P_LB { 0.05 }" in header and "#define NHMPC_P_UB { 0.2 }" in header
    r = verify(build_dir, steps=30, param="m_pole=0.05@0,m_pole=0.2@0.3")
    assert [(e["time"], e["value"]) for e in r["parameter_schedule"]] == [(0.0, 0.05), (0.3, 0.2)]
    assert r["passed"], r["failed_checks"]
    assert r["solved_fraction"] == 1.0 and r["max_u0_diff"] < 1e-6 and r["cost_rel_diff"] < 1e-6


def test_optimism_penalty_costs_each_tail_at_its_own_parameters(quad_nh):
    """The tail cost that train --optimism-weight compares is the controller's: each sample's tail
    against the reference at its own parameters (the quadrotor's hover thrust and setpoint move),
    Q on every stage but the last, P on the last; and a network trains with it."""
    from nhcodegen.dataset import load_dataset
    from nhcodegen.network import load_network
    from nhcodegen.train import TrainSpec, tail_cost_terms, train

    quad, work, _ = quad_nh
    data = load_dataset(work / "q.npz")
    refs, weights = tail_cost_terms(quad, data, "train")
    _, tail, _, P = data.tails("train")
    assert len({tuple(r) for r in refs}) > 1  # the reference moves with the parameters
    for i in np.random.default_rng(SEED).choice(len(tail), 5, replace=False):
        x_ref, u_ref = quad.reference_at(P[i])
        d_last = tail[i, -1] - x_ref
        expected = sum(quad.stage_cost(x, u_ref, P[i]) for x in tail[i, :-1]) + d_last @ quad.P @ d_last
        d = tail[i] - refs[i]
        assert np.einsum("si,sij,sj->", d, weights, d) == pytest.approx(expected, rel=1e-12)
    report = train(work / "q.npz", TrainSpec("state", epochs=5, hidden=(16, 16), optimism_weight=5.0), seeds=1, keep=1,
                   out_dir=work / "models_optimism", workers=1, progress=False)
    assert load_network(report["best"]).metadata["training"]["optimism_weight"] == 5.0


def test_cold_starts_on_a_two_input_model_with_parameters(quad_nh):
    """The quadrotor (2 inputs, a hover thrust that moves with the mass): the rolled-out starting
    points follow the model at the set parameters inside the box, and the C controller with
    cold_starts 4 keeps the same first solution as the Python twin."""
    from nhcodegen.bind import CController
    from nhcodegen.controllers import PythonMPC
    from nhcodegen.network import load_network
    from nhcodegen.ocp import OCP, OCPSpec
    from nhcodegen.robustness import initial_states

    quad, work, report = quad_nh
    ocp = OCP(quad, OCPSpec("nh", 6, 14), load_network(report["best"]))
    p = np.array([1.2, 0.45])
    x0s = initial_states(quad, 3, SEED)
    for x0 in x0s:
        mid = ocp.cold_guess(x0, 3, p)
        np.testing.assert_array_equal(ocp.inputs(mid), np.tile((quad.u_lb + quad.u_ub) / 2, (6, 1)))
        xs = ocp.states(mid, p)[:7]
        assert np.all(xs >= quad.x_lb) and np.all(xs <= quad.x_ub)
        light = ocp.cold_guess(x0, 2, np.array([1.2, 0.4]))  # full thrust: a lighter quadrotor climbs faster
        assert ocp.states(light, p)[6, 1] >= ocp.states(ocp.cold_guess(x0, 2, p), p)[6, 1]
    with CController(work / "nh") as c:
        assert c.set_option("cold_starts", 4) == 0
        py = PythonMPC(ocp, cold_starts=4)
        for x0 in x0s:
            c.reset(), py.reset()
            c.set_parameters(p), py.set_parameters(p)
            (u_c, info_c), (u_py, info_py) = c(x0), py(x0)
            assert info_c.success and info_py.success
            assert info_c.objective == pytest.approx(info_py.objective, rel=1e-7), x0
            np.testing.assert_allclose(u_c, u_py, atol=1e-5)


def test_solve_max_iter_on_a_two_input_model_with_parameters_equals_python(quad_nh):
    """The quadrotor at set parameters: solve_max_iter ends a cold solve inside its second run in
    C and in the Python twin alike."""
    from nhcodegen.bind import CController
    from nhcodegen.controllers import PythonMPC
    from nhcodegen.network import load_network
    from nhcodegen.ocp import OCP, OCPSpec
    from nhcodegen.robustness import initial_states

    print(f"seed {SEED}")
    quad, work, report = quad_nh
    ocp = OCP(quad, OCPSpec("nh", 6, 14), load_network(report["best"]))
    p = np.array([1.2, 0.45])
    with CController(work / "nh") as c:
        c.set_parameters(p)
        assert_solve_max_iter_cuts_the_runs_as_python_does(
            c, lambda **o: PythonMPC(ocp, warm_start="primal-dual", **o), initial_states(quad, 1, SEED)[0], p)


def test_reseed_on_a_two_input_model_with_parameters_equals_python(quad_nh):
    """The quadrotor at set parameters, re-seeding wherever the objective rises at all
    (reseed_rise 0): the Python twin re-seeds exactly at the steps whose warm solve rose (more
    iterations than a twin that never re-seeds, at those steps only), and the C controller makes
    the same solves along its loop."""
    from nhcodegen.bind import CController
    from nhcodegen.controllers import PythonMPC
    from nhcodegen.network import load_network
    from nhcodegen.ocp import OCP, OCPSpec
    from nhcodegen.robustness import initial_states

    print(f"seed {SEED}")
    quad, work, report = quad_nh
    ocp = OCP(quad, OCPSpec("nh", 6, 14), load_network(report["best"]))
    p = np.array([1.2, 0.45])
    plant, steps = quad.plant(), 25
    x = initial_states(quad, 1, SEED)[0]
    with CController(work / "nh") as c:
        starts = c.manifest["ocp"]["runtime_defaults"]["reseed_starts"]
        assert starts > 0 and c.set_option("reseed_rise", 0.0) == 0
        c.set_parameters(p)
        py, py_warm_only = (PythonMPC(ocp, warm_start="primal-dual", reseed_rise=0.0, reseed_starts=n) for n in (starts, 0))
        for twin in (py, py_warm_only):
            twin.set_parameters(p)
        last, rose_at = None, []
        for t in range(steps):
            (u, info), (u_py, info_py), (_, alone) = c(x), py(x), py_warm_only(x)
            assert info.success and info_py.success and alone.success, t
            assert info_py.objective == pytest.approx(info.objective, rel=1e-7), t
            np.testing.assert_allclose(u_py, u, atol=1e-5)
            assert abs(info_py.iterations - info.iterations) <= 2, t  # two KKT solvers may part by an iteration or two
            rose = last is not None and alone.objective > last
            assert (info_py.iterations > alone.iterations) == rose, t
            rose_at += [t] if rose else []
            # the twin without re-seeds solves from its own plans: the same ones while the re-seeds keep the warm plan
            assert alone.objective == pytest.approx(info_py.objective, rel=1e-9), t
            last = info_py.objective
            x = np.asarray(plant(x, u, p), dtype=float)
    print(f"re-seeded steps {rose_at}")
    assert rose_at
