"""Average trained networks into one (``nhcodegen.network.average``):

    .venv/bin/python scripts/average_networks.py OUT.npz NET.npz NET.npz [NET.npz ...]

The output network's value is the mean of theirs at every input, exactly (one wider MLP: hidden
layers block-diagonal), so ``--model OUT.npz`` runs the average of K networks as one network, at
K times the width. The networks must share kind, layers, sizes and scaling (trained on one data
set). The metadata is the first network's, plus ``average_of`` (their digests) and this command.
"""

from __future__ import annotations

import argparse
import shlex
import sys

from nhcodegen.errors import NhError
from nhcodegen.network import average, load_network


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("output", help="network file to write")
    parser.add_argument("networks", nargs="+", help="network files written by nhcodegen train")
    args = parser.parse_args(argv)
    try:
        net = average([load_network(p) for p in args.networks])
    except NhError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    net.metadata["average_command"] = shlex.join(["python", "scripts/average_networks.py", *argv])
    net.save(args.output)
    print(f"wrote {args.output}: the mean of {len(args.networks)} networks, hidden widths {net.metadata['hidden']}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
