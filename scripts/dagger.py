"""Retrain a state network on the states its own closed loop visits (DAgger).

Each round builds the neural horizon controller with the current network, runs its
closed loop (C backend) from seeded random starts, labels every ``--every``-th visited
state with the data-generation OCP Phi_gamma (its generated C solver, as ``datagen
--engine c``), appends the labels to the data set, and retrains. The network the
closed loop fails on is thereby trained where it failed: the states a wrong tail
prediction leads to are outside the sampling box's optima the base data covers.

    .venv/bin/python scripts/dagger.py --base data/pendulum_8_22_c.npz --rounds 2 -o models/dagger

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


def _init(problem_spec: str, nh_build: str, engine_build: str, steps: int, every: int, queue) -> None:
    from nhcodegen.bind import CController
    from nhcodegen.dataset import CEngine

    problem = load_problem(problem_spec)
    _W.update(problem=problem, nh=CController(nh_build), engine=CEngine(engine_build), steps=steps, every=every)


def _visit_and_label(x0: np.ndarray):
    from nhcodegen.ocp import x0_outside_box
    from nhcodegen.simulate import run_closed_loop

    p = _W["problem"]
    r = run_closed_loop(p, _W["nh"], steps=_W["steps"], x_init=x0, stop_on_failure=False)
    X, U = [], []
    for x in r.states[:-1:_W["every"]]:
        if x0_outside_box(p, x):
            continue
        states, inputs, info = _W["engine"].solve(x, True)
        if info.success:
            X.append(states)
            U.append(inputs)
    stab = bool(np.abs(r.states[-1]).max() < 0.05)
    return X, U, stab


def main(argv: list[str]) -> int:
    from nhcodegen.build import build
    from nhcodegen.codegen import BuildSettings
    from nhcodegen.robustness import initial_states
    from nhcodegen.train import TrainSpec, train

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="data set from nhcodegen datagen (the first round's data)")
    ap.add_argument("--model", default=None, help="network of the first round's closed loop (default: the shipped one)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--starts", type=int, default=100, help="closed loops per round")
    ap.add_argument("--seed", type=int, default=1000, help="seed of the first round's starts (round r uses seed + r)")
    ap.add_argument("--every", type=int, default=5, help="label every k-th visited state")
    ap.add_argument("--val-fraction", type=float, default=0.1)
    ap.add_argument("--epochs", type=int, default=1500)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--hidden", default="32,32,32")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("-o", "--output", required=True)
    args = ap.parse_args(argv)
    command = "python scripts/dagger.py " + " ".join(shlex.quote(a) for a in argv)
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    base = load_dataset(args.base)
    meta = base.meta
    problem_spec = meta["problem"]
    problem = load_problem(problem_spec)
    M, T, gamma = int(meta["horizon"]), int(meta["tail"]), float(meta["gamma"])
    engine = build_c_engine(DataSpec(problem_spec, M, T, gamma, 1, 0, 0), problem)
    arrays = {k: v for k, v in base.arrays.items()}
    model = args.model
    history = []
    for rnd in range(args.rounds):
        nh_dir = out / f"round{rnd}_nh"
        build(BuildSettings("nh", M, T, problem_spec, model), nh_dir)
        x0s = initial_states(problem, args.starts, args.seed + rnd)
        results = map_with_progress(_visit_and_label, list(x0s), workers=args.workers or 2, initializer=_init,
                                    initargs=(problem_spec, str(nh_dir), str(engine), problem.steps, args.every))
        X = np.array([x for r in results for x in r[0]])
        U = np.array([u for r in results for u in r[1]])
        stab = float(np.mean([r[2] for r in results]))
        rng = np.random.default_rng(args.seed + rnd)
        is_val = rng.uniform(size=len(X)) < args.val_fraction
        for split, sel in (("train", ~is_val), ("val", is_val)):
            n = int(sel.sum())
            arrays[f"{split}_X"] = np.concatenate([arrays[f"{split}_X"], X[sel]])
            arrays[f"{split}_U"] = np.concatenate([arrays[f"{split}_U"], U[sel]])
            arrays[f"{split}_iterations"] = np.concatenate([arrays[f"{split}_iterations"], np.zeros(n, dtype=np.int64)])
            arrays[f"{split}_fresh"] = np.concatenate([arrays[f"{split}_fresh"], np.ones(n, dtype=bool)])
            arrays[f"{split}_chain"] = np.concatenate([arrays[f"{split}_chain"], np.full(n, -1 - rnd, dtype=arrays[f"{split}_chain"].dtype)])
        dmeta = {**meta, "format": FORMAT, "samples": int(len(arrays["train_X"])), "val": int(len(arrays["val_X"])),
                 "content_hash": arrays_digest(arrays), "command": command,
                 "dagger": {"round": rnd, "base": meta.get("command"), "base_hash": meta["content_hash"],
                            "closed_loop_model": model or "shipped", "starts": args.starts, "seed": args.seed + rnd,
                            "every": args.every, "labels_added": int(len(X)), "rounds_so_far": history}}
        data_path = out / f"data_round{rnd}.npz"
        savez_deterministic(data_path, {**arrays, "metadata": np.array(json.dumps(dmeta, sort_keys=True))})
        spec = TrainSpec("state", args.epochs, tuple(int(h) for h in args.hidden.split(",")))
        rep = train(data_path, spec, seeds=args.seeds, keep=1, out_dir=out / f"models_round{rnd}", workers=args.workers,
                    progress=False, command=command + f"  # round {rnd}: trains on {data_path.name}")
        history.append({"round": rnd, "closed_loop_model": model or "shipped", "stabilised_on_training_starts": stab,
                        "labels_added": int(len(X)), "new_model": rep["best"],
                        "assumption1_max_inf_error": [s["assumption1_max_inf_error"] for s in rep["seeds"]],
                        "r2_val": [s["r2_val"] for s in rep["seeds"]]})
        print(json.dumps(history[-1]), flush=True)
        model = rep["best"]
    (out / "dagger.json").write_text(json.dumps({"command": command, "rounds": history}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
