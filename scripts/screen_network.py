"""Run the tests a new shipped network most often breaks, with NET in place of the shipped network
of its problem and horizons, in a throwaway git worktree of HEAD (the checkout itself is not touched):

    .venv/bin/python scripts/screen_network.py NET [--tests TEST_ID ...] [--workers N]

A network that stabilises more random starts can still cost the solvers near rest: the pure-C RTI's
warm steps, the pure-C SQP's iterations, the Cortex-M7 RTI loop's agreement with the native one,
the Gauss-Newton network Hessian and the soft variant's C/Python agreement (docs/robustness.md,
"Holding the fine-tune to the network it starts from"). These tests check them; run this before
proposing NET as the shipped network, then the whole suite with it. Exit status: pytest's.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
NEAR_REST_TESTS = (
    "tests/test_sqp.py",
    "tests/test_cortex_m7.py",
    "tests/test_bind.py::test_network_hessian_gauss_newton_same_solution",
    "tests/test_variants.py::test_soft_variant_c_equals_python_where_the_penalty_acts",
)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("network", help="network file written by nhcodegen train")
    parser.add_argument("--tests", nargs="+", default=list(NEAR_REST_TESTS), help="pytest ids to run instead")
    parser.add_argument("--workers", type=int, default=2, help="pytest-xdist workers")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(REPO))
    from nhcodegen.errors import NhError
    from nhcodegen.models import default_model
    from nhcodegen.network import load_network
    from nhcodegen.problem import Problem

    try:
        net = load_network(args.network)
        meta = net.metadata
        if "problem_description" not in meta:
            raise NhError(f"network file {args.network}: its metadata does not embed its problem; retrain it with nhcodegen train")
        problem = Problem.from_description(meta["problem_description"])
        shipped = Path(default_model(problem, net.kind, int(meta["horizon"]), int(meta["tail"])))
    except NhError as err:
        print(f"screen_network: error: {err}", file=sys.stderr)
        return 1
    relative = shipped.resolve().relative_to(REPO)
    tree = Path(tempfile.mkdtemp(prefix="screen_network_"))
    try:
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "--quiet", str(tree), "HEAD"], check=True)
        shutil.copyfile(args.network, tree / relative)
        print(f"screen_network: {args.network} in place of {relative} (worktree of HEAD at {tree})", flush=True)
        # the worktree's package first on the path, ahead of the checkout's editable install
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tree), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-n", str(args.workers), "--dist", "loadfile",
               *args.tests]
        return subprocess.run(cmd, cwd=tree, env=env).returncode
    finally:
        subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)], check=False)
        shutil.rmtree(tree, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
