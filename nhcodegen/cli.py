"""Command-line interface: ``nhcodegen <command>``; every command has ``--help``."""

from __future__ import annotations

import argparse
import json
import shlex
import signal
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .errors import NhError

COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {}


def command(name: str):
    def register(fn):
        COMMANDS[name] = fn
        return fn
    return register


def _fmt_command(argv: list[str]) -> str:
    return "nhcodegen " + " ".join(shlex.quote(a) for a in argv)


def _add_problem(p: argparse.ArgumentParser, made_for: str | None = None) -> None:
    default = f"the one {made_for} was made for" if made_for else "pendulum"
    p.add_argument("--problem", default=None,
                   help=f"built-in problem name or a Python model file defining problem() (default: {default})")


def _progress(args: argparse.Namespace) -> bool:
    """Progress bars only on a terminal (a log gets none) or when asked with --progress."""
    return bool(getattr(args, "progress", False)) or (not getattr(args, "json", False) and sys.stderr.isatty())


def _problem_of(args: argparse.Namespace, made_for, artefact: str):
    """The problem an artefact was made for; an explicit --problem must be the same one."""
    from .problem import check_same_problem, load_problem

    if args.problem is not None:
        check_same_problem(made_for, load_problem(args.problem), artefact)
    return made_for


def _add_param(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--param", default=None, metavar="NAME=VALUE[@TIME],...",
                   help=f"run-time parameters of {what}: NAME is VALUE from TIME [s] on (no @TIME: from the start), "
                        "its nominal value before; comma-separated, e.g. p_ref=0.5@3 (problems with parameters only)")


def _add_controller(p: argparse.ArgumentParser, *, default: str, choices) -> None:
    p.add_argument("--controller", default=default, choices=choices, help="controller variant")
    p.add_argument("--horizon", type=int, default=None, help="horizon with the real model (default: the problem's N for baseline, M otherwise)")
    p.add_argument("--tail", type=int, default=None, help="network tail length (default: N - M for network controllers, 0 otherwise)")
    p.add_argument("--model", default=None, help="network file (default: the shipped network for the pendulum (8, 22))")


def build_parser() -> argparse.ArgumentParser:
    from .dataset import OFFPATH_SPREAD, REFERENCE_SPREAD

    fmt = argparse.ArgumentDefaultsHelpFormatter
    parser = argparse.ArgumentParser(prog="nhcodegen", description="Neural Horizon MPC: define in Python, generate C.", formatter_class=fmt)
    from . import __version__

    parser.add_argument("--version", action="version", version=f"nhcodegen {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    from .variants import CONTROLLERS, DEFAULT, OPTIMISING

    p = sub.add_parser("simulate", help="run a closed loop and report cost, feasibility and timing", formatter_class=fmt)
    _add_problem(p)
    _add_controller(p, default="baseline", choices=CONTROLLERS)
    p.add_argument("--backend", default="python", choices=("python", "c"), help="pure-Python CasADi+IPOPT, or the compiled C controller")
    p.add_argument("--build", default=None, help="build directory of the C controller (with --backend c)")
    p.add_argument("--steps", type=int, default=None, help="closed-loop steps (default: the problem's, 250 for the pendulum)")
    p.add_argument("--warm-start", default="primal", choices=("primal", "primal-dual"), help="warm start of each solve")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--plot", default=None, metavar="FILE.png", help="write a PNG of states, input and solve time")
    p.add_argument("--check", action="store_true", help="exit with status 3 when the closed loop is infeasible")
    _add_param(p, "the closed loop")

    p = sub.add_parser("datagen", help="generate training data with the constraint-tightened OCP Phi_gamma", formatter_class=fmt)
    _add_problem(p)
    p.add_argument("--horizon", type=int, default=None, help="M: stages of the real model in the neural horizon controller (default: the problem's M)")
    p.add_argument("--tail", type=int, default=None, help="N - M: stages the network predicts, tightened by gamma (default: the problem's N - M)")
    p.add_argument("--gamma", type=float, default=0.25, help="tightening of the tail stages (infinity-norm ball)")
    p.add_argument("--engine", default="python", choices=("python", "c"),
                   help="solver of Phi_gamma: CasADi + IPOPT, or its generated C controller (built first, several times faster)")
    p.add_argument("--samples", type=int, default=25000, help="training samples")
    p.add_argument("--val", type=int, default=5000, help="validation samples")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same file)")
    p.add_argument("--fresh-prob", type=float, default=0.1,
                   help="probability of a fresh draw after each solve (else the chain continues from x_1): lower "
                        "gives longer chains, more samples near the regulated points")
    p.add_argument("--reference-prob", type=float, default=0.0,
                   help="probability that a fresh draw starts near a regulated point, x_ref(p') for another p' in the "
                        "parameter box (plus a perturbation, --reference-spread), instead of uniformly in the sampling box: "
                        "data on the moves between equilibria, such as a setpoint step")
    p.add_argument("--reference-spread", type=float, default=REFERENCE_SPREAD,
                   help="half-width of the uniform perturbation of a start near a regulated point, as a fraction of the "
                        "sampling half-width")
    p.add_argument("--offpath-ratio", type=float, default=0.0,
                   help="off-path samples per sample of each split: states x_M of the samples moved by a random "
                        "perturbation, each labelled by the tail problem solved from it (the optimiser of the "
                        "controller explores x_M beside the optimal paths; the network must be right there too)")
    p.add_argument("--offpath-spread", default=",".join(f"{s:g}" for s in OFFPATH_SPREAD),
                   help="comma-separated half-widths of the off-path perturbations, as fractions of the sampling "
                        "half-width; each state draws one")
    p.add_argument("--workers", type=int, default=None, help="parallel processes (default: all cores)")
    p.add_argument("-o", "--output", required=True, help="output .npz file")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")

    p = sub.add_parser("build", help="generate the C controller and build libnhmpc.a with CMake", formatter_class=fmt)
    _add_problem(p)
    p.add_argument("--controller", default=DEFAULT, choices=OPTIMISING,
                   help="controller variant (nh-soft: the tail bounds as a penalty, robust from any start; nh: the paper's hard bounds)")
    p.add_argument("--horizon", type=int, default=None, help="horizon with the real model (default: the problem's M; N for baseline)")
    p.add_argument("--tail", type=int, default=None, help="network tail length (default: N - M for network controllers, 0 otherwise)")
    p.add_argument("--model", default=None, help="network file (default: the shipped network for the pendulum (8, 22))")
    p.add_argument("-o", "--output", default="build/nhmpc", help="output directory")
    p.add_argument("--name", default="nhmpc", help="the controller's name, a lowercase C identifier: prefix of its functions "
                   "(NAME_solve), macros (NAME_NX), files (NAME.h, libNAME.a, NAME.pc) and CMake target")
    p.add_argument("--solver", default="ipopt", choices=("ipopt", "rti", "sqp"),
                   help="ipopt (the reference); rti: pure C99, one Gauss-Newton step per solve after a converged first one "
                   "(a further one, at most rti_max_iter, where the step's model error is large); "
                   "sqp: pure C99, SQP to convergence (QP: the runtime's Riccati interior point)")
    from .targets import TARGETS

    p.add_argument("--target", default="native", choices=tuple(TARGETS),
                   help="machine to compile for; aarch64-linux-gnu cross-compiles for 64-bit ARM Linux (scripts/setup-aarch64.sh installs its tools), "
                   "cortex-m7 makes a bare-metal firmware image of a pure-C controller (--solver rti|sqp; scripts/setup-cortex-m7.sh)")
    p.add_argument("--force", action="store_true", help="rebuild even if the input hash is unchanged")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")

    p = sub.add_parser("verify", help="check the compiled C controller against the pure-Python one", formatter_class=fmt)
    p.add_argument("build", help="directory made by nhcodegen build")
    _add_problem(p, made_for="the build")
    p.add_argument("--steps", type=int, default=None, help="closed-loop steps (default: the problem's)")
    _add_param(p, "the compared runs (default for a problem with parameters: a step of each at half the run)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")

    p = sub.add_parser("report", help="timing, size and memory report of a built controller (Markdown, JSON, PNG)", formatter_class=fmt)
    p.add_argument("build", help="directory made by nhcodegen build")
    p.add_argument("-o", "--output", default=None, help="report directory (default: BUILD/report)")
    p.add_argument("--cross", default=None, metavar="DIR", help="a cross build (--target aarch64-linux-gnu or cortex-m7) of the same controller to run under qemu")
    _add_problem(p, made_for="the build")
    p.add_argument("--steps", type=int, default=None, help="closed-loop steps (default: the problem's)")
    _add_param(p, "the timed closed loops")
    p.add_argument("--json", action="store_true", help="print the result as JSON")

    p = sub.add_parser("bench", help="performance figures: interleaved closed loops, datagen, training, build", formatter_class=fmt)
    p.add_argument("--steps", type=int, default=250, help="closed-loop steps")
    p.add_argument("--full", action="store_true", help="run datagen and training at the paper's sizes instead of projecting")
    p.add_argument("--datagen-samples", type=int, default=1000, help="samples of the datagen measurement (without --full)")
    p.add_argument("--train-epochs", type=int, default=50, help="epochs of the training measurement (without --full)")
    p.add_argument("-o", "--output", default="build/bench", help="directory for the bench builds")
    p.add_argument("--problem", default="pendulum", help="built-in name or model file: nh (M, N - M) against baseline N, the problem's horizons")
    p.add_argument("--model", default=None, help="state network of the nh controller (default: the shipped one)")
    p.add_argument("--scaling", default=None, metavar="N=MODEL,...",
                   help="also a horizon-scaling table: C baseline N against C nh (M, N - M), each N with its own state "
                   "network (M and N - M are the network's)")
    p.add_argument("--scaling-only", action="store_true", help="only the --scaling table, none of the other figures")
    p.add_argument("--instructions", action="store_true",
                   help="also the instructions per warm solve of the C builds and their baseline / nh ratios (valgrind's "
                   "callgrind of each build's own closed loop: the same on any load)")
    p.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                   help="instead of the figures above: how late max_wall_time SECONDS acts, over --starts random states of the box")
    p.add_argument("--starts", type=int, default=10000, help="random states of --time-limit")
    p.add_argument("--seed", type=int, default=0, help="seed of --time-limit's states")
    p.add_argument("--controller", default="nh", choices=("nh", "baseline"), help="the controller of --time-limit")
    p.add_argument("--clock", default="wall", choices=("wall", "cpu"),
                   help="--time-limit as max_wall_time or max_cpu_time (CPU time: what a quiet machine would show)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")

    p = sub.add_parser("robustness", help="closed loops from random initial states: feasibility, stabilisation, failure causes", formatter_class=fmt)
    _add_problem(p)
    p.add_argument("--controllers", default=f"{DEFAULT},baseline",
                   help="comma-separated controllers, each with the problem's horizons (baseline: N; short: M; network controllers: M and tail N - M)")
    p.add_argument("--model", default=None, help="state network of nh, nh-nobounds and nh-soft (default: the shipped one for the problem and horizons)")
    p.add_argument("--backend", default="c", choices=("python", "c", "both"), help="controller backend (both: each controller on both, and whether they agree)")
    p.add_argument("--starts", type=int, default=100, help="random initial states")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial states")
    p.add_argument("--steps", type=int, default=None, help="steps per closed loop (default: the problem's)")
    p.add_argument("--workers", type=int, default=None, help="parallel processes (default: all cores)")
    p.add_argument("-o", "--output", default="build/robustness", help="directory for the C builds and the per-start records")
    p.add_argument("--records", default=None, help="per-start records, one JSON line per start and controller (default: OUTPUT/records.jsonl)")
    p.add_argument("--max-wall-time", type=float, default=None, help="per-solve wall-clock limit [s] (as firmware would set it)")
    p.add_argument("--timing-runs", type=int, default=1,
                   help="run each closed loop this many times (checked to make the same solves) and time each solve "
                        "as its fastest run: what the solve costs, without the times the machine held the process")
    p.add_argument("--cold-starts", type=int, default=None,
                   help="starting points of each loop's first solve, the best kept (the runtime option cold_starts; default: its default, 1)")
    p.add_argument("--reseed-starts", type=int, default=None,
                   help="starting points of a re-seeded warm solve, for every controller of the run (the runtime option "
                        "reseed_starts, 0: no re-seed; default: each controller's own, 2 with a network, 0 without)")
    p.add_argument("--solve-max-iter", type=int, default=None,
                   help="IPOPT iterations of one solve over all its runs, for every controller of the run (the runtime "
                        "option solve_max_iter; default: its default, 200)")
    _add_param(p, "every run (default for a problem with parameters: constant values drawn from their box with each start)")
    p.add_argument("--json", action="store_true", help="print the result (with every run) as JSON")

    p = sub.add_parser("train", help="train tail networks (PyTorch, CPU) and keep the best seeds by closed loop", formatter_class=fmt)
    p.add_argument("--data", required=True, help="data set written by nhcodegen datagen")
    _add_problem(p, made_for="the data set")
    p.add_argument("--kind", default="state", choices=("state", "cost", "imitation"), help="which network")
    p.add_argument("--seeds", type=int, default=10, help="training runs with different seeds")
    p.add_argument("--first-seed", type=int, default=0, help="seed of the first run (seeds FIRST .. FIRST + SEEDS - 1): new seeds without repeating earlier ones")
    p.add_argument("--keep", type=int, default=5, help="seeds kept, ranked by closed loop (feasible first, then ending at the regulated point, then J)")
    p.add_argument("--epochs", type=int, default=2500, help="training epochs")
    p.add_argument("--hidden", default="32,32,32", help="hidden layer widths, comma separated (tanh)")
    p.add_argument("--batch-size", type=int, default=512, help="mini-batch size")
    p.add_argument("--lr", type=float, default=3e-3, help="initial Adam learning rate (cosine decay to 1e-5)")
    p.add_argument("--anchor", action="store_true", help="state networks: shift the output so that x_ref maps exactly "
                   "onto the tail x_ref, ..., x_ref (the closed loop's rest then needs no extra IPOPT iteration)")
    p.add_argument("--optimism-weight", type=float, default=0.0,
                   help="state networks: weight of a penalty on a predicted tail cost below the label's (relative, squared); "
                        "0: the paper's MSE alone")
    p.add_argument("--init", default=None, metavar="NET",
                   help="start from this network's weights and standardisation (a fine-tune; its layer widths replace --hidden)")
    p.add_argument("--closed-loop-weight", type=float, default=1.0,
                   help="loss weight of the samples labelled on closed loops (scripts/dagger.py), against 1 for datagen's")
    p.add_argument("--hold-init", type=float, default=0.0, metavar="W",
                   help="with --init: weight of a term keeping the outputs at NET's own on every sample, beside the "
                        "labels' error (the labels move the network only where they disagree strongly)")
    p.add_argument("--heads", type=int, default=1, metavar="K",
                   help="state networks: K candidate tails, each from its own hidden layers; the controller costs their "
                        "soft minimum (a tail that jumps with x_M, such as a swing's direction, needs more than one)")
    p.add_argument("--workers", type=int, default=None, help="parallel processes (default: all cores)")
    p.add_argument("-o", "--output", default="models", help="output directory")
    p.add_argument("--json", action="store_true", help="print the report as JSON")

    for name in ("simulate", "datagen", "verify", "report", "robustness", "train"):
        sub.choices[name].add_argument("--progress", action="store_true",
                                       help="show progress bars on stderr even when it is not a terminal")
    for name, jobs in (("datagen", "data chains"), ("train", "seeds"), ("robustness", "starts")):
        sub.choices[name].add_argument("--scheduler", default=None, metavar="ADDRESS",
                                       help=f"run the {jobs} on the Dask distributed scheduler at ADDRESS (tcp://host:port) "
                                            "instead of local processes; its workers must see the files at the same paths")

    p = sub.add_parser("reproduce", help="run the paper's whole study (Tables II-III, Figs. 2-4) and write a report", formatter_class=fmt)
    p.add_argument("-o", "--output", default="report", help="report directory (report.md, report.json, PNGs; cache/ inside)")
    from .reproduce import QUICK

    p.add_argument("--quick", action="store_true",
                   help=f"the same pipeline at small sizes (minutes): {QUICK.samples} + {QUICK.val} samples, {QUICK.seeds} seeds "
                        f"keep {QUICK.keep}, {QUICK.epochs} epochs, {QUICK.steps} steps, N in {{{', '.join(map(str, QUICK.sweep))}}}")
    p.add_argument("--workers", type=int, default=None, help="parallel local processes (default: all cores)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the tasks (training seeds, builds, closed loops, sweep points) on the Dask distributed scheduler at ADDRESS "
                        "(tcp://host:port) instead of local processes; its workers must see -o at the same path")
    p.add_argument("--reuse", action="append", default=None, metavar="DIR",
                   help="directory searched for identical prior work (data set with the same settings; networks trained on the same data "
                        "with the same settings); repeatable (default: data and models)")
    p.add_argument("--no-reuse", action="store_true", help="do not look for prior work outside the report's cache")
    p.add_argument("--phases", default="all", help="comma-separated subset of data,train,build,closed,sweep (what they need is added)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the program is, so that every ``finally`` cleans up."""


def _terminated(signum, frame):
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second SIGTERM must not interrupt the cleanup
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    args.argv = argv
    signal.signal(signal.SIGTERM, _terminated)  # SIGTERM unwinds like Ctrl-C: cleanup handlers run
    try:
        check_sizes(args)
        return COMMANDS[args.command](args)
    except NhError as exc:
        print(f"nhcodegen {args.command}: error: {exc.as_flags()}", file=sys.stderr)
        return 1
    except Terminated:
        print(f"nhcodegen {args.command}: terminated", file=sys.stderr)
        return 128 + signal.SIGTERM
    except KeyboardInterrupt:
        print(f"nhcodegen {args.command}: interrupted", file=sys.stderr)
        return 130


def check_sizes(args: argparse.Namespace) -> None:
    """Every size flag within its bounds (nhcodegen/limits.py) before any work starts."""
    from . import limits

    for size in limits.LIMITS:
        value = getattr(args, size, None)
        if isinstance(value, int) and not isinstance(value, bool):
            limits.check(size, value)
    if getattr(args, "scheduler", None) is not None:  # its form, before any connection or work
        from .parallel import check_scheduler_address

        check_scheduler_address(args.scheduler)
    if isinstance(getattr(args, "seed", None), int) and args.seed < 0:  # numpy seeds are non-negative
        raise NhError(f"--seed {args.seed}: must be a non-negative integer")
    if isinstance(getattr(args, "hidden", None), str):
        try:
            hidden = [int(h) for h in args.hidden.split(",")]
        except ValueError:
            raise NhError(f"--hidden {args.hidden!r}: expected comma-separated integers such as 32,32,32") from None
        limits.check("layers", len(hidden), f"--hidden {args.hidden}: layers")
        for h in hidden:
            limits.check("hidden", h, f"--hidden {args.hidden}: width")


# ---------------------------------------------------------------------------- commands
def resolve_controller(args: argparse.Namespace, problem) -> tuple[str, int, int]:
    """Fill in the horizon and tail defaults from the problem."""
    from . import limits
    from .variants import default_horizons

    ctrl = args.controller
    horizon, tail = default_horizons(ctrl, problem, args.horizon)
    if args.tail is not None:
        tail = args.tail
    limits.check("horizon", horizon)  # also the problem's defaults: a model file can ask for any size
    limits.check("tail", tail)
    return ctrl, horizon, tail


@command("simulate")
def cmd_simulate(args: argparse.Namespace) -> int:
    from .problem import load_problem
    from .simulate import run_closed_loop

    if args.backend == "c":
        from .bind import load_controller

        if args.build is None:
            raise NhError("--backend c needs --build DIR (a directory made by nhcodegen build)")
        controller = load_controller(args.build)
        problem = _problem_of(args, controller.problem(), f"build {args.build}")
        ctrl, horizon, tail = controller.name, controller.horizon, controller.tail
    else:
        problem = load_problem(args.problem)
        if args.problem is None and args.model is not None:  # a network knows its problem
            from .network import load_network

            net = load_network(args.model)
            if "problem_description" in net.metadata:
                from .problem import Problem

                problem = Problem.from_description(net.metadata["problem_description"], source=f"--model {args.model}")
        ctrl, horizon, tail = resolve_controller(args, problem)
        from .controllers import make_python_controller

        controller, _ = make_python_controller(problem, ctrl, horizon, tail, args.model, args.warm_start)
    from . import limits

    steps = limits.check("steps", problem.steps if args.steps is None else args.steps)
    if args.plot:  # refused before the run, not after it
        from .files import check_new_file
        from .plots import FORMATS

        check_new_file(Path(args.plot), "--plot")
        if Path(args.plot).suffix.lower() not in FORMATS:
            raise NhError(f"--plot {args.plot}: choose a file name ending in {', '.join(FORMATS)}")
    from .parameters import parse_schedule

    schedule = parse_schedule(args.param, problem)
    result = run_closed_loop(problem, controller, steps=steps, progress=_progress(args), schedule=schedule)
    summary = result.summary(horizon=horizon, tail=tail, problem=problem.name)
    if problem.n_p:
        summary["parameter_schedule"] = schedule.describe()
    if summary["steps_taken"] == 0:
        summary["cost"] = None  # no step, no cost: 0.0 would read as a perfect run
    if args.plot:
        from .plots import plot_closed_loops

        plot_closed_loops([result], args.plot, title=f"{problem.name}: {ctrl} ({args.backend})")
    if args.json:
        print(json.dumps(summary))
    else:
        print(format_summary(summary))
    return 3 if args.check and not summary["feasible"] else 0


def format_summary(s: dict[str, Any]) -> str:
    status = "feasible" if s["feasible"] else f"INFEASIBLE at step {s['first_failure_step']} (t = {s['first_failure_time']:.2f} s)"
    ms = s["solve_ms"]
    lines = [
        f"{s['problem']}: controller {s['controller']} (horizon {s['horizon']}, tail {s['tail']}), backend {s['backend']}",
        f"  steps          {s['steps_taken']} / {s['steps']}  {status}",
        f"  cost J         {s['cost']:.4f}" if s["cost"] is not None else "  cost J         none (no step taken)",
        f"  solve time ms  median {ms['median']:.3f}  p95 {ms['p95']:.3f}  max {ms['max']:.3f}  mean {ms['mean']:.3f}",
        f"  iterations     total {s['iterations']['total']}  max {s['iterations']['max']}",
        f"  bound viol.    input {s['max_input_violation']:.3g}  state {s['max_state_violation']:.3g}",
        f"  final state    [{', '.join(f'{v:.4f}' for v in s['final_state'])}]",
    ]
    if "final_parameters" in s:
        steps = ", ".join(f"{e['name']}={e['value']:g}@{e['time']:g}" for e in s.get("parameter_schedule", [])) or "nominal"
        lines.append(f"  parameters     {steps}; at the end "
                     + ", ".join(f"{k} = {v:g}" for k, v in s["final_parameters"].items()))
    return "\n".join(lines)


@command("datagen")
def cmd_datagen(args: argparse.Namespace) -> int:
    from .dataset import DataSpec, generate
    from .problem import load_problem

    from .variants import default_horizons

    problem = load_problem(args.problem)
    horizon, tail = default_horizons("phi_gamma", problem, args.horizon)
    if args.tail is not None:
        tail = args.tail
    elif tail < 1:
        raise NhError(f"--horizon {horizon}: leaves no tail of the problem's N = {problem.horizon}; pass --tail")
    from . import limits

    limits.check("horizon", horizon)  # the problem's defaults too
    limits.check("tail", tail)
    try:
        spread = tuple(float(v) for v in args.offpath_spread.split(","))
    except ValueError:
        raise NhError(f"--offpath-spread {args.offpath_spread}: give comma-separated numbers, e.g. 0.05,0.15,0.3") from None
    spec = DataSpec(problem, horizon, tail, args.gamma, args.samples, args.val, args.seed, args.fresh_prob,
                    args.reference_prob, args.reference_spread, args.offpath_ratio, spread)
    if args.workers is not None and args.workers < 1:
        raise NhError(f"--workers {args.workers}: must be at least 1")
    out = Path(args.output)
    result = generate(spec, out, workers=args.workers, progress=_progress(args),
                      command=_fmt_command(args.argv), engine=args.engine, scheduler=args.scheduler)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"wrote {out}: {spec.samples} training + {spec.val} validation samples of {problem.name} (M = {horizon}, tail {tail}) "
              f"in {result['seconds']:.1f} s "
              f"({result['failures']} failed solves redrawn, {result['chains']} chains)")
        if spec.offpath_ratio:
            print(f"off-path: {result['offpath_samples']} states beside the paths labelled by the tail problem "
                  f"({result['offpath_failures']} failed solves dropped)")
        print(f"verified: every tail state lies in the box tightened by gamma = {spec.gamma} "
              f"(worst excess {result['max_tail_excess_over_tightened_box']:.2e}, tolerance 1e-6)")
        print(f"content hash {result['content_hash']}")
    return 0


@command("build")
def cmd_build(args: argparse.Namespace) -> int:
    from .build import build
    from .codegen import BuildSettings
    from .problem import load_problem

    problem = load_problem(args.problem)
    ctrl, horizon, tail = resolve_controller(args, problem)
    settings = BuildSettings(ctrl, horizon, tail, problem, args.model, target=args.target, name=args.name,
                             solver=args.solver)
    result = build(settings, args.output, force=args.force)
    if args.json:
        print(json.dumps(result))
    elif result["skipped"]:
        print(f"{args.output}: up to date (input hash {result['input_hash'][:12]}), nothing to do")
    else:
        sizes = ", ".join(f"{k} {v / 1024:.0f} KiB" for k, v in result["artifacts"].items())
        print(f"built {ctrl} controller (horizon {horizon}, tail {tail}) in {args.output} in {result['seconds']:.1f} s: {sizes}")
        if result["kkt_solver"] != "nhcodegen" and args.solver == "ipopt":
            print(f"note: KKT systems solved by MUMPS, not nhcodegen's solver: {result['kkt_solver_reason']}")
    return 0


@command("verify")
def cmd_verify(args: argparse.Namespace) -> int:
    from .problem import load_problem
    from .verify import format_table, verify

    given = None if args.problem is None else load_problem(args.problem)
    result = verify(args.build, args.steps, progress=_progress(args), problem=given, param=args.param)
    print(json.dumps(result) if args.json else format_table(result))
    return 0 if result["passed"] else 3


@command("report")
def cmd_report(args: argparse.Namespace) -> int:
    from .problem import load_problem
    from .report import report

    given = None if args.problem is None else load_problem(args.problem)
    r = report(args.build, args.output, args.steps, progress=_progress(args), cross=args.cross,
               problem=given, param=args.param)
    if args.json:
        print(json.dumps(r))
    else:
        c, p = r["c_solve_ms"], r["python_solve_ms"]
        out = Path(args.output) if args.output else Path(args.build) / "report"
        print(f"report written to {out}: {', '.join(r['files'])}")
        print(f"C median {c['median']:.3f} ms (p99 {c['p99']:.3f}, max {c['max']:.3f}); Python median {p['median']:.3f} ms; "
              f"Python/C {r['speedup_python_over_c']['median_of_pairwise_ratios']:.1f}x; worst-step margin to Ts "
              f"{r['deadline']['margin_at_max_ms']:.2f} ms")
    return 0


@command("bench")
def cmd_bench(args: argparse.Namespace) -> int:
    from .bench import bench, format_table, format_time_limit, time_limit_study

    if args.time_limit is not None:
        r = time_limit_study(args.output, args.time_limit, args.starts, args.seed, problem_ref=args.problem,
                             model=args.model, controller=args.controller, clock=args.clock, progress=not args.json)
        print(json.dumps(r) if args.json else format_time_limit(r))
        return 0
    for name in ("steps", "datagen_samples", "train_epochs"):
        if getattr(args, name) < 1 or (name == "datagen_samples" and args.datagen_samples < 6):
            raise NhError(f"--{name.replace('_', '-')} {getattr(args, name)}: too small")
    scaling = {}
    for item in (args.scaling or "").split(","):
        if not item.strip():
            continue
        n, sep, path = item.partition("=")
        if not sep or not n.strip().isdigit() or not path.strip():
            raise NhError(f"--scaling {item!r}: expected N=MODEL (a full horizon and its state network), comma separated")
        scaling[int(n)] = path.strip()
    if args.scaling_only:
        if not scaling:
            raise NhError("--scaling-only: needs --scaling N=MODEL,...")
        from .bench import format_scaling, horizon_scaling
        from .build import check_output_path

        out = Path(args.output).absolute()
        check_output_path(out)
        rows = horizon_scaling(args.problem, scaling, out, args.steps)
        print(json.dumps({"steps": args.steps, "horizon_scaling": rows}) if args.json else "\n".join(format_scaling(rows, args.steps)))
        return 0
    r = bench(args.output, args.steps, args.full, progress=not args.json, datagen_samples=args.datagen_samples,
              train_epochs=args.train_epochs, problem_ref=args.problem, model=args.model, scaling=scaling or None,
              instructions=args.instructions)
    print(json.dumps(r) if args.json else format_table(r))
    return 0


@command("robustness")
def cmd_robustness(args: argparse.Namespace) -> int:
    from .problem import load_problem
    from .robustness import build_specs, check_timing_runs, format_table, run

    names = [n.strip() for n in args.controllers.split(",") if n.strip()]
    from .variants import OPTIMISING as allowed

    bad = [n for n in names if n not in allowed]
    if bad or not names:
        raise NhError(f"--controllers {args.controllers!r}: choose from {', '.join(allowed)}")
    if args.starts < 1:
        raise NhError(f"--starts {args.starts}: must be a positive integer")
    if args.workers is not None and args.workers < 1:
        raise NhError(f"--workers {args.workers}: must be a positive integer")
    if args.max_wall_time is not None and not args.max_wall_time > 0:
        raise NhError(f"--max-wall-time {args.max_wall_time}: must be a positive number of seconds")
    check_timing_runs(args.timing_runs)
    if args.timing_runs > 1 and args.max_wall_time is not None:
        raise NhError(f"--timing-runs {args.timing_runs}: drop --max-wall-time (under a time limit each run's solves "
                      "depend on the machine, so the runs differ)")
    from .options import BY_NAME as OPTIONS

    for flag, name in (("--cold-starts", "cold_starts"), ("--reseed-starts", "reseed_starts"), ("--solve-max-iter", "solve_max_iter")):
        value = getattr(args, name)
        if value is not None and not OPTIONS[name].accepts(value):
            raise NhError(f"{flag} {value}: must be an {OPTIONS[name].range_text()}")
    problem = load_problem(args.problem)
    from .parameters import parse_schedule

    schedule = parse_schedule(args.param, problem)  # refused before anything is built
    backends = ["c", "python"] if args.backend == "both" else [args.backend]
    out = Path(args.output)
    specs = build_specs(problem, args.problem, names, backends, out, args.model, args.max_wall_time,
                        cold_starts=args.cold_starts, reseed_starts=args.reseed_starts, solve_max_iter=args.solve_max_iter)
    records = Path(args.records) if args.records else out / "records.jsonl"
    r = run(problem, specs, problem_spec=args.problem, starts=args.starts, seed=args.seed, steps=args.steps,
            workers=args.workers, progress=_progress(args), records=records, scheduler=args.scheduler,
            schedule=schedule, timing_runs=args.timing_runs)
    print(json.dumps(r) if args.json else format_table(r))
    return 0


@command("train")
def cmd_train(args: argparse.Namespace) -> int:
    from .train import TrainSpec, train

    try:
        hidden = tuple(int(h) for h in args.hidden.split(","))
    except ValueError:
        raise NhError(f"--hidden {args.hidden!r}: expected comma-separated integers such as 32,32,32") from None
    spec = TrainSpec(args.kind, args.epochs, hidden, args.batch_size, args.lr, anchor=args.anchor,
                     optimism_weight=args.optimism_weight, init=args.init, closed_loop_weight=args.closed_loop_weight,
                     hold_init=args.hold_init, heads=args.heads)
    report = train(args.data, spec, seeds=args.seeds, keep=args.keep, out_dir=args.output, workers=args.workers,
                   progress=_progress(args), command=_fmt_command(args.argv), problem=args.problem, scheduler=args.scheduler, first_seed=args.first_seed)
    if args.json:
        print(json.dumps(report))
        return 0
    a1 = args.kind == "state"
    print(f"trained {args.seeds} {args.kind} networks in {report['seconds']:.1f} s ({report['workers']} workers)")
    head = f"{'seed':>4} {'kept':>4} {'R2 val':>8} {'R2 train':>8}" + (f" {'max|e|inf':>9}" if a1 else "") + f" {'closed loop':>24}"
    print(head)
    for r in report["seeds"]:
        cl = r["closed_loop"]
        loop = f"J={cl['cost']:.2f}" + ("" if cl["feasible"] else f" fails@{cl['first_failure_step']}")
        line = f"{r['seed']:>4} {'yes' if r['kept'] else '':>4} {r['r2_val']:>8.4f} {r['r2_train']:>8.4f}"
        if a1:
            line += f" {r['assumption1_max_inf_error']:>9.3f}"
        print(line + f" {loop:>24}")
    if a1:
        g = report["seeds"][0]["assumption1_gamma"]
        print(f"Assumption 1 (max infinity-norm error < gamma = {g}) on the validation split: "
              + ", ".join(f"seed {r['seed']}: {'holds' if r['assumption1_holds_on_val'] else 'violated'}" for r in report["seeds"] if r["kept"]))
    print(f"best: {report['best']}")
    return 0


@command("reproduce")
def cmd_reproduce(args: argparse.Namespace) -> int:
    from .reproduce import reproduce

    reuse = [] if args.no_reuse else args.reuse
    rep = reproduce(args.output, quick=args.quick, workers=args.workers, scheduler=args.scheduler, reuse=reuse,
                    phases=args.phases, progress=not args.json, command=_fmt_command(args.argv))
    if args.json:
        print(json.dumps(rep))
        return 0
    out = Path(args.output)
    print(f"report written to {out / 'report.md'} ({rep['mode']} run, {rep['seconds']:.0f} s): report.json, {', '.join(rep['figures'])}")
    for line in rep["discussion"]:
        print(f"- {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
