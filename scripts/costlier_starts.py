"""Why a neural horizon controller's closed loop costs more than the baseline's, start by start.

    .venv/bin/python scripts/costlier_starts.py RECORDS [--problem F] [--ratio 1.2] [--steps 40]
        [--starts S,S,...] [--workers W] [--json OUT]

RECORDS: the per-start records of ``nhcodegen robustness`` run with a network controller (nh,
nh-soft, nh-nobounds) and the baseline on the same starts. For every start where the network
controller's J is above ``ratio`` times the baseline's, its Python twin (the robustness command's
``--backend python`` controller) replays the closed loop from the record's x0 (at the record's
parameters p0, held: a ``--param`` schedule of the run is not replayed). At each step the
NH objective (the M stages plus the network's tail) at its own plan is set against:

- the NH objective at the baseline's plan from the same state (its first M stages; the baseline
  solved from scratch with every cold starting point), and the NH solve started from that plan;
- the true objective of both plans: the network's tail replaced by the optimum of the tail problem
  from the plan's x_M (Phi_gamma with M = 0 and the network's gamma, best of every cold starting
  point), which is what the network was trained to predict.

The first step where the two plans part by more than ``--tol`` (relative) names the cause:

- ``local minimum`` (``first solve`` at step 0, else ``warm solve``): the NH solve started from the
  baseline's plan reaches a lower NH objective, so the controller's IPOPT run sits in a worse
  minimum of its own objective (the levers: cold_starts, reseed_starts);
- ``network error``: the NH objective is lowest at the controller's own plan, but that plan's true
  objective is higher than the baseline plan's. The network's error at each plan's x_M (its tail
  cost less the true one, printed) says which way: optimistic at its own x_M, or pessimistic at
  the baseline's, which steers the optimiser off the better plan (the lever: the network's fit
  there);
- ``none within the steps``: the plans agree over the steps examined.
"""

from __future__ import annotations

import argparse
import json
import sys
from multiprocessing import Pool
from pathlib import Path

import casadi as ca
import numpy as np

from nhcodegen.controllers import PythonMPC, accepted, tail_problem
from nhcodegen.errors import NhError
from nhcodegen.options import COLD_GUESSES
from nhcodegen.problem import load_problem
from nhcodegen.robustness import ControllerSpec
from nhcodegen.variants import NETWORK_KIND

CAUSES = ("first solve", "warm solve", "network error", "none within the steps")
PESSIMISTIC, OPTIMISTIC = "pessimistic at the baseline's x_M", "optimistic at its own"


def larger_error(own: dict[str, float], at_base: dict[str, float]) -> str:
    """Which of the network's errors is larger where the NH objective prefers the truly worse plan:
    its tail priced too high at the baseline's x_M, or too low at its own."""
    too_high = at_base["nh_objective"] - at_base["true_objective"]
    too_low = own["true_objective"] - own["nh_objective"]
    return PESSIMISTIC if too_high > too_low else OPTIMISTIC


def read_pairs(records: Path, ratio: float, only: list[int] | None) -> list[tuple[dict, dict]]:
    """(network controller's record, baseline's record) of each start costing more than ratio x."""
    try:
        rows = [json.loads(line) for line in records.read_text().splitlines() if line.strip()]
    except OSError as exc:
        raise NhError(f"{records}: cannot read it ({exc.strerror}); pass the records.jsonl of nhcodegen robustness") from None
    except json.JSONDecodeError as exc:
        raise NhError(f"{records}: line {exc.lineno} is not JSON; pass the records.jsonl of nhcodegen robustness") from None
    base = {r["start"]: r for r in rows if r["controller"] == "baseline"}
    nets = [r for r in rows if NETWORK_KIND.get(r["controller"]) == "state"]
    if not base or not nets:
        raise NhError(f"{records}: needs the records of a state-network controller (nh, nh-soft, nh-nobounds) and of "
                      "the baseline; run nhcodegen robustness --controllers nh-soft,baseline")
    if len({(r["controller"], r["backend"]) for r in nets}) > 1:
        raise NhError(f"{records}: holds more than one network controller or backend; run robustness with one")
    pairs = [(r, base[r["start"]]) for r in nets if r["start"] in base and (only is None or r["start"] in only)]
    return [(r, b) for r, b in pairs if only is not None or r["cost"] > ratio * b["cost"]]


class Replay:
    """The Python twins of one records file's controllers, and the tail problem that prices a plan."""

    def __init__(self, problem, net_record: dict, base_record: dict):
        self.problem = problem
        spec = ControllerSpec(net_record["controller"], net_record["horizon"], net_record["tail"], "python",
                              model=net_record.get("model"))
        self.nh: PythonMPC = spec.make(problem)
        self.base: PythonMPC = ControllerSpec("baseline", base_record["horizon"], 0, "python",
                                              cold_starts=COLD_GUESSES).make(problem)
        ocp = self.nh.ocp
        self.M = ocp.M
        self.objective = ca.Function("nh_objective", [ocp.w, ocp.p], [ocp.f])
        gamma = float(ocp.network.metadata.get("gamma", 0.0))
        self.tail_problem = tail_problem(problem, ocp.spec.tail, gamma)

    def true_tail(self, x_M: np.ndarray, params) -> np.ndarray | None:
        """The tail problem's best optimum from x_M over the cold starting points (None: none solved)."""
        tp, best = self.tail_problem, None
        for g in range(COLD_GUESSES):
            guess = tp.ocp.cold_guess(x_M, g, params)
            if guess is None:
                continue
            sol, info = tp.solve(x_M, guess, params=params, cold=True)
            if accepted(sol, info) and (best is None or info.objective < best[0]):
                best = (info.objective, tp.ocp.states(np.asarray(sol["x"]).reshape(-1), params)[1:])
        return None if best is None else best[1]

    def priced(self, w: np.ndarray, p: np.ndarray, params) -> dict[str, float]:
        """A plan's NH objective, its network tail's terms, and its true objective."""
        ocp = self.nh.ocp
        f = float(self.objective(w, p))
        stages = float(ocp.stage_objective(w, p))
        true_tail = self.true_tail(ocp.states(w, params)[self.M], params)
        # the network's terms are what the objective adds to the stages' (of several heads, their
        # soft minimum, not the chosen head's terms alone)
        net = f - stages
        true = np.nan if true_tail is None else stages + ocp.tail_objective(true_tail, p)
        return {"nh_objective": f, "network_tail": net, "true_objective": float(true)}

    def explain(self, net_record: dict, base_record: dict, steps: int, tol: float) -> dict:
        problem, nh, base, ocp = self.problem, self.nh, self.base, self.nh.ocp
        params = None if not problem.n_p else np.asarray(net_record["p0"], dtype=float)
        x = np.asarray(net_record["x0"], dtype=float)
        plant = problem.plant()
        nh.reset()
        if params is not None:
            nh.set_parameters(params)
            base.set_parameters(params)
        out = {"start": net_record["start"], "controller": net_record["controller"], "cost": net_record["cost"],
               "baseline_cost": base_record["cost"], "cause": "none within the steps", "step": None}
        for t in range(steps):
            u, info = nh(x)
            base.reset()
            _, base_info = base(x)
            if not (info.success and base_info.success):  # a failed solve has no plan to compare
                x = plant(x, u, params)
                continue
            p = ocp.nlp_parameter(x, params)
            xb, ub = base.ocp.states(base.w_opt, params), base.ocp.inputs(base.w_opt)
            w_base = ocp.decision_vector(xb[:self.M + 1], ub[:self.M])
            own, at_base = self.priced(nh.w_opt, p, params), self.priced(w_base, p, params)
            sol, from_base = nh.solve(x, w_base, cold=True)
            lower = accepted(sol, from_base) and from_base.objective < own["nh_objective"] - tol * abs(own["nh_objective"])
            truly_worse = own["true_objective"] > at_base["true_objective"] + tol * abs(at_base["true_objective"])
            if lower or truly_worse:
                if not lower:
                    out["larger_error"] = larger_error(own, at_base)
                out.update(cause=("first solve" if t == 0 else "warm solve") if lower else "network error", step=t,
                           state=x.tolist(), own_plan=own, baseline_plan=at_base, own_solver_objective=info.objective,
                           nh_from_baseline_plan=from_base.objective if accepted(sol, from_base) else None,
                           baseline_objective=base_info.objective)
                return out
            x = plant(x, u, params)
        return out


_W: dict = {}


def _init(problem_spec: str, first: tuple[dict, dict]) -> None:
    problem = load_problem(problem_spec)
    _W.update(problem=problem, replay=Replay(problem, *first))


def _explain(job: tuple[dict, dict, int, float]) -> dict:
    return _W["replay"].explain(*job)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("records", type=Path, help="records.jsonl of nhcodegen robustness (a network controller and the baseline)")
    parser.add_argument("--problem", default="pendulum", help="the problem of the robustness run (name or model file)")
    parser.add_argument("--ratio", type=float, default=1.2, help="examine the starts whose J is above this times the baseline's")
    parser.add_argument("--starts", help="comma-separated starts to examine instead (whatever their cost)")
    parser.add_argument("--steps", type=int, default=40, help="steps of each closed loop examined")
    parser.add_argument("--tol", type=float, default=0.02, help="relative difference of objectives that counts")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--json", type=Path, help="write the findings here (one JSON document)")
    args = parser.parse_args(argv)
    try:
        if args.steps < 1 or args.workers < 1 or not args.ratio > 0 or not args.tol >= 0:
            raise NhError("--steps and --workers must be at least 1, --ratio > 0 and --tol >= 0")
        try:
            only = None if args.starts is None else [int(s) for s in args.starts.split(",")]
        except ValueError:
            raise NhError(f"--starts {args.starts}: give comma-separated start numbers, e.g. --starts 3,81") from None
        pairs = read_pairs(args.records, args.ratio, only)
        if not pairs:
            raise NhError(f"{args.records}: no start costs more than {args.ratio} x the baseline's; lower --ratio")
        jobs = [(r, b, args.steps, args.tol) for r, b in pairs]
        # here first: a bad problem or network is refused in one line, not in a worker's initializer
        _init(args.problem, pairs[0])
        if args.workers == 1 or len(jobs) == 1:
            found = [_explain(job) for job in jobs]
        else:
            with Pool(min(args.workers, len(jobs)), initializer=_init, initargs=(args.problem, pairs[0])) as pool:
                found = pool.map(_explain, jobs)
    except NhError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"{len(found)} starts of {args.records} examined ({found[0]['controller']} against the baseline, "
          f"{args.steps} steps each, tolerance {args.tol:.0%})")
    print(f"{'start':>5} {'J':>9} {'J base':>9}  {'cause':<22} {'step':>4}  {'own plan: NH / true (net error)':>34}"
          f"  {'baseline plan: NH / true (net error)':>36}")
    for f in found:
        row = f"{f['start']:>5} {f['cost']:>9.1f} {f['baseline_cost']:>9.1f}  {f['cause']:<22} "
        if f["step"] is None:
            print(row + "   -")
            continue
        o, b = f["own_plan"], f["baseline_plan"]
        print(row + f"{f['step']:>4}  " + "  ".join(
            f"{q['nh_objective']:10.1f} / {q['true_objective']:8.1f} ({q['nh_objective'] - q['true_objective']:+8.1f})"
            for q in (o, b)))
    counts = {c: sum(f["cause"] == c for f in found) for c in CAUSES}
    split = {e: sum(f.get("larger_error") == e for f in found) for e in (PESSIMISTIC, OPTIMISTIC)}
    print("by cause: " + ", ".join(f"{c} {n}" for c, n in counts.items()))
    print("network errors by the larger error: " + ", ".join(f"{e} {n}" for e, n in split.items()))
    if args.json:
        args.json.write_text(json.dumps({"records": str(args.records), "ratio": args.ratio, "steps": args.steps,
                                         "tol": args.tol, "counts": counts,
                                         "network_errors_by_larger_error": split, "starts": found}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
