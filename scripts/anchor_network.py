"""Anchor a trained state network at its problem's regulated point (what ``train --anchor`` does
after fitting), for a network trained without it:

    .venv/bin/python scripts/anchor_network.py IN.npz OUT.npz

The output's mean is shifted so that x_M = x_ref maps exactly onto the tail x_ref, ..., x_ref
(``nhcodegen.train.anchor_at_reference``); weights are unchanged. The metadata keeps everything
it had (its metrics and closed loop are the unanchored network's) and adds ``anchor``: the shift
and this command.
"""

from __future__ import annotations

import argparse
import shlex
import sys

from nhcodegen.errors import NhError
from nhcodegen.network import load_network
from nhcodegen.problem import Problem, load_problem
from nhcodegen.train import anchor_at_reference


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("network", help="state network file written by nhcodegen train")
    parser.add_argument("output", help="anchored network file to write")
    parser.add_argument("--problem", default=None, help="built-in name or model file, for a network whose metadata does "
                        "not embed its problem (default: the embedded one)")
    args = parser.parse_args(argv)
    try:
        net = load_network(args.network, kind="state")
        if "anchor" in net.metadata:
            raise NhError(f"network file {args.network}: already anchored")
        if args.problem is not None:
            problem = load_problem(args.problem)
        elif "problem_description" in net.metadata:
            problem = Problem.from_description(net.metadata["problem_description"])
        else:
            raise NhError(f"network file {args.network}: its metadata does not embed its problem; pass --problem")
        shift = anchor_at_reference(net, problem)
    except NhError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    net.metadata["anchor"] = {"shift": shift, "command": shlex.join(["python", "scripts/anchor_network.py", *argv])}
    net.save(args.output)
    print(f"wrote {args.output}: output shifted by at most {shift:.3g} so that x_ref maps onto its own tail")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
