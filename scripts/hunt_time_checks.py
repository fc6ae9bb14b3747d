"""Find the long stretches between two time checks of a solve, and whether they are the
solver's work or the machine's.

    python scripts/hunt_time_checks.py BUILD [STARTS] [--mumps]
    python scripts/hunt_time_checks.py BUILD [STARTS] --replay K [--mumps]

The states are those of ``nhcodegen bench --time-limit 0.005 --seed 0`` (uniform in the
state box, seed 0, the handle reset every 50 solves).

Without ``--replay``: each solve limited to 5 ms of CPU time; a solve above 7.5 ms of CPU is
printed with its longest stretch between checks and its time in the generated functions.

With ``--replay K``: no time limit (IPOPT's iteration cap only), so every solve does the same
work each time it is run from the same handle history. After the pass, the K solves with the
longest stretch are replayed three times each (reset, then the solves of its block of 50 up
to it) and the shortest of the replayed stretches is printed beside the first one. A stretch
that the same work does not repeat was the machine (the thread held back without a context
switch, as under a hypervisor), not the solver; the replayed figure is what an iteration of
the solver costs. Solves the scheduler switched out (a context switch of the thread during
the solve) are left out of the ranking, and a replay that was switched out is marked.
"""

import argparse
import gc
import sys
import time

import numpy as np

from nhcodegen.bench import thread_context_switches
from nhcodegen.bind import CController

LIMIT, REPORT_ABOVE, BLOCK = 0.005, 0.0075, 50


def states(p, starts: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.array([rng.uniform(p.x_lb, p.x_ub) for _ in range(starts)])


def run_block(c: CController, xs: np.ndarray, upto: int) -> tuple[float, int]:
    """Reset, solve the block of ``upto`` up to it; its longest stretch and context switches."""
    c.reset()
    for i in range(upto - upto % BLOCK, upto):
        c(xs[i])
    switches = thread_context_switches()
    c(xs[upto])
    return c.time_check_gap(), thread_context_switches() - switches


def hunt(c: CController, xs: np.ndarray) -> int:
    assert c.set_option("max_cpu_time", LIMIT) == 0
    found = 0
    for i, x in enumerate(xs):
        if i % BLOCK == 0:
            c.reset()
        t = time.thread_time()
        _, info = c(x)
        cpu = time.thread_time() - t
        if cpu > REPORT_ABOVE:
            found += 1
            print(f"solve {i}: CPU {cpu * 1e3:.2f} ms, wall {info.solve_time * 1e3:.2f} ms, longest stretch between "
                  f"checks {c.time_check_gap() * 1e3:.2f} ms, {info.iterations} iterations, {info.status}, "
                  f"functions {c.callback_time() * 1e3:.2f} ms, x0 {np.array2string(x, precision=4)}", flush=True)
    print(f"{found} of {len(xs)} solves above {REPORT_ABOVE * 1e3:g} ms of CPU (limit {LIMIT * 1e3:g} ms)")
    return 0


def replay(c: CController, xs: np.ndarray, worst: int) -> int:
    gaps, switches, iterations = np.empty(len(xs)), np.empty(len(xs), dtype=int), np.empty(len(xs), dtype=int)
    for i, x in enumerate(xs):
        if i % BLOCK == 0:
            c.reset()
        before = thread_context_switches()
        _, info = c(x)
        gaps[i], switches[i], iterations[i] = c.time_check_gap(), thread_context_switches() - before, info.iterations
        if (i + 1) % max(1, len(xs) // 10) == 0:
            print(f"pass: {i + 1}/{len(xs)}", flush=True)
    print(f"pass over {len(xs)} solves without a time limit: longest stretch median {np.median(gaps) * 1e3:.3f} ms, "
          f"p99.9 {np.percentile(gaps, 99.9) * 1e3:.3f} ms, max {gaps.max() * 1e3:.3f} ms; "
          f"{int(iterations.sum())} iterations")
    kept = np.flatnonzero(switches == 0)
    if kept.size == 0:
        print(f"every one of the {len(xs)} solves was switched out by the scheduler: nothing to replay")
        return 1
    print(f"{len(xs) - kept.size} solves were switched out by the scheduler; of the others the longest stretch: "
          f"p99.9 {np.percentile(gaps[kept], 99.9) * 1e3:.3f} ms, max {gaps[kept].max() * 1e3:.3f} ms")
    replayed = []
    for i in kept[np.argsort(gaps[kept])[::-1][:worst]]:
        tries = [run_block(c, xs, int(i)) for _ in range(3)]
        while all(switched for _, switched in tries) and len(tries) < 10:
            tries.append(run_block(c, xs, int(i)))
        clean = [g for g, switched in tries if switched == 0]
        if clean:
            replayed.append(min(clean))
        print(f"solve {i}: stretch {gaps[i] * 1e3:.3f} ms ({iterations[i]} iterations); replayed "
              f"{', '.join(f'{g * 1e3:.3f}' + ('*' if switched else '') for g, switched in tries)} ms "
              f"(* switched out, left out)" + (f", shortest {min(clean) * 1e3:.3f} ms" if clean else ""), flush=True)
    if not replayed:
        print("every replay was switched out by the scheduler: no figure")
        return 1
    print(f"the longest stretches of solves that kept the processor, replayed ({len(replayed)} of {worst}): at most "
          f"{max(replayed) * 1e3:.3f} ms (first seen up to {gaps[kept].max() * 1e3:.3f} ms)")
    return 0


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("build")
    parser.add_argument("starts", nargs="?", type=int, default=30000)
    parser.add_argument("--replay", type=int, metavar="K", help="no time limit; replay the K longest stretches")
    parser.add_argument("--mumps", action="store_true", help="IPOPT's MUMPS instead of nhcodegen's KKT solver")
    args = parser.parse_args(argv)
    if args.starts < 1 or (args.replay is not None and args.replay < 1):
        parser.error("STARTS and K must be at least 1")
    gc.collect()
    gc.disable()  # the collector's pauses would land in a solve's CPU time
    with CController(args.build) as c:
        if args.mumps:
            assert c.set_option("linear_solver_mumps", 1) == 0
        xs = states(c.problem(), args.starts)
        return hunt(c, xs) if args.replay is None else replay(c, xs, args.replay)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
