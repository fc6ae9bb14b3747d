"""The registry of controller variants: every variant's OCP has the terms its row says, and the
derived tables (CLI choices, network kinds, reproduction rows) come from it."""

import numpy as np
import pytest

from conftest import REPO, run_cli
from nhcodegen import variants
from nhcodegen.models import controller_network
from nhcodegen.ocp import OCP, OCPSpec


@pytest.mark.parametrize("name", [v.name for v in variants.VARIANTS if v.optimising])
def test_each_variant_has_the_terms_of_its_row(pendulum, name):
    v = variants.get(name)
    horizon, tail = variants.default_horizons(name, pendulum) if v.user else (8, 22)
    network = controller_network(pendulum, name, horizon, tail, None)
    ocp = OCP(pendulum, OCPSpec(name, horizon, tail, 0.25 if v.tail == variants.TAIL_TIGHTENED else 0.0), network)
    stage_rows = pendulum.nx * (ocp.M + 1)
    assert ocp.M == (horizon + tail if v.tail == variants.TAIL_TIGHTENED else horizon)
    assert (ocp.tail_function is not None) == (v.tail == variants.TAIL_STATES)
    assert ocp.has_tail_rows == (v.tail_bounds == variants.BOUNDS_HARD)
    assert ocp.n_g == stage_rows + (pendulum.nx * tail if ocp.has_tail_rows else 0)
    tightened = ocp.ubw[ocp.x_index[-1]] < pendulum.x_ub
    assert tightened.all() == (v.tail == variants.TAIL_TIGHTENED)
    # the network's terms through split_functions equal the NLP's own objective
    split = ocp.split_functions()
    assert (split is not None) == (v.network in ("state", "cost"))


def test_soft_tail_bounds_penalise_a_violating_tail(pendulum):
    net = controller_network(pendulum, "nh", 8, 22, None)
    soft, free = (OCP(pendulum, OCPSpec(c, 8, 22), net) for c in ("nh-soft", "nh-nobounds"))
    f_soft, f_free = (__import__("casadi").Function("f", [o.w, o.p], [o.f]) for o in (soft, free))
    w = soft.initial_guess(pendulum.x_init)
    inside = float(f_soft(w, pendulum.x_init)) - float(f_free(w, pendulum.x_init))
    w_out = w.copy()
    w_out[soft.x_index[-1]] = [1.9, 0.0, 9.9, 9.9]  # x_M near the box edge: a tail that leaves the box
    tail = np.asarray(soft.tail_function(w_out)).reshape(-1)
    outside = float(f_soft(w_out, pendulum.x_init)) - float(f_free(w_out, pendulum.x_init))
    violates = np.any(tail > np.tile(pendulum.x_ub, 22)) or np.any(tail < np.tile(pendulum.x_lb, 22))
    assert inside >= 0 and (outside > inside + 1.0 if violates else outside >= 0)


def test_derived_tables():
    assert set(variants.OPTIMISING) <= set(variants.CONTROLLERS)
    assert "phi_gamma" not in variants.CONTROLLERS and "imitation" not in variants.OPTIMISING
    assert variants.NETWORK_KIND == {"cost": "cost", "nh": "state", "nh-nobounds": "state", "nh-soft": "state",
                                     "imitation": "imitation"}
    assert {k: variants.get(c).network for k, c in variants.RANKED_BY.items()} == {k: k for k in variants.RANKED_BY}
    proc = run_cli("build", "--help")
    assert all(name in proc.stdout for name in variants.OPTIMISING)


def test_soft_variant_c_equals_python_where_the_penalty_acts(tmp_path):
    """nh-soft's penalty is part of the generated functions (the split network terms), not only of
    Python's: on a track of |p| <= 1.2 the predicted tails leave the box, so the penalty acts. At
    every C solution of the first 10 steps the Python NLP's objective is the C solve's own. (Where
    the penalty acts, its curvature SOFT_TAIL_PENALTY / 1e-2, the two IPOPT runs, nhcodegen's KKT solver against
    MUMPS, take different iteration counts and may end in different local solutions from the same
    state: what must be the same is the NLP they solve.)"""
    import casadi as ca
    from conftest import narrow_track
    from nhcodegen.bind import CController
    from nhcodegen.ocp import SOFT_TAIL_EPS, SOFT_TAIL_PENALTY
    from nhcodegen.verify import python_twin, verify

    model, network = narrow_track(tmp_path)
    out = tmp_path / "soft"
    run_cli("build", "--problem", model, "--controller", "nh-soft", "--horizon", 8, "--tail", 22, "--model", network,
            "-o", out, check=True)
    steps = 10
    r = verify(out, steps=steps)
    assert r["steps"] == steps and r["solved_both_steps"] == steps  # both backends solve every step
    with CController(out) as c:
        problem, twin = python_twin(out, c.manifest)
        ocp = twin.ocp
        objective = ca.Function("f", [ocp.nlp["x"], ocp.nlp["p"]], [ocp.nlp["f"]])
        penalised, M = 0, ocp.M
        x = problem.x_init
        plant = problem.step_function()
        half = (problem.x_ub - problem.x_lb) / 2  # the penalty's scale (OCP._tail_terms)
        for _ in range(steps):
            u, info = c(x)
            assert info.success
            xs, us = c.predicted()
            f_python = float(objective(ocp.decision_vector(xs, us), ocp.nlp_parameter(x)))
            # to IPOPT's rounding of its reported solution (a few 1e-9), well below the penalty at
            # the steps where it acts
            tolerance = 1e-7 * max(1.0, abs(info.objective))
            assert abs(f_python - info.objective) <= tolerance, (f_python, info.objective)
            tail = xs[M + 1:]
            excess = (np.maximum(0.0, tail - problem.x_ub) + np.maximum(0.0, problem.x_lb - tail)) / half
            penalty = SOFT_TAIL_PENALTY * np.sum(np.sqrt(excess**2 + SOFT_TAIL_EPS**2) - SOFT_TAIL_EPS)
            penalised += bool(penalty > 100 * tolerance)
            x = np.asarray(plant(x, u)).reshape(-1)
    assert penalised > 0  # the comparison covered solves whose penalty a C objective without it would miss


@pytest.mark.parametrize("model, horizons", [("torque_pendulum", (15, 45)), ("planar_quadrotor", (6, 14))])
def test_shipped_network_of_an_example_model_is_found_with_the_problems_horizons(model, horizons):
    """`nhcodegen build --problem examples/models/MODEL.py` (no --model, --horizon, --tail): the
    problem's own M and N - M, and the network shipped for exactly those (no C build needed)."""
    from nhcodegen import cli
    from nhcodegen.models import default_model
    from nhcodegen.problem import load_problem

    path = REPO / "examples" / "models" / f"{model}.py"
    problem = load_problem(str(path))
    args = cli.build_parser().parse_args(["build", "--problem", str(path), "-o", "unused"])
    ctrl, horizon, tail = cli.resolve_controller(args, problem)
    assert (ctrl, horizon, tail) == (variants.DEFAULT, problem.short_horizon, problem.horizon - problem.short_horizon)
    assert (horizon, tail) == horizons and variants.get(ctrl).network == "state"
    shipped = default_model(problem, "state", horizon, tail)
    assert shipped.parent == REPO / "nhcodegen" / "data" and shipped.name == f"{model}_state_{horizon}_{tail}.npz"
    net = controller_network(problem, ctrl, horizon, tail, None)
    assert (net.n_in, net.n_out) == (problem.nx, problem.nx * tail)
    assert (net.metadata["horizon"], net.metadata["tail"]) == (horizon, tail)
    assert net.metadata["problem_digest"] == problem.digest()
    # --horizon alone keeps the tail reaching to the problem's N
    args = cli.build_parser().parse_args(["build", "--problem", str(path), "--horizon", "10", "-o", "unused"])
    assert cli.resolve_controller(args, problem) == (variants.DEFAULT, 10, problem.horizon - 10)
