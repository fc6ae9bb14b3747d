"""Closed loops of one C controller over a list of parameter schedules, one line each.

    .venv/bin/python scripts/schedule_sweep.py build/setpoint --steps 300 \
        p_ref=-1@3 p_ref=-0.75@3 p_ref=0.5@3 p_ref=1@3

Prints per schedule: feasible, the first failed step, J, the final state, the max-norm
deviation of the final state from the regulated point in force (and whether it is below the
summary's ``stabilised`` tolerance), then the count of loops that end there.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def main(argv: list[str]) -> int:
    from nhcodegen.bind import CController
    from nhcodegen.parameters import parse_schedule
    from nhcodegen.simulate import STABILISED_TOL, final_deviation, run_closed_loop

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("build", help="build directory of the C controller (nhcodegen build)")
    ap.add_argument("schedules", nargs="+", metavar="SCHEDULE", help="NAME=VALUE[@TIME],... as simulate's --param")
    ap.add_argument("--steps", type=int, default=None, help="closed-loop steps (default: the problem's)")
    ap.add_argument("--json", action="store_true", help="one JSON object per line")
    args = ap.parse_args(argv)
    c = CController(args.build)
    problem = c.problem()
    reached = 0
    for text in args.schedules:
        r = run_closed_loop(problem, c, steps=args.steps, schedule=parse_schedule(text, problem))
        s = r.summary()
        dev = final_deviation(problem, r.states, r.final_parameters)
        reached += bool(s["feasible"] and dev < STABILISED_TOL)
        row = {"schedule": text, "feasible": s["feasible"], "first_failure_step": s["first_failure_step"],
               "cost": s["cost"], "final_state": r.states[-1].tolist(), "final_deviation": dev}
        print(json.dumps(row) if args.json else
              f"{text}: feasible {s['feasible']} (first failure {s['first_failure_step']}), J {s['cost']:.4f}, "
              f"final state {np.array2string(r.states[-1], precision=4)}, deviation {dev:.4f}", flush=True)
    print(f"{reached} of {len(args.schedules)} end within {STABILISED_TOL} of the regulated point (max-norm)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
