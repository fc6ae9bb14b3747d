"""IPOPT iterations of a C controller's closed loop, summed over phases of the loop (load-independent):

    .venv/bin/python scripts/iterations_by_phase.py PROBLEM STEPS CUTS BUILD[:OPTION=VALUE...] ...

CUTS: comma-separated first steps of the phases after the first (``1,15,19,114``: step 0, 1-14,
15-18, 19-113, 114 on). Each BUILD (a directory of ``nhcodegen build``) runs the problem's plant from
x_init for STEPS steps, with the runtime options given after it. One Markdown row per build: the
phases' iterations, the total, J and the most iterations of one solve.
"""

from __future__ import annotations

import sys

from nhcodegen.bind import CController
from nhcodegen.problem import load_problem
from nhcodegen.simulate import run_closed_loop


def main(argv: list[str]) -> int:
    if len(argv) < 4:
        print(__doc__, file=sys.stderr)
        return 2
    problem, steps, cuts = load_problem(argv[0]), int(argv[1]), [int(c) for c in argv[2].split(",")]
    edges = [0, *cuts, steps]
    print("| build | " + " | ".join(f"steps {a}-{b - 1}" for a, b in zip(edges[:-1], edges[1:])) + " | total | J | most |")
    for spec in argv[3:]:
        path, *options = spec.split(":")
        with CController(path) as c:
            for item in options:
                name, value = item.split("=")
                if c.set_option(name, float(value)) != 0:
                    print(f"error: {path}: option {item} refused", file=sys.stderr)
                    return 1
            loop = run_closed_loop(problem, c, steps=steps)
        it = loop.iterations
        phases = " | ".join(str(int(it[a:b].sum())) for a, b in zip(edges[:-1], edges[1:]))
        failed = loop.first_failure_step
        note = f" (failed at step {failed})" if failed is not None else ""
        print(f"| {spec}{note} | {phases} | {int(it.sum())} | {loop.cost:.6f} | {int(it.max())} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
