"""Find the solves whose CPU time runs well past max_cpu_time, and print them with their
longest stretch between two time checks and their time in the generated functions.

    python scripts/hunt_time_checks.py BUILD [STARTS] [--mumps]

The same states as ``nhcodegen bench --time-limit 0.005 --clock cpu --seed 0`` (uniform in
the state box, seed 0, the handle reset every 50 solves), each limited to 5 ms of CPU time;
a solve above 7.5 ms of CPU is printed. ``--mumps``: IPOPT's MUMPS instead of nhcodegen's
KKT solver.
"""

import gc
import sys
import time

import numpy as np

from nhcodegen.bind import CController

LIMIT, REPORT_ABOVE = 0.005, 0.0075


def main(argv: list[str]) -> int:
    args = [a for a in argv if not a.startswith("--")]
    build, starts = args[0], int(args[1]) if len(args) > 1 else 30000
    rng = np.random.default_rng(0)
    gc.collect()
    gc.disable()  # the collector's pauses would land in a solve's CPU time
    found = 0
    with CController(build) as c:
        p = c.problem()
        assert c.set_option("max_cpu_time", LIMIT) == 0
        if "--mumps" in argv:
            assert c.set_option("linear_solver_mumps", 1) == 0
        for i in range(starts):
            if i % 50 == 0:
                c.reset()
            x = rng.uniform(p.x_lb, p.x_ub)
            t = time.thread_time()
            _, info = c(x)
            cpu = time.thread_time() - t
            if cpu > REPORT_ABOVE:
                found += 1
                print(f"solve {i}: CPU {cpu * 1e3:.2f} ms, wall {info.solve_time * 1e3:.2f} ms, longest stretch between "
                      f"checks {c.time_check_gap() * 1e3:.2f} ms, {info.iterations} iterations, {info.status}, "
                      f"functions {c.callback_time() * 1e3:.2f} ms, x0 {np.array2string(x, precision=4)}", flush=True)
    print(f"{found} of {starts} solves above {REPORT_ABOVE * 1e3:g} ms of CPU (limit {LIMIT * 1e3:g} ms)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
