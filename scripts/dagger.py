"""Retrain a state network on the states its own closed loop visits (DAgger).

Each round builds the neural horizon controller with the current network, runs its
closed loop (C backend) from seeded random starts, labels every ``--every``-th visited
state with the data-generation OCP Phi_gamma (its generated C solver, as ``datagen
--engine c``), appends the labels to the data set, and retrains. The network the
closed loop fails on is thereby trained where it failed: the states a wrong tail
prediction leads to are outside the sampling box's optima the base data covers.

    .venv/bin/python scripts/dagger.py --base data/pendulum_8_22_c.npz --rounds 2 -o models/dagger

With run-time parameters the loops are parameter steps instead (``--loops steps``, their
default): from the problem's x_init at nominal parameters (``--from-box``: drawn in the box),
every parameter steps at half of the run (``--step-time LO,HI``: at a time drawn in it) to a
value drawn uniformly in its box (pendulum_setpoint: the swing-up, then a
setpoint step), and each visited state is labelled at the parameters in force. With
``--label-plan`` the x_M the controller planned is labelled too: its tail is the optimum
of the tail problem from x_M (the last T stages of Phi_gamma, all tightened; by the
principle of optimality the tail of Phi_gamma's optimum through that x_M). Those are the
inputs the network is asked about and wrong on, when the controller stalls short of a new
setpoint with a plan whose predicted tail is too optimistic.

With ``--sweep K`` the seeds of a problem with parameters are ranked by a sweep of steps
instead of train's one step: each parameter steps at half of the run to each of K values
evenly spaced over its box (nominal left out), in C, over twice the problem's run; ranked
by feasible loops, then loops that end at the regulated point, then the summed J.

With ``--rank-starts K`` the seeds are ranked by a robustness run of ``--controller`` (nh or
nh-soft; its closed loops also visit the states to label) from K random starts instead: the
most starts stabilised, then the most feasible, then the lowest median J. The seeds spread
widely on that count (docs/robustness.md), which train's nominal closed loop does not see.

Every data set and network it writes records the exact command in its metadata.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

import numpy as np

from nhcodegen.dataset import FORMAT, DataSpec, build_c_engine, load_dataset
from nhcodegen.files import arrays_digest, savez_deterministic
from nhcodegen.parallel import map_with_progress
from nhcodegen.problem import load_problem

_W: dict = {}


def _init(problem_spec: str, nh_build: str, engine_build: str, steps: int, every: int, label_plan: bool,
          horizon: int, tail: int, gamma: float, queue) -> None:
    from nhcodegen.bind import CController
    from nhcodegen.controllers import tail_problem
    from nhcodegen.dataset import CEngine

    problem = load_problem(problem_spec)
    _W.update(problem=problem, nh=CController(nh_build), engine=CEngine(engine_build), steps=steps, every=every,
              M=horizon, tail_mpc=tail_problem(problem, tail, gamma) if label_plan else None)


def _schedule(problem, target, t: float | None = None, before=None):
    """The parameters ``before`` (default nominal) from t = 0, ``target`` from t (default: half of the run)."""
    from nhcodegen.parameters import Schedule

    if target is None:
        return None
    t = (problem.steps // 2) * problem.ts if t is None else t
    first = () if before is None else tuple((0.0, n, float(v)) for n, v in zip(problem.parameters, before))
    return Schedule(problem, first + tuple((t, n, float(v)) for n, v in zip(problem.parameters, target)))


def _visit_and_label(job):
    from nhcodegen.ocp import x0_outside_box
    from nhcodegen.simulate import final_deviation, run_closed_loop

    x0, before, target, t_step = job
    p, nh, M = _W["problem"], _W["nh"], _W["M"]
    schedule = _schedule(p, target, t_step, before)
    X, U, P = [], [], []
    plans = []  # the controller's plan (states incl. the tail, inputs) at the labelled steps

    if _W["tail_mpc"] is not None:  # record the plan as the loop runs: wrap the controller's call
        class Recording:
            name, backend = nh.name, nh.backend

            def __init__(self):
                self.t = 0

            def reset(self):
                nh.reset()

            def set_parameters(self, q):
                nh.set_parameters(q)

            def __call__(self, x):
                u, info = nh(x)
                if info.success and self.t % _W["every"] == 0:
                    plans.append((nh.predicted(), None if not p.n_p else nh.parameters()))
                self.t += 1
                return u, info

        controller = Recording()
    else:
        controller = nh
    r = run_closed_loop(p, controller, steps=_W["steps"], x_init=x0, stop_on_failure=False, schedule=schedule)
    for k in range(0, len(r.states) - 1, _W["every"]):
        x = r.states[k]
        if x0_outside_box(p, x):
            continue
        params = None if r.parameters is None else r.parameters[k]
        states, inputs, info = _W["engine"].solve(x, True, params)
        if info.success:
            X.append(states)
            U.append(inputs)
            P.append(params)
    planned = 0
    for (states, inputs), params in plans:
        sol, info = _W["tail_mpc"].solve(states[M], None, params)
        if not info.success:
            continue
        ocp = _W["tail_mpc"].ocp
        w = np.asarray(sol["x"]).reshape(-1)
        # x_0..x_M and u_0..u_{M-1} of the plan (the real model), then the optimal tail from x_M
        X.append(np.concatenate([states[:M + 1], ocp.states(w, params)[1:]]))
        U.append(np.concatenate([inputs[:M], ocp.inputs(w)]))
        P.append(params)
        planned += 1
    stab = bool(final_deviation(p, r.states, None if r.parameters is None else r.parameters[-1]) < 0.05)
    return X, U, P, stab, planned


def sweep_targets(problem, k: int) -> list[np.ndarray]:
    """Each parameter stepped alone to each of k values evenly spaced over its box, the
    nominal value left out (the others nominal)."""
    out = []
    for i in range(problem.n_p):
        for v in np.linspace(problem.p_lb[i], problem.p_ub[i], k + 1 if k > 1 else 2):
            if np.isclose(v, problem.p_nominal[i]):
                continue
            t = problem.p_nominal.copy()
            t[i] = v
            out.append(t)
    return out


def sweep(problem, build_dir: Path, targets: list[np.ndarray], steps: int) -> dict:
    """The C closed loops of the steps to ``targets`` (at half of the problem's run)."""
    from nhcodegen.bind import CController
    from nhcodegen.simulate import STABILISED_TOL, final_deviation, run_closed_loop

    c = CController(build_dir)
    rows = []
    for target in targets:
        r = run_closed_loop(problem, c, steps=steps, schedule=_schedule(problem, target))
        s = r.summary()
        dev = final_deviation(problem, r.states, r.parameters[-1]) if s["feasible"] else float("inf")
        rows.append({"target": target.tolist(), "feasible": s["feasible"], "cost": s["cost"], "final_deviation": dev})
    c.close()
    return {"loops": rows, "feasible": sum(r["feasible"] for r in rows),
            "reached": sum(r["final_deviation"] < STABILISED_TOL for r in rows),
            "cost": float(sum(r["cost"] for r in rows if r["feasible"]))}


def rank_by_robustness(problem, problem_spec: str, controller: str, horizon: int, tail: int, model: str,
                       starts: int, seed: int, build_dir: Path, workers: int | None) -> dict:
    """The controller (the data set's horizons) with this network from ``starts`` random starts
    (C backend, nhcodegen robustness)."""
    from nhcodegen import robustness

    specs = robustness.build_specs(problem, problem_spec, [controller], ["c"], build_dir, model=model,
                                   horizons=(horizon, tail))
    row = robustness.run(problem, specs, problem_spec=problem_spec, starts=starts, seed=seed, workers=workers)["table"]
    (summary,) = row.values()
    return {k: summary[k] for k in ("stabilised_rate", "feasible_rate", "median_cost")}


def main(argv: list[str]) -> int:
    from nhcodegen.build import build
    from nhcodegen.codegen import BuildSettings
    from nhcodegen.models import default_model
    from nhcodegen.network import load_network
    from nhcodegen.robustness import initial_parameters, initial_states
    from nhcodegen.train import TrainSpec, train

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="data set from nhcodegen datagen (the first round's data)")
    ap.add_argument("--model", default=None, help="network of the first round's closed loop (default: the shipped one)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--starts", type=int, default=100, help="closed loops per round")
    ap.add_argument("--seed", type=int, default=1000, help="seed of the first round's starts (round r uses seed + r)")
    ap.add_argument("--every", type=int, default=5, help="label every k-th visited state")
    ap.add_argument("--loops", choices=("starts", "steps"), default=None,
                    help="starts: random initial states (constant parameters drawn in the box); steps: parameter "
                         "steps from x_init (default: steps with parameters, starts without)")
    ap.add_argument("--step-time", type=lambda v: tuple(float(a) for a in v.split(",")), default=None, metavar="LO,HI",
                    help="with --loops steps: the step's time drawn uniformly in [LO, HI] s (default: half of the run)")
    ap.add_argument("--from-box", action="store_true",
                    help="with --loops steps: the parameters before the step drawn in the box too (default: nominal)")
    ap.add_argument("--label-plan", action="store_true", help="label the planned x_M too (its optimal tail)")
    ap.add_argument("--sweep", type=int, default=0, help="rank the seeds by a sweep of K steps per parameter (C)")
    ap.add_argument("--controller", choices=("nh", "nh-soft"), default="nh",
                    help="the variant whose closed loops visit the states to label, and that ranks the seeds (--sweep, --rank-starts)")
    ap.add_argument("--rank-starts", type=int, default=0,
                    help="rank the seeds by a robustness run of the controller from K random starts (C; the most "
                         "starts stabilised, then the most feasible, then the lowest median J) instead of train's "
                         "nominal closed loop")
    ap.add_argument("--rank-seed", type=int, default=0, help="seed of --rank-starts' starts")
    ap.add_argument("--finetune", action="store_true",
                    help="each round trains from the round's closed-loop network (train --init) instead of new random draws")
    ap.add_argument("--closed-loop-weight", type=float, default=TrainSpec.closed_loop_weight,
                    help="loss weight of the closed-loop labels (all rounds') against 1 for the base data's (train --closed-loop-weight)")
    ap.add_argument("--hold-init", type=float, default=TrainSpec.hold_init,
                    help="with --finetune: weight holding the outputs at the round's closed-loop network's own (train --hold-init)")
    ap.add_argument("--lr", type=float, default=TrainSpec.lr, help="initial Adam learning rate (train --lr)")
    ap.add_argument("--val-fraction", type=float, default=0.1)
    ap.add_argument("--epochs", type=int, default=1500)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--hidden", default="32,32,32")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("-o", "--output", required=True)
    args = ap.parse_args(argv)
    if args.sweep and args.rank_starts:
        ap.error("--sweep and --rank-starts both rank the seeds: give one")
    if args.hold_init and not args.finetune:
        ap.error("--hold-init holds a fine-tune to the network it starts from: add --finetune or drop --hold-init")
    if args.model is not None and load_network(args.model).heads > 1:
        ap.error(f"--model {args.model}: has several heads; the rounds retrain one-head networks, so pass a one-head network")
    command = "python scripts/dagger.py " + " ".join(shlex.quote(a) for a in argv)
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    base = load_dataset(args.base)
    meta = base.meta
    problem_spec = meta["problem"]
    problem = load_problem(problem_spec)
    loops = args.loops or ("steps" if problem.n_p else "starts")
    M, T, gamma = int(meta["horizon"]), int(meta["tail"]), float(meta["gamma"])
    engine = build_c_engine(DataSpec(problem_spec, M, T, gamma, 1, 0, 0), problem)
    arrays = {k: v for k, v in base.arrays.items()}
    model = args.model
    history = []
    for rnd in range(args.rounds):
        nh_dir = out / f"round{rnd}_nh"
        build(BuildSettings(args.controller, M, T, problem_spec, model), nh_dir)
        seed = args.seed + rnd
        if loops == "steps" and problem.n_p:
            rng = np.random.default_rng(seed)
            jobs = []
            for _ in range(args.starts):
                target = rng.uniform(problem.p_lb, problem.p_ub)
                before = rng.uniform(problem.p_lb, problem.p_ub) if args.from_box else None
                t_step = None if args.step_time is None else float(rng.uniform(*args.step_time))
                jobs.append((problem.x_init.copy(), before, target, t_step))
            steps = problem.steps
        else:  # random starts, each with one constant parameter vector (none without parameters)
            P0 = initial_parameters(problem, args.starts, seed)
            jobs = [(x0, None, None, None) for x0 in initial_states(problem, args.starts, seed)]
            steps = problem.steps
            if P0 is not None:  # a step at t = 0 from nominal: constant over the run
                jobs = [(x0, None, p0, 0.0) for (x0, *_), p0 in zip(jobs, P0)]
        results = map_with_progress(_visit_and_label, jobs, workers=args.workers or 2, initializer=_init,
                                    initargs=(problem_spec, str(nh_dir), str(engine), steps, args.every, args.label_plan,
                                              M, T, gamma))
        X = np.array([x for r in results for x in r[0]])
        U = np.array([u for r in results for u in r[1]])
        P = np.array([q for r in results for q in r[2]]) if problem.n_p else None
        stab = float(np.mean([r[3] for r in results]))
        planned = int(sum(r[4] for r in results))
        rng = np.random.default_rng(seed)
        is_val = rng.uniform(size=len(X)) < args.val_fraction
        for split, sel in (("train", ~is_val), ("val", is_val)):
            n = int(sel.sum())
            arrays[f"{split}_X"] = np.concatenate([arrays[f"{split}_X"], X[sel]])
            arrays[f"{split}_U"] = np.concatenate([arrays[f"{split}_U"], U[sel]])
            if P is not None:
                arrays[f"{split}_P"] = np.concatenate([arrays[f"{split}_P"], P[sel]])
            arrays[f"{split}_iterations"] = np.concatenate([arrays[f"{split}_iterations"], np.zeros(n, dtype=np.int64)])
            arrays[f"{split}_fresh"] = np.concatenate([arrays[f"{split}_fresh"], np.ones(n, dtype=bool)])
            arrays[f"{split}_chain"] = np.concatenate([arrays[f"{split}_chain"], np.full(n, -1 - rnd, dtype=arrays[f"{split}_chain"].dtype)])
        dmeta = {**meta, "format": FORMAT, "samples": int(len(arrays["train_X"])), "val": int(len(arrays["val_X"])),
                 "content_hash": arrays_digest(arrays), "command": command,
                 "dagger": {"round": rnd, "base": meta.get("command"), "base_hash": meta["content_hash"],
                            "closed_loop_model": model or "shipped", "starts": args.starts, "seed": seed, "loops": loops,
                            "step_time": args.step_time, "from_box": args.from_box, "label_plan": args.label_plan,
                            "every": args.every, "labels_added": int(len(X)), "plan_labels_added": planned,
                            "rounds_so_far": history}}
        data_path = out / f"data_round{rnd}.npz"
        savez_deterministic(data_path, {**arrays, "metadata": np.array(json.dumps(dmeta, sort_keys=True))})
        init = (model or str(default_model(problem, "state", M, T))) if args.finetune else None
        spec = TrainSpec("state", args.epochs, tuple(int(h) for h in args.hidden.split(",")), lr=args.lr, init=init,
                         closed_loop_weight=args.closed_loop_weight, hold_init=args.hold_init)
        keep = args.seeds if (args.sweep and problem.n_p) or args.rank_starts else 1
        rep = train(data_path, spec, seeds=args.seeds, keep=keep, out_dir=out / f"models_round{rnd}", workers=args.workers,
                    progress=False, first_seed=args.first_seed,
                    command=command + f"  # round {rnd}: trains on {data_path.name}")
        best, sweeps = rep["best"], {}
        if args.sweep and problem.n_p:
            targets = sweep_targets(problem, args.sweep)
            for path in rep["kept"]:
                d = out / f"models_round{rnd}" / (Path(path).stem + "_nh")
                build(BuildSettings(args.controller, M, T, problem_spec, path), d)
                sweeps[path] = sweep(problem, d, targets, 2 * problem.steps)
                print(json.dumps({"model": path, **{k: v for k, v in sweeps[path].items() if k != "loops"}}), flush=True)
            best = min(rep["kept"], key=lambda q: (-sweeps[q]["feasible"], -sweeps[q]["reached"], sweeps[q]["cost"]))
            net = load_network(best)  # the sweep that ranked it travels with it
            net.metadata["sweep"] = {"command": command, "steps": 2 * problem.steps, **sweeps[best]}
            net.save(best)
        ranks = {}
        if args.rank_starts:
            for path in rep["kept"]:
                ranks[path] = rank_by_robustness(problem, problem_spec, args.controller, M, T, path, args.rank_starts,
                                                 args.rank_seed, out / f"models_round{rnd}" / (Path(path).stem + "_rank"),
                                                 args.workers)
                print(json.dumps({"model": path, **ranks[path]}), flush=True)
            best = min(rep["kept"], key=lambda q: (-ranks[q]["stabilised_rate"], -ranks[q]["feasible_rate"],
                                                   ranks[q]["median_cost"]))
            net = load_network(best)  # the ranking travels with it
            net.metadata["robustness_rank"] = {"command": command, "controller": args.controller,
                                               "starts": args.rank_starts, "seed": args.rank_seed, **ranks[best]}
            net.save(best)
        history.append({"round": rnd, "closed_loop_model": model or "shipped", "stabilised_on_training_starts": stab,
                        "labels_added": int(len(X)), "plan_labels_added": planned, "new_model": best,
                        "assumption1_max_inf_error": [s["assumption1_max_inf_error"] for s in rep["seeds"]],
                        "r2_val": [s["r2_val"] for s in rep["seeds"]],
                        "sweeps": {q: {k: v for k, v in s.items() if k != "loops"} for q, s in sweeps.items()},
                        "robustness_ranks": ranks})
        print(json.dumps(history[-1]), flush=True)
        model = best
    (out / "dagger.json").write_text(json.dumps({"command": command, "rounds": history}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
