"""Training data: open-loop optima of the constraint-tightened OCP Phi_gamma.

Sampling: with probability ``fresh_prob`` a state is drawn
uniformly from the problem's sampling box; otherwise the chain continues from the
previous solution's x_1, warm-started by shifting it. A failed solve is not stored and
is followed by a fresh draw. A problem with run-time parameters draws them uniformly from
their box with every fresh state and keeps them along the chain (stored as ``P``).
With ``reference_prob`` > 0 a fresh state is, with that probability, drawn near a regulated
point instead: x_ref(p') for another p' uniform in the parameter box (the constant x_ref
without parameters), plus a uniform perturbation of ``reference_spread`` (default
``REFERENCE_SPREAD``) times the sampling half-width, clipped to the state box. The chains from
such starts are the moves between two equilibria (a setpoint step with the pole already
upright), which uniform draws in the sampling box rarely reach.

Off-path samples (``offpath_ratio`` > 0): the controller's optimiser moves x_M to wherever
the network promises a cheap tail, not only along the optimal paths the chains follow, so a
network fitted on those paths alone is wrong, with wrong gradients, just beside them. By the
principle of optimality the tail of the optimum from x_0 is the optimum of the tail problem
(N - M stages, all tightened) from its x_M, so any state can be labelled: each split gains
``offpath_ratio`` times its size of states x_M of its own samples moved by a uniform
perturbation (its half-width, drawn per state from ``offpath_spread``, a fraction of the
sampling half-width), each labelled by the tail problem solved from it (failed solves are
dropped, not redrawn). They are stored apart (``{split}_offpath_*``) with the sample each
came from.

The work is split into independent chains, each with its
own child of one ``numpy.random.SeedSequence``: the chain count is fixed by the data
size, not by the number of workers, so the same seed gives the same file on any machine
with any ``--workers``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from .errors import NhError
from .files import arrays_digest, ensure_writable_dir, savez_deterministic, user_cache
from .parallel import map_with_progress, progress_bar
from .problem import Problem, as_problem, load_problem, problem_label

FORMAT = "nhcodegen-dataset"
FORMAT_VERSION = 2  # 2: the problem description travels in the metadata
SAMPLES_PER_CHAIN = 500
TIGHTENING_TOLERANCE = 1e-6  # IPOPT relaxes bounds by bound_relax_factor (1e-8, relative)
REFERENCE_SPREAD = 0.1  # of the sampling half-width: the perturbation of a start near a regulated point
OFFPATH_SPREAD = (0.05, 0.15, 0.3, 0.6)  # of the sampling half-width: perturbations of x_M for off-path samples


@dataclasses.dataclass(frozen=True)
class DataSpec:
    problem: Any  # a Problem, or a built-in name / model file path (the CLI's spelling)
    horizon: int
    tail: int
    gamma: float
    samples: int
    val: int
    seed: int
    fresh_prob: float = 0.1
    reference_prob: float = 0.0
    reference_spread: float = REFERENCE_SPREAD
    offpath_ratio: float = 0.0
    offpath_spread: tuple[float, ...] = OFFPATH_SPREAD

    def recorded(self) -> dict[str, Any]:
        """The fields a data set's metadata records (the reference and off-path fields only when
        used: a data set made without them keeps the metadata of before); a prior data set matches
        a spec when its metadata has these values."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        if not self.reference_prob:
            del fields["reference_prob"], fields["reference_spread"]
        if not self.offpath_ratio:
            del fields["offpath_ratio"], fields["offpath_spread"]
        else:
            fields["offpath_spread"] = list(self.offpath_spread)  # as JSON gives it back
        return fields

    def settings(self) -> dict[str, Any]:
        """JSON-ready fields; the problem recorded by name or absolute model path."""
        return {**self.recorded(), "problem": problem_label(self.problem)}

    def check(self, problem: Problem) -> None:
        if self.horizon < 1 or self.tail < 1:
            raise NhError(f"horizon {self.horizon} tail {self.tail}: both must be at least 1", args_named=("horizon", "tail"))
        if self.samples < 1 or self.val < 0:
            raise NhError(f"samples {self.samples} val {self.val}: need at least one training sample and val >= 0",
                          args_named=("samples", "val"))
        if not 0.0 <= self.fresh_prob <= 1.0:
            raise NhError(f"fresh_prob {self.fresh_prob}: must be in [0, 1]", args_named=("fresh_prob",))
        if not 0.0 <= self.reference_prob <= 1.0:
            raise NhError(f"reference_prob {self.reference_prob}: must be in [0, 1]", args_named=("reference_prob",))
        if not 0.0 <= self.reference_spread <= 1.0:
            raise NhError(f"reference_spread {self.reference_spread}: must be in [0, 1] (a fraction of the sampling half-width)",
                          args_named=("reference_spread",))
        if not (np.isfinite(self.offpath_ratio) and 0.0 <= self.offpath_ratio <= 10.0):
            raise NhError(f"offpath_ratio {self.offpath_ratio}: must be in [0, 10] (off-path samples per sample of each split)",
                          args_named=("offpath_ratio",))
        if not self.offpath_spread or not all(np.isfinite(s) and 0.0 < s <= 1.0 for s in self.offpath_spread):
            raise NhError(f"offpath_spread {list(self.offpath_spread)}: give one or more fractions of the sampling half-width "
                          "in (0, 1]", args_named=("offpath_spread",))
        half_width = (problem.x_ub - problem.x_lb) / 2
        if not np.isfinite(self.gamma) or self.gamma < 0 or (self.gamma >= half_width).any():
            i = int(np.argmin(half_width))
            raise NhError(f"gamma {self.gamma}: must be >= 0 and smaller than every half-width of the state box "
                          f"(the smallest is {half_width[i]:g} for {problem.state_names[i]})", args_named=("gamma",))


def _chain_sizes(n: int) -> list[int]:
    chains = max(1, -(-n // SAMPLES_PER_CHAIN))
    base, extra = divmod(n, chains)
    return [base + (1 if i < extra else 0) for i in range(chains)]


ENGINES = ("python", "c")


class PythonEngine:
    """Phi_gamma solved by CasADi + IPOPT; a continuation starts from the shifted last optimum."""

    def __init__(self, spec: DataSpec, problem: Problem):
        from .controllers import PythonMPC
        from .ocp import OCP, OCPSpec

        self.ocp = OCP(problem, OCPSpec("phi_gamma", spec.horizon, spec.tail, spec.gamma))
        self.mpc, self.w = PythonMPC(self.ocp), None

    def solve(self, x: np.ndarray, fresh: bool, params: np.ndarray | None = None):
        guess = None if fresh or self.w is None else self.ocp.shift(self.w)
        sol, info = self.mpc.solve(x, guess, params)
        if not info.success:
            self.w = None
            return None, None, info
        self.w = np.asarray(sol["x"]).reshape(-1)
        return self.ocp.states(self.w), self.ocp.inputs(self.w), info


class CEngine:
    """Phi_gamma solved by its generated C controller, with the controller's own warm start
    (the shifted primal-dual solution; the Python engine shifts the primal only)."""

    def __init__(self, build_dir: str | Path):
        from .bind import CController

        self.controller = CController(build_dir)

    def solve(self, x: np.ndarray, fresh: bool, params: np.ndarray | None = None):
        if fresh:
            self.controller.reset()
        if params is not None:
            self.controller.set_parameters(params)
        _, info = self.controller(x)
        if not info.success:
            self.controller.reset()
            return None, None, info
        states, inputs = self.controller.predicted()
        return states, inputs, info


def build_c_engine(spec: DataSpec, problem: Problem) -> Path:
    """The generated C controller of Phi_gamma, built once per settings in the user cache."""
    from .bind import compile_module
    from .build import build
    from .codegen import BuildSettings

    settings = BuildSettings("phi_gamma", spec.horizon, spec.tail, problem, None, gamma=spec.gamma)
    tag = hashlib.sha256(json.dumps([problem.digest(), spec.horizon, spec.tail, spec.gamma]).encode()).hexdigest()[:16]
    out = user_cache("datagen", f"{problem.name}-{tag}")
    build(settings, out)
    compile_module(out)  # once here, not in every worker
    return out


_WORKER: dict[str, Any] = {}


def _worker_init(spec: DataSpec, problem: Problem, engine_build: str | None, queue) -> None:
    engine = CEngine(engine_build) if engine_build else PythonEngine(spec, problem)
    _WORKER.update(problem=problem, engine=engine, queue=queue, fresh_prob=spec.fresh_prob,
                   reference_prob=spec.reference_prob, reference_spread=spec.reference_spread)


def _run_chain(args: tuple[int, np.random.SeedSequence, int]) -> dict[str, np.ndarray]:
    n, seed_seq, chain_id = args
    problem, engine, queue, fresh_prob, reference_prob, reference_spread = (
        _WORKER[k] for k in ("problem", "engine", "queue", "fresh_prob", "reference_prob", "reference_spread"))
    rng = np.random.default_rng(seed_seq)
    lo = problem.sample_center - problem.sample_halfwidth
    hi = problem.sample_center + problem.sample_halfwidth
    X, U, P, iters, fresh_flags = [], [], [], [], []
    failures = 0

    def draw():  # a fresh state, and fresh parameters with it (drawn after the state: without
        # parameters, or with reference_prob 0, the random stream is the one of before)
        if reference_prob and rng.uniform() < reference_prob:
            x_ref = problem.reference_at(rng.uniform(problem.p_lb, problem.p_ub) if problem.n_p else None)[0]
            spread = reference_spread * problem.sample_halfwidth
            x = np.clip(x_ref + rng.uniform(-spread, spread), problem.x_lb, problem.x_ub)
        else:
            x = rng.uniform(lo, hi)
        return x, (rng.uniform(problem.p_lb, problem.p_ub) if problem.n_p else None)

    (x, params), fresh = draw(), True
    reported = 0
    while len(X) < n:
        states, inputs, info = engine.solve(x, fresh, params)
        if info.success:
            X.append(states)
            U.append(inputs)
            P.append(params)
            iters.append(info.iterations)
            fresh_flags.append(fresh)
            if rng.uniform() < fresh_prob:
                (x, params), fresh = draw(), True
            else:
                x, fresh = X[-1][1].copy(), False
        else:
            failures += 1
            (x, params), fresh = draw(), True
        if queue is not None and len(X) - reported >= 20:
            queue.put(len(X) - reported)
            reported = len(X)
    if queue is not None and len(X) > reported:
        queue.put(len(X) - reported)
    out = {"X": np.array(X), "U": np.array(U), "iterations": np.array(iters, dtype=np.int64),
           "fresh": np.array(fresh_flags), "failures": np.int64(failures), "chain": np.int64(chain_id)}
    if problem.n_p:
        out["P"] = np.array(P)
    return out


def _run_offpath(args: tuple[np.ndarray, np.ndarray | None]) -> dict[str, np.ndarray]:
    """Label each state with the tail problem solved from it (a cold start: no chain)."""
    states, params = args
    engine, queue = _WORKER["engine"], _WORKER["queue"]
    X, U, keep, iters = [], [], [], []
    for i, x in enumerate(states):
        tail, inputs, info = engine.solve(x, True, None if params is None else params[i])
        if info.success:
            X.append(tail)
            U.append(inputs)
            keep.append(i)
            iters.append(info.iterations)
        if queue is not None and (i % 20 == 19 or i == len(states) - 1):  # batched, as the chains' messages
            queue.put(i % 20 + 1)
    return {"X": X, "U": U, "kept": np.array(keep, dtype=np.int64), "iterations": np.array(iters, dtype=np.int64)}


def _offpath_draws(spec: DataSpec, problem: Problem, data: dict[str, np.ndarray], seq: np.random.SeedSequence):
    """The off-path states of one split: sources, perturbation half-widths, perturbed states.
    A state pushed past the box is clipped onto its face; from there the tightened tail is
    often infeasible, and such draws end among the dropped failures."""
    rng = np.random.default_rng(seq)
    n = len(data["X"])
    k = int(round(spec.offpath_ratio * n))
    source = rng.integers(0, n, size=k)
    spread = np.asarray(spec.offpath_spread, dtype=float)[rng.integers(0, len(spec.offpath_spread), size=k)]
    delta = rng.uniform(-1.0, 1.0, size=(k, problem.nx)) * spread[:, None] * problem.sample_halfwidth
    states = np.clip(data["X"][source, spec.horizon] + delta, problem.x_lb, problem.x_ub)
    return source, spread, states


def _offpath(spec: DataSpec, problem: Problem, splits: dict[str, dict[str, np.ndarray]], root: np.random.SeedSequence,
             engine: str, workers: int, scheduler: str | None, progress: bool) -> dict[str, dict[str, np.ndarray]]:
    """Each split's off-path samples, labelled by the tail problem (Phi_gamma with M = 0: every stage tightened)."""
    tail_spec = dataclasses.replace(spec, horizon=0)
    tail_build = str(build_c_engine(tail_spec, problem)) if engine == "c" else None
    seqs = dict(zip(("train", "val"), root.spawn(2)))  # after the chains' two: their streams are unchanged
    draws = {split: _offpath_draws(spec, problem, data, seqs[split]) for split, data in splits.items()}
    jobs = []
    for split, (source, _, states) in draws.items():
        for start in range(0, len(states), SAMPLES_PER_CHAIN):
            sel = slice(start, start + SAMPLES_PER_CHAIN)
            params = splits[split]["P"][source[sel]] if problem.n_p else None
            jobs.append((split, start, (states[sel], params)))
    with progress_bar(progress, sum(len(d[2]) for d in draws.values()), "off-path", "sample", smoothing=0.05) as bar:
        results = map_with_progress(_run_offpath, [job for _, _, job in jobs], workers=workers, scheduler=scheduler,
                                    initializer=_worker_init, initargs=(tail_spec, problem, tail_build),
                                    on_message=bar.update if bar else None)
    out: dict[str, dict[str, np.ndarray]] = {}
    for split, (source, spread, _) in draws.items():
        rows = [(start, r) for (s, start, _), r in zip(jobs, results) if s == split]
        kept = np.concatenate([start + r["kept"] for start, r in rows]) if rows else np.zeros(0, dtype=np.int64)
        X = [x for _, r in rows for x in r["X"]]
        U = [u for _, r in rows for u in r["U"]]
        data = {"X": np.array(X).reshape(len(X), spec.tail + 1, problem.nx),
                "U": np.array(U).reshape(len(U), spec.tail, problem.nu),
                "iterations": np.concatenate([r["iterations"] for _, r in rows]) if rows else np.zeros(0, dtype=np.int64),
                "source": source[kept], "spread": spread[kept], "drawn": np.int64(len(source))}
        if problem.n_p:
            data["P"] = splits[split]["P"][source[kept]]
        out[split] = data
    return out


def generate(spec: DataSpec, out: Path, *, workers: int | None = None, progress: bool = True,
             command: str | None = None, engine: str = "python", scheduler: str | None = None) -> dict[str, Any]:
    """Run all chains, verify the tightening, and write the data set atomically.

    The chains run on ``workers`` local processes, or on the Dask cluster at ``scheduler``
    (:mod:`nhcodegen.parallel`); the file is the same either way. ``engine``: "python" (CasADi + IPOPT) or "c" (the generated C controller of Phi_gamma,
    built first: several times faster; same OCP, optima equal to solver tolerance)."""
    problem = as_problem(spec.problem)
    spec.check(problem)
    if engine not in ENGINES:
        raise NhError(f"--engine {engine}: choose one of {', '.join(ENGINES)}")
    if Path(out).is_dir():  # found now, not after every sample is generated
        raise NhError(f"-o {out}: is a directory; give the name of the .npz file to write")
    ensure_writable_dir(Path(out).parent, "-o")
    engine_build = str(build_c_engine(spec, problem)) if engine == "c" else None
    workers = workers or os.cpu_count() or 1
    root = np.random.SeedSequence(spec.seed)
    train_seq, val_seq = root.spawn(2)
    jobs = []
    for split, seq, n in (("train", train_seq, spec.samples), ("val", val_seq, spec.val)):
        if n == 0:
            continue
        sizes = _chain_sizes(n)
        for i, (size, child) in enumerate(zip(sizes, seq.spawn(len(sizes)))):
            jobs.append((split, (size, child, len(jobs))))
    t0 = time.perf_counter()
    total = spec.samples + spec.val
    with progress_bar(progress, total, "datagen", "sample", smoothing=0.05) as bar:
        results = map_with_progress(_run_chain, [job for _, job in jobs], workers=workers, scheduler=scheduler,
                                    initializer=_worker_init,
                                    initargs=(spec, problem, engine_build), on_message=bar.update if bar else None)

    splits: dict[str, dict[str, np.ndarray]] = {}
    for split in ("train", "val"):
        chunk = [r for (s, _), r in zip(jobs, results) if s == split]
        if not chunk:
            continue
        keys = ("X", "U", "iterations", "fresh") + (("P",) if problem.n_p else ())
        splits[split] = {k: np.concatenate([r[k] for r in chunk]) for k in keys}
        splits[split]["chain"] = np.concatenate([np.full(len(r["X"]), r["chain"]) for r in chunk])
    offpath = _offpath(spec, problem, splits, root, engine, workers, scheduler, progress) if spec.offpath_ratio else {}
    for split, data in offpath.items():
        splits[split].update({f"offpath_{k}": v for k, v in data.items()})
    elapsed = time.perf_counter() - t0

    # the point of Phi_gamma: every stored tail state lies in the tightened box
    worst = 0.0
    for data in splits.values():
        for tail in (data["X"][:, spec.horizon + 1:, :], data.get("offpath_X", data["X"][:0])[:, 1:, :]):
            if tail.size:
                excess = np.maximum(tail - (problem.x_ub - spec.gamma), (problem.x_lb + spec.gamma) - tail)
                worst = max(worst, float(excess.max()))
    if worst > TIGHTENING_TOLERANCE:
        raise NhError(f"datagen: a stored tail state leaves the tightened box by {worst:.3g} (> {TIGHTENING_TOLERANCE}); "
                      "the solver returned an inaccurate optimum, lower the IPOPT tolerance")

    arrays: dict[str, np.ndarray] = {}
    for split, data in splits.items():
        for k, v in data.items():
            arrays[f"{split}_{k}"] = v
    failures = int(sum(int(r["failures"]) for r in results))
    stats = {  # failures, solves, iterations and fresh starts of the chains; the off-path solves apart
        "failures": failures,
        "solves": int(total + failures),
        "iterations_mean": float(np.mean(np.concatenate([d["iterations"] for d in splits.values()]))),
        "fresh_fraction": float(np.mean(np.concatenate([d["fresh"] for d in splits.values()]))),
        "chains": len(jobs),
        **({"offpath_samples": int(sum(len(d["source"]) for d in offpath.values())),
            "offpath_failures": int(sum(int(d["drawn"]) - len(d["source"]) for d in offpath.values())),
            "offpath_iterations_mean": float(np.mean(np.concatenate([d["iterations"] for d in offpath.values()])))}
           if offpath else {}),
        "max_tail_excess_over_tightened_box": worst,
        "engine": engine,
    }
    meta = {"format": FORMAT, "format_version": FORMAT_VERSION, **spec.settings(),
            "problem_description": problem.describe(), "problem_digest": problem.digest(), "solver": stats, "content_hash": arrays_digest(arrays),
            "command": command}
    arrays["metadata"] = np.array(json.dumps(meta, sort_keys=True))
    savez_deterministic(out, arrays)
    return {"path": str(out), "seconds": elapsed, "samples": spec.samples, "val": spec.val, **stats,
            "content_hash": meta["content_hash"], "tightening_verified": True}


@dataclasses.dataclass
class Dataset:
    meta: dict[str, Any]
    arrays: dict[str, np.ndarray]

    @property
    def horizon(self) -> int:
        return int(self.meta["horizon"])

    @property
    def tail(self) -> int:
        return int(self.meta["tail"])

    def problem(self, source: str = "data set") -> Problem:
        """The problem the data set was made for, rebuilt from its own description."""
        if "problem_description" in self.meta:
            problem = Problem.from_description(self.meta["problem_description"], source=source)
        else:  # format 1: only the spelling of --problem was stored
            problem = load_problem(self.meta["problem"])
        if problem.digest() != self.meta.get("problem_digest"):
            raise NhError(f"{source}: was generated for a different definition of problem {problem.name!r}; regenerate it")
        return problem

    def split(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        if f"{name}_X" not in self.arrays:
            raise NhError(f"data set has no {name!r} split; regenerate it with --val > 0")
        return self.arrays[f"{name}_X"], self.arrays[f"{name}_U"]

    def parameters(self, name: str) -> np.ndarray | None:
        """The run-time parameters of each sample of a split (None for a problem without them)."""
        return self.arrays.get(f"{name}_P")

    def tails(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """Per sample of a split, the chains' then the off-path ones: x_M, the tail states
        x_{M+1..N}, the tail's inputs u_M..u_{N-1}, and the parameters (None without them)."""
        X, U = self.split(name)
        M, P = self.horizon, self.parameters(name)
        x_M, tail, inputs = X[:, M], X[:, M + 1:], U[:, M:]
        if f"{name}_offpath_X" in self.arrays:
            OX, OU = self.arrays[f"{name}_offpath_X"], self.arrays[f"{name}_offpath_U"]
            x_M, tail, inputs = np.concatenate([x_M, OX[:, 0]]), np.concatenate([tail, OX[:, 1:]]), np.concatenate([inputs, OU])
            if P is not None:
                P = np.concatenate([P, self.arrays[f"{name}_offpath_P"]])
        return x_M, tail, inputs, P


def load_dataset(path: str | Path) -> Dataset:
    path = Path(path)
    if not path.is_file():
        raise NhError(f"data file {path}: does not exist; create it with nhcodegen datagen")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: np.asarray(data[k]) for k in data.files}
        meta = json.loads(str(arrays.pop("metadata")))
    except Exception as exc:  # zip, npy and JSON errors all mean the same thing here
        raise NhError(f"data file {path}: not a readable nhcodegen data set ({type(exc).__name__}); regenerate it") from None
    if meta.get("format") != FORMAT:
        raise NhError(f"data file {path}: format {meta.get('format')!r}, expected {FORMAT!r}")
    if meta.get("format_version", 1) > FORMAT_VERSION:
        raise NhError(f"data file {path}: format version {meta['format_version']} is newer than this nhcodegen reads ({FORMAT_VERSION}); upgrade")
    if arrays_digest(arrays) != meta.get("content_hash"):
        raise NhError(f"data file {path}: content hash mismatch (file altered or corrupt); regenerate it")
    return Dataset(meta, arrays)
