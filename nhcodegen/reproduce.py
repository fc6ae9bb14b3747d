"""``nhcodegen reproduce``: the paper's whole study in one command, as a self-contained report.

Phases (each cached by content hash under ``OUT/cache``, so an interrupted run resumes
where it stopped; a finished task is never redone unless its inputs change):

* ``data``   the Phi_gamma data set (:func:`nhcodegen.dataset.generate`, parallel chains);
* ``train``  state, cost and imitation networks, every seed a task (fit, evaluate,
             closed-loop rank of :mod:`nhcodegen.train`), the best ``keep`` by closed loop;
* ``build``  one generated C controller per optimisation-based controller and network;
* ``closed`` Table III: every controller with every kept network, each optimisation-based
             one in both backends (pure Python, and the generated C through cffi), the
             C and Python runs of one controller back to back in one task (ABBA order),
             so that a noisy machine slows both alike;
* ``sweep``  Fig. 2: the baseline's trajectory cost against its horizon N.

The report (``report.md``, ``report.json``, PNGs) is rebuilt from the cached results at the
end of every run. Every number in ``report.md`` is computed from records in
``report.json`` (every closed-loop summary and per-step solve time is there).

Tasks are top-level functions of plain data (problem spec string, paths, ints), so they
run the same on local processes (``--workers``) and on a Dask distributed cluster
(``--scheduler ADDRESS``; the workers must see the output directory at the same path).
Data generation always runs on the local machine: its chains are parallel inside
:func:`~nhcodegen.dataset.generate`.

Prior work outside the cache (``--reuse DIR``, default ``data`` and ``models``) is reused
only when it is provably the same: a data set whose stored settings and problem digest
equal the requested ones (its content hash is verified on load), and a network set
(``<problem>_<kind>_<M>_<tail>_train.json`` of ``nhcodegen train``) whose every kept
network was trained on a data set with the same content hash, for the same problem, with
the same training settings, seed count and keep count.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
import shutil
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from . import __version__, variants
from .errors import NhError
from .files import write_text_atomic
from .simulate import STABILISED_TOL, solve_time_stats

FORMAT = "nhcodegen-reproduce"
FORMAT_VERSION = 1
CACHE_VERSION = 1
PHASES = ("data", "train", "build", "closed", "sweep")
PHASE_NEEDS = {"data": (), "train": ("data",), "build": ("data", "train"), "closed": ("data", "train", "build"),
               "sweep": ()}
KINDS = ("state", "cost", "imitation")
KIND_LABEL = {"state": "State approximation f_s", "cost": "Cost approximation f_c", "imitation": "Imitation f_imit"}
# Table III rows, the paper's six controllers: (controller, network kind, label)
CONTROLLER_ROWS = tuple((v.name, v.network, v.label) for v in variants.VARIANTS if v.paper)
OPTIMISING = tuple(v.name for v in variants.VARIANTS if v.paper and v.optimising)

# A closed loop is "stabilised" when it is feasible and its final state (t = 5 s) lies within
# simulate.STABILISED_TOL of the reference in every component (the one definition of the project).
# the pole alone: |theta_T| and |omega_T| below this
UPRIGHT_TOL = 0.05

# The paper's figures (Tables II and III, Sec. IV-A), quoted, never computed.
PAPER: dict[str, Any] = {
    "r2": {"state": [0.992, 0.994], "cost": [0.988, 0.989], "imitation": [0.951, 0.960]},
    "outputs": {"state": 88, "cost": 2, "imitation": 1},
    "table3": {
        "baseline": {"ms_mean": 160.0, "ms_std": 65.0, "J": [105.23, 105.23], "feasible": "feasible"},
        "short": {"ms_mean": 63.0, "ms_std": 18.0, "J": [203.67, 203.67], "feasible": "infeasible at 1.38 s (step 69)"},
        "cost": {"ms_mean": 89.0, "ms_std": 26.0, "J": [385.11, 1801.98],
                 "feasible": "does not stabilise; infeasible for 6 of 10 trained networks"},
        "nh": {"ms_mean": 53.0, "ms_std": 17.0, "J": [103.51, 107.22], "feasible": "feasible"},
        "nh-nobounds": {"ms_mean": 49.0, "ms_std": 12.0, "J": [103.51, 107.22], "feasible": "feasible (identical trajectories to nh)"},
        "imitation": {"ms_mean": 0.09, "ms_std": 0.04, "J": [104.39, 106.08], "feasible": "stabilises; most violate the input bounds"},
    },
    "short_failure_step": 69,
    "min_stabilising_horizon": 27,
    "chosen_horizon": 30,
    "machine": "AMD Ryzen 9 5950X, 64 GB RAM, CasADi + IPOPT from Python",
}


@dataclasses.dataclass(frozen=True)
class Settings:
    """Sizes of the study. The defaults are the paper's; :data:`QUICK` is the test size."""

    problem: str = "pendulum"
    horizon: int = 8  # M
    tail: int = 22  # N - M
    gamma: float = 0.25
    samples: int = 25000
    val: int = 5000
    data_seed: int = 0
    seeds: int = 10
    keep: int = 5
    epochs: int = 2500
    hidden: tuple[int, ...] = (32, 32, 32)
    steps: int = 250
    sweep: tuple[int, ...] = tuple(range(20, 41))
    repeats: int = 2  # runs per backend of every optimisation-based controller (ABBA order)
    quick: bool = False

    @property
    def full_horizon(self) -> int:
        return self.horizon + self.tail

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden"], d["sweep"] = list(self.hidden), list(self.sweep)
        return d


FULL = Settings()
QUICK = Settings(samples=400, val=150, seeds=2, keep=1, epochs=60, sweep=(20, 27, 30), repeats=1, quick=True)


# ============================================================================ helpers
def _digest(payload: Any) -> str:
    blob = json.dumps(payload, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _write_json(path: Path, data: Any) -> None:
    write_text_atomic(path, json.dumps(_jsonable(data), indent=1, sort_keys=True) + "\n")


def _read_json(path: Path) -> Any | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


class Cache:
    """``OUT/cache/<phase>-<hash>.json`` (and ``.npz`` / directories) keyed by content."""

    def __init__(self, out_dir: Path):
        self.dir = Path(out_dir) / "cache"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.stats: dict[str, dict[str, int]] = {}

    @staticmethod
    def key(phase: str, payload: dict[str, Any]) -> str:
        return _digest({"phase": phase, "cache_version": CACHE_VERSION, "nhcodegen": __version__, **payload})

    def path(self, phase: str, key: str, suffix: str = ".json") -> Path:
        return self.dir / f"{phase}-{key}{suffix}"

    def load(self, phase: str, key: str) -> dict | None:
        rec = _read_json(self.path(phase, key))
        return rec if isinstance(rec, dict) and rec.get("key") == key else None

    def store(self, phase: str, key: str, record: dict) -> dict:
        record = {**record, "key": key, "phase": phase}
        _write_json(self.path(phase, key), record)
        return record

    def count(self, phase: str, what: str, n: int = 1) -> None:
        s = self.stats.setdefault(phase, {})
        s[what] = s.get(what, 0) + n


def _say(progress: bool, msg: str) -> None:
    if progress:
        print(f"reproduce: {msg}", file=sys.stderr, flush=True)


# ============================================================================ runners
class LocalRunner:
    """Tasks on local processes (spawned: CasADi objects never cross a fork)."""

    def __init__(self, workers: int | None = None):
        self.workers = max(1, workers or os.cpu_count() or 1)
        self.description = f"local processes ({self.workers} workers)"

    def run(self, fn: Callable, jobs: Sequence[tuple], on_done: Callable[[int, Any], None], desc: str,
            progress: bool = True) -> None:
        if not jobs:
            return
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc=desc, unit="task", disable=not progress, leave=True)
        try:
            if self.workers == 1 or len(jobs) == 1:
                for i, args in enumerate(jobs):
                    on_done(i, fn(*args))
                    bar.update()
                return
            from concurrent.futures import FIRST_COMPLETED, wait

            from .parallel import spawn_pool, terminate

            with spawn_pool(min(self.workers, len(jobs))) as pool:
                futures = {pool.submit(fn, *args): i for i, args in enumerate(jobs)}
                pending = set(futures)
                try:
                    while pending:
                        done, pending = wait(pending, return_when=FIRST_COMPLETED)
                        for fut in done:
                            on_done(futures[fut], fut.result())
                            bar.update()
                except BaseException:
                    terminate(pool)  # an interrupt waits neither for the queue nor for the running tasks
                    raise
        finally:
            bar.close()

    def close(self) -> None:
        pass


SCHEDULER_ADDRESS = re.compile(r"^((tcp|tls|ucx|ws|wss)://)?(\[[0-9a-fA-F:]+\]|[A-Za-z0-9._-]+):[0-9]{1,5}$")


def check_scheduler_address(address: str) -> None:
    """A Dask scheduler address (tcp://host:port) before any connection or output."""
    if not SCHEDULER_ADDRESS.match(address):
        raise NhError(f"--scheduler {address!r}: not a scheduler address; give tcp://HOST:PORT (dask scheduler prints it)")


class DaskRunner:
    """The same task functions on a Dask distributed cluster."""

    def __init__(self, address: str):
        try:
            from distributed import Client
        except ImportError:
            raise NhError("--scheduler needs Dask: pip install 'dask[distributed]' (pinned in requirements.lock)") from None
        try:
            self.client = Client(address, timeout=30)
        except (OSError, TimeoutError) as exc:
            raise NhError(f"--scheduler {address}: cannot connect ({exc})") from None
        info = self.client.scheduler_info()
        self.workers = len(info.get("workers", {}))
        self.description = f"Dask cluster at {address} ({self.workers} workers)"

    def run(self, fn: Callable, jobs: Sequence[tuple], on_done: Callable[[int, Any], None], desc: str,
            progress: bool = True) -> None:
        if not jobs:
            return
        from distributed import as_completed
        from tqdm import tqdm

        futures = [self.client.submit(fn, *args, pure=False) for args in jobs]
        index = {f.key: i for i, f in enumerate(futures)}
        bar = tqdm(total=len(jobs), desc=desc, unit="task", disable=not progress, leave=True)
        try:
            for fut in as_completed(futures):
                on_done(index[fut.key], fut.result())
                bar.update()
        except BaseException:
            self.client.cancel(futures)
            raise
        finally:
            bar.close()

    def close(self) -> None:
        self.client.close()


# ============================================================================ task functions
# Plain-data arguments only: they are pickled to worker processes or Dask workers.
# Debian's MUMPS is not thread-safe and a Dask worker may run tasks on several threads:
# one task at a time per process.
_TASK_LOCK = threading.Lock()
_DATA: dict[str, Any] = {}


def _dataset(path: str):
    from .dataset import load_dataset

    if path not in _DATA:  # cache files are named by content, so a path is one content
        _DATA.clear()
        _DATA[path] = load_dataset(path)
    return _DATA[path]


def task_train_seed(data_path: str, kind: str, train_spec: dict, seed: int) -> dict:
    """Train one seed: fit, R^2 / Assumption 1 on the validation split, closed-loop rank."""
    from .train import TrainSpec, train_one_seed

    with _TASK_LOCK:
        spec = TrainSpec(**{**train_spec, "hidden": tuple(train_spec["hidden"])})
        data = _dataset(data_path)
        result = train_one_seed(data, data.problem(), spec, seed)
        return {**result, "scaling": list(result["scaling"])}


def task_build(controller: str, horizon: int, tail: int, problem: str, model_path: str | None, out_dir: str) -> dict:
    """Generate and compile one C controller (skipped by ``build`` when up to date)."""
    from .build import build
    from .codegen import BuildSettings

    with _TASK_LOCK:
        result = build(BuildSettings(controller, horizon, tail, problem, model_path), out_dir)
        return {"controller": controller, "dir": out_dir, "model": model_path, **result}


def _closed_loop_record(r, backend_repeat: int, position: int, horizon: int, tail: int) -> dict:
    return {"backend": r.backend, "repeat": backend_repeat, "position": position,
            "summary": r.summary(horizon=horizon, tail=tail, problem=r.problem.name),
            "states": r.states.tolist(), "inputs": r.inputs.tolist(), "solve_time": r.solve_time.tolist(),
            "iterations": r.iterations.tolist(), "statuses": list(r.statuses), "first_failure_step": r.first_failure_step}


def task_closed_loops(problem_spec: str, controller: str, horizon: int, tail: int, model_path: str | None,
                      build_dir: str | None, order: list[str], steps: int) -> dict:
    """Closed loops of one controller (one network), the backends in the given order, back to back."""
    from .controllers import ImitationController, PythonMPC
    from .network import load_network
    from .ocp import OCP, OCPSpec
    from .variants import NETWORK_KIND
    from .problem import load_problem
    from .simulate import run_closed_loop

    with _TASK_LOCK:
        problem = load_problem(problem_spec)
        kind = NETWORK_KIND.get(controller)
        net = load_network(model_path, kind=kind) if kind is not None else None
        controllers: dict[str, Any] = {}
        if "python" in order:
            if controller == "imitation":
                controllers["python"] = ImitationController(problem, net)
            else:
                controllers["python"] = PythonMPC(OCP(problem, OCPSpec(controller, horizon, tail), net))
        if "c" in order:
            from .bind import CController

            controllers["c"] = CController(build_dir)
        try:
            runs, counts = [], {}
            for position, backend in enumerate(order):
                r = run_closed_loop(problem, controllers[backend], steps=steps)
                runs.append(_closed_loop_record(r, counts.get(backend, 0), position, horizon, tail))
                counts[backend] = counts.get(backend, 0) + 1
        finally:
            if "c" in controllers:
                controllers["c"].close()
        return {"runs": runs}


def task_sweep(problem_spec: str, horizon: int, steps: int) -> dict:
    """One baseline closed loop with horizon N (pure Python), for Fig. 2."""
    from .controllers import PythonMPC
    from .ocp import OCP, OCPSpec
    from .problem import load_problem
    from .simulate import run_closed_loop

    with _TASK_LOCK:
        problem = load_problem(problem_spec)
        r = run_closed_loop(problem, PythonMPC(OCP(problem, OCPSpec("baseline", horizon))), steps=steps)
        return _closed_loop_record(r, 0, 0, horizon, 0)


# ============================================================================ classification
def stabilised(summary: dict) -> bool:
    return bool(summary["feasible"]) and float(summary["final_state_norm"]) < STABILISED_TOL  # final_state_norm: |x_T - x_ref|


def upright(summary: dict, problem) -> bool:
    """Pole upright at the end (angle and angular velocity), whatever the cart does."""
    names = list(problem.state_names)
    if "theta" not in names or "omega" not in names:
        return stabilised(summary)
    x = summary["final_state"]
    return bool(summary["feasible"]) and abs(x[names.index("theta")]) < UPRIGHT_TOL and abs(x[names.index("omega")]) < UPRIGHT_TOL


# ============================================================================ phases
class Study:
    def __init__(self, settings: Settings, out_dir: Path, runner, *, workers: int, reuse: Sequence[Path],
                 progress: bool, command: str | None):
        from .problem import load_problem

        self.s, self.out, self.runner, self.workers = settings, Path(out_dir).absolute(), runner, workers
        self.reuse, self.progress, self.command = [Path(d) for d in reuse], progress, command
        self.cache = Cache(self.out)
        self.problem = load_problem(settings.problem)
        self.phase_info: dict[str, dict[str, Any]] = {}
        self.data: dict[str, Any] | None = None
        self.training: dict[str, dict[str, Any]] = {}
        self.builds: dict[str, dict[str, Any]] = {}
        self.closed: list[dict[str, Any]] = []
        self.sweep: list[dict[str, Any]] = []

    # ---------------------------------------------------------------- data
    def data_spec(self):
        from .dataset import DataSpec

        s = self.s
        return DataSpec(s.problem, s.horizon, s.tail, s.gamma, s.samples, s.val, s.data_seed)

    def _data_matches(self, meta: dict, spec) -> bool:
        from .dataset import FORMAT, FORMAT_VERSION

        return (meta.get("format") == FORMAT and meta.get("format_version") == FORMAT_VERSION
                and meta.get("problem_digest") == self.problem.digest()
                and all(meta.get(k) == v for k, v in dataclasses.asdict(spec).items()))

    def _find_prior_data(self, spec) -> Path | None:
        for d in self.reuse:
            if not d.is_dir():
                continue
            for path in sorted(d.glob("*.npz")):
                try:
                    with np.load(path, allow_pickle=False) as z:
                        if "metadata" not in z.files:
                            continue
                        meta = json.loads(str(z["metadata"]))
                except Exception:  # not a data set: any unreadable .npz is simply not a candidate
                    continue
                if self._data_matches(meta, spec):
                    return path
        return None

    def phase_data(self) -> None:
        from .dataset import generate, load_dataset

        t0 = time.perf_counter()
        spec = self.data_spec()
        key = self.cache.key("data", {"spec": dataclasses.asdict(spec), "problem": self.problem.digest()})
        path = self.cache.path("data", key, ".npz")
        rec = self.cache.load("data", key)
        status = "cached"
        if rec is None or not path.is_file():
            prior = self._find_prior_data(spec)
            if prior is not None:
                _say(self.progress, f"data: reusing {prior} (same settings and problem digest; verifying its content hash)")
                load_dataset(prior)  # verifies the content hash
                tmp = path.with_name(f".{path.name}.tmp")
                shutil.copyfile(prior, tmp)
                os.replace(tmp, path)
                status, source = "reused", str(prior.absolute())
            else:
                _say(self.progress, f"data: generating {spec.samples} + {spec.val} samples of Phi_gamma (gamma = {spec.gamma})")
                generate(spec, path, workers=self.workers, progress=self.progress, command=self.command)
                status, source = "computed", None
            rec = None
        data = load_dataset(path)  # content hash verified on every run
        if rec is None:
            rec = self.cache.store("data", key, {"file": path.name, "content_hash": data.meta["content_hash"],
                                                 "spec": dataclasses.asdict(spec), "reused_from": source,
                                                 "solver": data.meta.get("solver"), "command": data.meta.get("command"),
                                                 "seconds": time.perf_counter() - t0})
        elif rec["content_hash"] != data.meta["content_hash"]:
            raise NhError(f"{path}: content hash differs from its cache record; delete {self.cache.dir} and rerun")
        self.data = {**rec, "path": str(path)}
        self.cache.count("data", status)
        self.phase_info["data"] = {"status": status, "seconds": time.perf_counter() - t0, "key": key}
        _say(self.progress, f"data: {status} ({path.name}, content hash {data.meta['content_hash'][:12]})")

    # ---------------------------------------------------------------- train
    def train_spec(self, kind: str):
        from .train import TrainSpec

        return TrainSpec(kind, epochs=self.s.epochs, hidden=tuple(self.s.hidden))

    def _base(self, kind: str) -> str:
        return f"{self.problem.name}_{kind}_{self.s.horizon}_{self.s.tail}"

    def _expected_training(self, kind: str) -> dict[str, Any]:
        spec = dataclasses.asdict(self.train_spec(kind))
        spec["hidden"] = list(spec["hidden"])
        return {**spec, "seeds": self.s.seeds, "keep": self.s.keep}

    def _find_prior_training(self, kind: str) -> tuple[Path, dict, list[Path]] | None:
        """A ``nhcodegen train`` output whose kept networks provably match this study."""
        from .network import load_network

        expected = self._expected_training(kind)
        for d in self.reuse:
            report_path = d / f"{self._base(kind)}_train.json"
            report = _read_json(report_path) if report_path.is_file() else None
            if not isinstance(report, dict) or not isinstance(report.get("kept"), list):
                continue
            files = []
            for p in report["kept"]:
                cand = [d / Path(p).name, Path(p)]
                files.append(next((c for c in cand if c.is_file()), None))
            if len(files) != self.s.keep or any(f is None for f in files):
                continue
            ok = True
            for f in files:
                try:
                    net = load_network(f, kind=kind)  # verifies the weights against the stored digest
                except NhError:
                    ok = False
                    break
                m = net.metadata
                training = {k: v for k, v in (m.get("training") or {}).items() if k not in ("seed", "seconds")}
                if (m.get("data_hash") != self.data["content_hash"] or m.get("problem_digest") != self.problem.digest()
                        or m.get("horizon") != self.s.horizon or m.get("tail") != self.s.tail or training != expected):
                    ok = False
                    break
            seeds = report.get("seeds") or []
            if ok and len(seeds) == self.s.seeds and sorted(s.get("seed") for s in seeds) == list(range(self.s.seeds)):
                return report_path, report, files
        return None

    def _save_seed(self, kind: str, res: dict, path: Path, key: str) -> dict:
        from .network import MLP
        from .train import network_metadata

        meta = network_metadata(self.problem, self.train_spec(kind), res, horizon=self.s.horizon, tail=self.s.tail,
                                gamma=self.s.gamma, data_hash=self.data["content_hash"],
                                data_command=self.data.get("command"), train_command=self.command, seeds=self.s.seeds,
                                keep=self.s.keep, reproduce_key=key)
        net = MLP([np.asarray(w) for w in res["weights"]], [np.asarray(b) for b in res["biases"]],
                  *(np.asarray(a) for a in res["scaling"]), _jsonable(meta))
        net.save(path)
        return net.metadata

    def phase_train(self) -> None:
        from .network import load_network
        from .train import rank_key

        t0 = time.perf_counter()
        for kind in KINDS:
            tk = time.perf_counter()
            key = self.cache.key("train", {"kind": kind, "data": self.data["content_hash"], "problem": self.problem.digest(),
                                           "training": self._expected_training(kind), "horizon": self.s.horizon,
                                           "tail": self.s.tail})
            tdir = self.cache.dir / f"train-{kind}-{key}"
            rec = self.cache.load(f"train-{kind}", key)
            status = "cached"
            if rec is None:
                tdir.mkdir(parents=True, exist_ok=True)
                prior = self._find_prior_training(kind)
                if prior is not None:
                    report_path, report, files = prior
                    _say(self.progress, f"train {kind}: reusing {report_path} (same data hash, problem and training settings)")
                    kept = []
                    for f in files:
                        shutil.copyfile(f, tdir / f.name)
                        kept.append(f.name)
                    seeds = [{k: v for k, v in s.items()} for s in report["seeds"]]
                    status, source = "reused", str(report_path.absolute())
                else:
                    seeds_meta: dict[int, dict] = {}
                    todo = []
                    for seed in range(self.s.seeds):
                        f = tdir / f"{self._base(kind)}_seed{seed}.npz"
                        if f.is_file():
                            try:
                                net = load_network(f, kind=kind)
                                if net.metadata.get("reproduce_key") == key:
                                    seeds_meta[seed] = net.metadata
                                    continue
                            except NhError:
                                pass
                        todo.append(seed)
                    self.cache.count("train", "seed-cached", len(seeds_meta))
                    spec = dataclasses.asdict(self.train_spec(kind))
                    spec["hidden"] = list(spec["hidden"])

                    def done(i, res, kind=kind, todo=todo, tdir=tdir, key=key, seeds_meta=seeds_meta):
                        seed = todo[i]
                        seeds_meta[seed] = self._save_seed(kind, res, tdir / f"{self._base(kind)}_seed{seed}.npz", key)

                    if todo:
                        _say(self.progress, f"train {kind}: {len(todo)} of {self.s.seeds} seeds to train "
                                            f"({self.s.epochs} epochs, {self.s.samples} samples) on {self.runner.description}")
                    self.runner.run(task_train_seed, [(self.data["path"], kind, spec, seed) for seed in todo], done,
                                    f"train {kind}", self.progress)
                    self.cache.count("train", "seed-computed", len(todo))
                    order = sorted(seeds_meta, key=lambda s: (rank_key(seeds_meta[s]["closed_loop"]), s))
                    kept_seeds = order[:self.s.keep]
                    kept = [f"{self._base(kind)}_seed{s}.npz" for s in kept_seeds]
                    seeds = [{"seed": s, "kept": s in kept_seeds, **seeds_meta[s]["metrics"],
                              "closed_loop": seeds_meta[s]["closed_loop"],
                              "train_seconds": seeds_meta[s]["training"]["seconds"]} for s in sorted(seeds_meta)]
                    status, source = ("computed" if todo else "cached"), None
                    _write_json(tdir / f"{self._base(kind)}_train.json",
                                {"kind": kind, "data": self.data["path"], "seeds": seeds, "kept": [str(tdir / k) for k in kept],
                                 "best": str(tdir / kept[0])})
                rec = self.cache.store(f"train-{kind}", key, {"kind": kind, "dir": tdir.name, "kept": kept, "seeds": seeds,
                                                                "reused_from": source, "seconds": time.perf_counter() - tk})
            kept_info = []
            for rank, name in enumerate(rec["kept"]):
                net = load_network(tdir / name, kind=kind)
                kept_info.append({"rank": rank, "seed": net.metadata["training"]["seed"], "file": str(tdir / name),
                                  "digest": net.digest(), "metrics": net.metadata["metrics"],
                                  "closed_loop": net.metadata["closed_loop"]})
            self.training[kind] = {"key": key, "dir": str(tdir), "kept": kept_info, "seeds": rec["seeds"],
                                   "reused_from": rec.get("reused_from"), "status": status,
                                   "settings": self._expected_training(kind)}
            self.cache.count("train", status)
            _say(self.progress, f"train {kind}: {status}; kept seeds {[k['seed'] for k in kept_info]}")
        self.phase_info["train"] = {"status": ",".join(sorted({t['status'] for t in self.training.values()})),
                                    "seconds": time.perf_counter() - t0}

    # ---------------------------------------------------------------- build
    def _configs(self) -> list[dict[str, Any]]:
        """Every (controller, network) of Table III."""
        s, out = self.s, []
        for ctrl, kind, _ in CONTROLLER_ROWS:
            horizon = s.full_horizon if ctrl == "baseline" else s.horizon
            tail = s.tail if kind in ("state", "cost") else 0
            if kind is None:
                out.append({"controller": ctrl, "horizon": horizon, "tail": tail, "network": None})
            else:
                for k in self.training[kind]["kept"]:
                    out.append({"controller": ctrl, "horizon": horizon, "tail": tail,
                                "network": {"kind": kind, "seed": k["seed"], "digest": k["digest"], "file": k["file"]}})
        return out

    @staticmethod
    def config_id(cfg: dict[str, Any]) -> str:
        net = cfg["network"]
        return cfg["controller"] + ("" if net is None else f"/{net['kind']}-seed{net['seed']}")

    def phase_build(self) -> None:
        t0 = time.perf_counter()
        jobs, ids = [], []
        for cfg in self._configs():
            if cfg["controller"] not in OPTIMISING:
                continue
            net = cfg["network"]
            bkey = _digest({"controller": cfg["controller"], "horizon": cfg["horizon"], "tail": cfg["tail"],
                            "problem": self.problem.digest(), "network": None if net is None else net["digest"]})
            bdir = self.cache.dir / "builds" / f"{cfg['controller']}-{bkey}"
            jobs.append((cfg["controller"], cfg["horizon"], cfg["tail"], self.s.problem, None if net is None else net["file"], str(bdir)))
            ids.append(self.config_id(cfg))

        def done(i, res):
            self.builds[ids[i]] = res
            self.cache.count("build", "cached" if res["skipped"] else "computed")

        _say(self.progress, f"build: {len(jobs)} C controllers (skipped when the input hash is unchanged)")
        self.runner.run(task_build, jobs, done, "build C controllers", self.progress)
        self.phase_info["build"] = {"status": "done", "seconds": time.perf_counter() - t0,
                                    "built": sum(not b["skipped"] for b in self.builds.values()), "total": len(jobs)}

    # ---------------------------------------------------------------- closed loops
    def order(self, index: int, optimising: bool) -> list[str]:
        if not optimising:
            return ["python"] * self.s.repeats
        first = ["c", "python"] if index % 2 == 0 else ["python", "c"]
        seq: list[str] = []
        for r in range(self.s.repeats):
            seq += first if r % 2 == 0 else first[::-1]  # ABBA: both backends equally often first
        return seq

    def phase_closed(self) -> None:
        from .ocp import DEFAULT_IPOPT_OPTIONS

        t0 = time.perf_counter()
        jobs, metas, keys = [], [], []
        records: dict[int, dict] = {}
        for i, cfg in enumerate(self._configs()):
            cid = self.config_id(cfg)
            optimising = cfg["controller"] in OPTIMISING
            order = self.order(i, optimising)
            build = self.builds.get(cid) if optimising else None
            key = self.cache.key("closed", {"config": {k: v for k, v in cfg.items() if k != "network"},
                                            "network": None if cfg["network"] is None else cfg["network"]["digest"],
                                            "problem": self.problem.digest(), "build": None if build is None else build["input_hash"],
                                            "order": order, "steps": self.s.steps, "ipopt": DEFAULT_IPOPT_OPTIONS})
            meta = {"id": cid, **cfg, "order": order, "build": None if build is None else build["output"]}
            rec = self.cache.load("closed", key)
            if rec is not None:
                records[i] = rec
                self.cache.count("closed", "cached")
                continue
            jobs.append((self.s.problem, cfg["controller"], cfg["horizon"], cfg["tail"],
                         None if cfg["network"] is None else cfg["network"]["file"],
                         None if build is None else build["output"], order, self.s.steps))
            metas.append((i, meta, key))

        def done(j, res):
            i, meta, key = metas[j]
            records[i] = self.cache.store("closed", key, {**meta, "runs": res["runs"]})
            self.cache.count("closed", "computed")

        _say(self.progress, f"closed loops: {len(jobs)} of {len(jobs) + len(records)} tasks to run on {self.runner.description}")
        self.runner.run(task_closed_loops, jobs, done, "closed loops", self.progress)
        self.closed = [records[i] for i in sorted(records)]
        self.phase_info["closed"] = {"status": "done", "seconds": time.perf_counter() - t0, "tasks": len(records),
                                     "run_now": len(jobs), "concurrent_workers": self.runner.workers}

    # ---------------------------------------------------------------- sweep
    def phase_sweep(self) -> None:
        from .ocp import DEFAULT_IPOPT_OPTIONS

        t0 = time.perf_counter()
        records: dict[int, dict] = {}
        jobs, metas = [], []
        for i, n in enumerate(self.s.sweep):
            key = self.cache.key("sweep", {"problem": self.problem.digest(), "horizon": n, "steps": self.s.steps,
                                           "ipopt": DEFAULT_IPOPT_OPTIONS})
            rec = self.cache.load("sweep", key)
            if rec is not None:
                records[i] = rec
                self.cache.count("sweep", "cached")
            else:
                jobs.append((self.s.problem, n, self.s.steps))
                metas.append((i, n, key))

        def done(j, res):
            i, n, key = metas[j]
            records[i] = self.cache.store("sweep", key, {"horizon": n, **res})
            self.cache.count("sweep", "computed")

        _say(self.progress, f"horizon sweep: {len(jobs)} of {len(self.s.sweep)} baseline closed loops to run")
        self.runner.run(task_sweep, jobs, done, "horizon sweep", self.progress)
        self.sweep = [records[i] for i in sorted(records)]
        self.phase_info["sweep"] = {"status": "done", "seconds": time.perf_counter() - t0, "points": len(records),
                                    "run_now": len(jobs)}


# ============================================================================ tables
def _pool(runs: Iterable[dict]) -> np.ndarray:
    arrays = [np.asarray(r["solve_ms"], dtype=float) for r in runs]
    return np.concatenate(arrays) if arrays else np.zeros(0)


def flat_runs(closed: Sequence[dict]) -> list[dict]:
    """One record per closed loop (the report's ``closed_loops``): summary and per-step ms."""
    out = []
    for task in closed:
        for run in task["runs"]:
            rid = f"{task['id']}/{run['backend']}/{run['repeat']}"
            out.append({"id": rid, "task": task["id"], "controller": task["controller"], "network": task["network"],
                        "backend": run["backend"], "repeat": run["repeat"], "position": run["position"],
                        "horizon": task["horizon"], "tail": task["tail"], "order": task["order"],
                        "summary": run["summary"], "stabilised": stabilised(run["summary"]),
                        "solve_ms": [t * 1e3 for t in run["solve_time"]]})
    return out


def table3(runs: Sequence[dict]) -> list[dict]:
    """Table III per controller and backend, from the closed-loop records alone."""
    rows = []
    for ctrl, kind, label in CONTROLLER_ROWS:
        for backend in ("python", "c"):
            sel = [r for r in runs if r["controller"] == ctrl and r["backend"] == backend]
            if not sel:
                continue
            first = [r for r in sel if r["repeat"] == 0]  # repeats give the same trajectory; J from repeat 0
            J = [r["summary"]["cost"] for r in first]
            failures = sorted({r["summary"]["first_failure_step"] for r in first if not r["summary"]["feasible"]})
            spread = 0.0
            for r in sel:
                ref = next(f for f in first if f["task"] == r["task"])
                spread = max(spread, abs(r["summary"]["cost"] - ref["summary"]["cost"]))
            rows.append({"controller": ctrl, "label": label, "backend": backend, "runs": [r["id"] for r in sel],
                         "networks": len(first), "time_ms": solve_time_stats(_pool(sel)),
                         "J_min": min(J), "J_max": max(J), "J_repeat_spread": spread,
                         "feasible": sum(r["summary"]["feasible"] for r in first),
                         "stabilised": sum(stabilised(r["summary"]) for r in first),
                         "failure_steps": failures,
                         "max_input_violation": max(r["summary"]["max_input_violation"] for r in sel),
                         "max_state_violation": max(r["summary"]["max_state_violation"] for r in sel),
                         "bounds_respected": sum(bool(r["summary"]["bounds_respected"]) for r in first),
                         "input_violating": sum(not r["summary"]["max_input_violation"] <= r["summary"]["bound_tolerance"] for r in first),
                         "state_violating": sum(not r["summary"]["max_state_violation"] <= r["summary"]["bound_tolerance"] for r in first)})
    return rows


def backend_comparison(runs: Sequence[dict]) -> list[dict]:
    """C against Python for every optimisation-based controller, pairs from the same task."""
    rows = []
    for ctrl, _, label in CONTROLLER_ROWS:
        if ctrl not in OPTIMISING:
            continue
        sel = [r for r in runs if r["controller"] == ctrl]
        ratios, j_rel, same_feas, pairs = [], 0.0, True, []
        for c in (r for r in sel if r["backend"] == "c"):
            py = next((r for r in sel if r["backend"] == "python" and r["task"] == c["task"] and r["repeat"] == c["repeat"]), None)
            if py is None:
                continue
            pairs.append([c["id"], py["id"]])
            k = min(len(c["solve_ms"]), len(py["solve_ms"]))
            a, b = np.asarray(py["solve_ms"][:k]), np.asarray(c["solve_ms"][:k])
            ratios.append(a / b)
            j_rel = max(j_rel, abs(c["summary"]["cost"] - py["summary"]["cost"]) / max(1e-12, abs(py["summary"]["cost"])))
            same_feas &= (c["summary"]["feasible"] == py["summary"]["feasible"]
                          and c["summary"]["first_failure_step"] == py["summary"]["first_failure_step"])
        if not pairs:
            continue
        c_ms = _pool(r for r in sel if r["backend"] == "c")
        p_ms = _pool(r for r in sel if r["backend"] == "python")
        rows.append({"controller": ctrl, "label": label, "pairs": pairs, "c_ms": solve_time_stats(c_ms), "python_ms": solve_time_stats(p_ms),
                     "ratio_median_per_step": float(np.median(np.concatenate(ratios))),
                     "ratio_of_means": float(p_ms.mean() / c_ms.mean()),
                     "J_max_rel_diff": j_rel, "same_feasibility": bool(same_feas)})
    return rows


def table2(training: dict[str, dict]) -> list[dict]:
    rows = []
    for kind in KINDS:
        if kind not in training:
            continue
        t = training[kind]
        r2 = [k["metrics"]["r2_val"] for k in t["kept"]]
        r2t = [k["metrics"]["r2_train"] for k in t["kept"]]
        row = {"kind": kind, "label": KIND_LABEL[kind], "outputs": None, "kept_seeds": [k["seed"] for k in t["kept"]],
               "r2_val_min": min(r2), "r2_val_max": max(r2), "r2_train_min": min(r2t), "r2_train_max": max(r2t),
               "paper_r2": PAPER["r2"][kind], "seeds": len(t["seeds"]),
               "seeds_feasible": sum(bool(s["closed_loop"]["feasible"]) for s in t["seeds"]),
               "kept_feasible": sum(bool(k["closed_loop"]["feasible"]) for k in t["kept"])}
        if kind == "state":
            e = [k["metrics"]["assumption1_max_inf_error"] for k in t["kept"]]
            f = [k["metrics"]["assumption1_fraction_within_gamma"] for k in t["kept"]]
            row.update(a1_max_err_min=min(e), a1_max_err_max=max(e), a1_within_min=min(f), a1_within_max=max(f),
                       a1_gamma=t["kept"][0]["metrics"]["assumption1_gamma"],
                       a1_holds=sum(bool(k["metrics"]["assumption1_holds_on_val"]) for k in t["kept"]))
        rows.append(row)
    return rows


def sweep_rows(sweep: Sequence[dict], problem) -> list[dict]:
    return [{"horizon": r["horizon"], "feasible": r["summary"]["feasible"], "first_failure_step": r["summary"]["first_failure_step"],
             "cost": r["summary"]["cost"], "final_state_norm": r["summary"]["final_state_norm"],
             "stabilised": stabilised(r["summary"]), "upright": upright(r["summary"], problem),
             "mean_ms": solve_time_stats(np.asarray(r["solve_time"]) * 1e3)["mean"]} for r in sweep]


# ============================================================================ formatting
def fmt(v: float | None, digits: int = 5) -> str:
    """Numbers in report.md: 5 significant digits (the test parses them back)."""
    if v is None:
        return "n/a"
    if v == 0:
        return "0"
    if abs(v) < 1e-3 or abs(v) >= 1e6:
        return f"{v:.{digits - 1}e}"
    return f"{v:.{digits}g}" if abs(v) < 10 ** digits else f"{v:.0f}"


def fmt_range(a: float, b: float) -> str:
    return fmt(a) if fmt(a) == fmt(b) else f"[{fmt(a)}, {fmt(b)}]"


def fmt_ms(st: dict) -> str:
    if not st["n"]:
        return "n/a"
    return f"{fmt(st['mean'])} ± {fmt(st['std'])} (median {fmt(st['median'])})"


def _md_table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(str(c).replace("|", "/") for c in row) + " |" for row in rows]
    return lines


def _feas_cell(row: dict) -> str:
    n, k = row["networks"], row["feasible"]
    if k == n:
        return f"feasible {k}/{n}"
    return f"infeasible {n - k}/{n} (steps {', '.join(str(s) for s in row['failure_steps'])})"


# ============================================================================ figures
def _closed_loop_objects(study: Study, selector: Callable[[dict, dict], bool]):
    from .simulate import ClosedLoop

    out = []
    for task in study.closed:
        for run in task["runs"]:
            if not selector(task, run):
                continue
            net = task["network"]
            name = task["controller"] + ("" if net is None else f" s{net['seed']}")
            out.append(ClosedLoop(study.problem, name, run["backend"], study.s.steps, np.asarray(run["states"]),
                                  np.asarray(run["inputs"]).reshape(-1, study.problem.nu), np.asarray(run["solve_time"]),
                                  np.asarray(run["iterations"], dtype=int), run["statuses"], run["first_failure_step"]))
    return out


def figure_sweep(rows: Sequence[dict], path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    n = np.array([r["horizon"] for r in rows])
    J = np.array([r["cost"] for r in rows])
    ax.plot(n, J, "-", color="grey", linewidth=0.8)
    groups = (("stabilised", lambda r: r["stabilised"], "o", "tab:green"),
              ("feasible, not stabilised at 5 s", lambda r: r["feasible"] and not r["stabilised"], "s", "tab:orange"),
              ("infeasible (J up to the failure)", lambda r: not r["feasible"], "x", "tab:red"))
    for label, pick, marker, color in groups:
        idx = [i for i, r in enumerate(rows) if pick(r)]
        if idx:
            ax.plot(n[idx], J[idx], marker, color=color, label=label, markersize=7, linestyle="none")
    ax.axvline(PAPER["min_stabilising_horizon"] - 0.5, color="tab:blue", linestyle=":", linewidth=1,
               label=f"paper: fails below N = {PAPER['min_stabilising_horizon']}")
    ax.set_yscale("log")
    ax.set_xlabel("baseline horizon N")
    ax.set_ylabel("trajectory cost J (5 s)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def figure_assumption1(errors: dict[int, np.ndarray], gamma: float, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    hi = max(float(e.max()) for e in errors.values())
    bins = np.logspace(np.log10(max(1e-4, min(float(e.min()) for e in errors.values()))), np.log10(max(hi, gamma * 1.1)), 60)
    for seed, e in errors.items():
        ax.hist(e, bins=bins, histtype="step", label=f"seed {seed}: max {e.max():.3g}, {np.mean(e < gamma):.1%} < gamma")
    ax.axvline(gamma, color="black", linestyle="--", label=f"gamma = {gamma}")
    ax.set_xscale("log")
    ax.set_xlabel("infinity-norm error of f_s(x_M) against the tail of Phi_gamma(x), per validation sample")
    ax.set_ylabel("samples")
    ax.set_title("Assumption 1: state-network error against gamma (validation split)")
    ax.legend(fontsize="x-small")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def figure_times(runs: Sequence[dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels, data = [], []
    for ctrl, _, label in CONTROLLER_ROWS:
        for backend in ("python", "c"):
            ms = _pool(r for r in runs if r["controller"] == ctrl and r["backend"] == backend)
            if ms.size:
                labels.append(f"{label}\n({backend})")
                data.append(ms)
    fig, ax = plt.subplots(figsize=(10, 4.5))
    ax.boxplot(data, showfliers=True, flierprops={"markersize": 2})
    ax.set_xticks(range(1, len(labels) + 1), labels, fontsize="x-small", rotation=30)
    ax.set_yscale("log")
    ax.set_ylabel("solve time per step [ms]")
    ax.set_title("Per-step wall time of every closed loop of Table III")
    ax.grid(True, axis="y", which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ============================================================================ discussion
def _compare_range(ours: tuple[float, float], paper: Sequence[float]) -> str:
    a, b = ours
    c, d = paper
    if c - 0.005 <= a and b <= d + 0.005:
        return "within the paper's range"
    if b < c:
        return "below the paper's range"
    if a > d:
        return "above the paper's range"
    return "overlapping the paper's range but not inside it"


def discussion(rep: dict) -> list[str]:
    """Plain-words findings, generated from the numbers (never edited toward the paper)."""
    out: list[str] = []
    s = rep["settings"]
    if s["quick"]:
        out.append(f"This is a --quick run ({s['samples']} + {s['val']} samples, {s['seeds']} seeds keeping {s['keep']}, "
                   f"{s['epochs']} epochs, horizon sweep at N = {', '.join(map(str, s['sweep']))}). Its networks are trained "
                   "on a fraction of the paper's data for a fraction of its epochs, so every network-based figure below is "
                   "expected to differ from the paper; only the baseline and short-horizon rows are comparable.")
    t3 = {(r["controller"], r["backend"]): r for r in rep["tables"].get("table3", [])}
    P = PAPER["table3"]

    def rows_py(c):
        return t3.get((c, "python"))

    b = rows_py("baseline")
    if b:
        pj = P["baseline"]["J"][0]
        agree = abs(b["J_min"] - pj) <= 0.005 + 1e-4 * pj
        out.append(f"Baseline (N = {s['horizon'] + s['tail']}): J = {b['J_min']:.4f} against the paper's {pj}; "
                   + ("agrees to the paper's two decimals." if agree else f"differs by {b['J_min'] - pj:+.3f}.")
                   + (" It is feasible over all steps." if b["feasible"] == b["networks"] else " It becomes INFEASIBLE, unlike in the paper."))
    sh = rows_py("short")
    if sh:
        if sh["feasible"] == sh["networks"]:
            out.append("Short horizon: stays feasible, unlike the paper (which reports infeasibility at step 69).")
        else:
            step = sh["failure_steps"][0]
            same = step == PAPER["short_failure_step"]
            out.append(f"Short horizon (M = {s['horizon']}): infeasible at step {step} (t = {step * rep['problem']['ts']:.2f} s), "
                       f"J = {sh['J_min']:.4f}; the paper: step 69 (1.38 s), J = 203.67 — "
                       + ("the same step" if same else "a different step") + ".")
    nh = rows_py("nh")
    if nh:
        rng = (nh["J_min"], nh["J_max"])
        out.append(f"Neural Horizon MPC ({nh['networks']} networks): J in [{rng[0]:.2f}, {rng[1]:.2f}], "
                   f"{_compare_range(rng, P['nh']['J'])} [103.51, 107.22]; feasible for {nh['feasible']} of {nh['networks']}, "
                   f"stabilised (‖x_T‖∞ < {STABILISED_TOL}) for {nh['stabilised']}; input and state bounds respected by "
                   f"{nh['bounds_respected']} of {nh['networks']}.")
    nb = rows_py("nh-nobounds")
    if nb and nh:
        diff = rep["checks"].get("nh_vs_nobounds_max_state_diff")
        same = diff is not None and diff < 1e-6 and bool(rep["checks"].get("nh_vs_nobounds_same_length"))
        out.append(f"Without tail state bounds: J in [{nb['J_min']:.2f}, {nb['J_max']:.2f}]; largest state difference to the "
                   f"bounded version with the same network {fmt(diff)} — "
                   + ("identical trajectories, as the paper reports." if same else "NOT identical, unlike the paper's report."))
    co = rows_py("cost")
    if co:
        tr = next((r for r in rep["tables"].get("table2", []) if r["kind"] == "cost"), None)
        seeds_txt = (f"; over all {tr['seeds']} trained seeds (training closed loops) {tr['seeds'] - tr['seeds_feasible']} become "
                     f"infeasible (paper: 6 of 10)") if tr else ""
        out.append(f"Cost-Estimation MPC: of the {co['networks']} kept networks {co['networks'] - co['feasible']} become infeasible "
                   f"and {co['stabilised']} stabilise; J in [{co['J_min']:.2f}, {co['J_max']:.2f}] against the paper's "
                   f"[385.11, 1801.98]{seeds_txt}. (J of an infeasible run sums only the steps before the failure.)")
    im = rows_py("imitation")
    if im:
        rng = (im["J_min"], im["J_max"])
        out.append(f"Imitation controller: J in [{rng[0]:.2f}, {rng[1]:.2f}] ({_compare_range(rng, P['imitation']['J'])} "
                   f"[104.39, 106.08]); {im['input_violating']} of {im['networks']} violate the input bounds "
                   f"(largest violation {fmt(im['max_input_violation'])} N; the paper: most do), {im['state_violating']} the "
                   f"state bounds; {im['feasible']} of {im['networks']} run all steps, {im['stabilised']} stabilise.")
    if b and nh:
        ours = b["time_ms"]["mean"] / nh["time_ms"]["mean"]
        paper = P["baseline"]["ms_mean"] / P["nh"]["ms_mean"]
        out.append(f"Wall time (pure Python, as in the paper): baseline {b['time_ms']['mean']:.2f} ms, nh {nh['time_ms']['mean']:.2f} ms "
                   f"per step on average, a ratio of {ours:.2f} (paper {paper:.2f}: 160 / 53 ms on a Ryzen 9 5950X). Absolute "
                   "times are this machine's and are not comparable with the paper's.")
        frac = rep["checks"].get("nh_faster_than_baseline_fraction")
        if frac is not None:
            out.append(f"The paper says nh is faster than the baseline at every iteration: here at {frac:.1%} of the time steps "
                       "(same step index, Python backend, repeat 0).")
    if sh and nh:
        faster = nh["time_ms"]["mean"] < sh["time_ms"]["mean"]
        out.append(f"nh against the short horizon: {nh['time_ms']['mean']:.2f} vs {sh['time_ms']['mean']:.2f} ms on average — nh is "
                   + ("faster, as in the paper." if faster else "slower, unlike the paper (53 vs 63 ms)."))
    if nb and nh:
        faster = nb["time_ms"]["mean"] < nh["time_ms"]["mean"]
        out.append(f"nh without tail bounds: {nb['time_ms']['mean']:.2f} ms vs {nh['time_ms']['mean']:.2f} ms with — "
                   + ("faster, as in the paper (49 vs 53 ms)." if faster else "not faster, unlike the paper (49 vs 53 ms)."))
    if im:
        out.append(f"Imitation network evaluation: {im['time_ms']['mean']:.3f} ms per step (paper 0.09 ms).")
    for r in rep["tables"].get("backends", []):
        out.append(f"{r['label']}: the generated C controller is {r['ratio_median_per_step']:.2f}x faster than the pure-Python one "
                   f"(median of per-step ratios; {r['ratio_of_means']:.2f}x on the means), same feasibility: "
                   f"{'yes' if r['same_feasibility'] else 'NO'}, J relative difference at most {fmt(r['J_max_rel_diff'])}.")
    for r in rep["tables"].get("table2", []):
        rng = (r["r2_val_min"], r["r2_val_max"])
        out.append(f"R^2 of the {r['kind']} network (kept {len(r['kept_seeds'])}): [{rng[0]:.4f}, {rng[1]:.4f}], "
                   f"{_compare_range(rng, r['paper_r2'])} [{r['paper_r2'][0]}, {r['paper_r2'][1]}].")
        if r["kind"] == "state":
            out.append(f"Assumption 1 (‖f_s − Phi_gamma‖∞ < gamma = {r['a1_gamma']}) holds on the validation split for "
                       f"{r['a1_holds']} of {len(r['kept_seeds'])} kept state networks: the largest error is "
                       f"{fmt(r['a1_max_err_min'])} to {fmt(r['a1_max_err_max'])}, and only {r['a1_within_min']:.1%} to "
                       f"{r['a1_within_max']:.1%} of the samples are within gamma. The paper assumes it and reports no measurement "
                       "of it; its recursive-feasibility argument (Corollary 1) therefore does not cover these networks as "
                       "trained, although their closed loops can still be feasible.")
    sw = rep["tables"].get("sweep", [])
    if sw:
        stab = [r["horizon"] for r in sw if r["stabilised"]]
        up = [r["horizon"] for r in sw if r["upright"]]
        smallest = None
        ns = sorted(r["horizon"] for r in sw)
        for n in ns:
            if all(r["stabilised"] for r in sw if r["horizon"] >= n):
                smallest = n
                break
        txt = (f"Horizon sweep (Fig. 2, N = {ns[0]}..{ns[-1]}, {len(ns)} points): stabilised (feasible and ‖x_T‖∞ < "
               f"{STABILISED_TOL}) for N in {{{', '.join(map(str, stab))}}}; ")
        txt += (f"from N = {smallest} on every tested horizon stabilises" if smallest is not None else "no horizon stabilises")
        txt += f" (paper: below {PAPER['min_stabilising_horizon']} the MPC fails to stabilise). "
        txt += f"With the pole alone upright at 5 s (|theta_T|, |omega_T| < {UPRIGHT_TOL}): N in {{{', '.join(map(str, up))}}}."
        if smallest is not None and smallest != PAPER["min_stabilising_horizon"]:
            txt += f" Our threshold differs from the paper's by {smallest - PAPER['min_stabilising_horizon']:+d}."
        infeasible = [r["horizon"] for r in sw if not r["feasible"]]
        if infeasible:
            txt += f" Infeasible: N in {{{', '.join(map(str, infeasible))}}}."
        out.append(txt)
    return out


# ============================================================================ report
def build_report(study: Study, started: float, phases: Sequence[str], runner_description: str) -> dict:
    from . import machine

    s = study.s
    rep: dict[str, Any] = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "generator": f"nhcodegen {__version__}",
        "mode": "quick" if s.quick else "full", "settings": s.as_dict(), "phases": list(phases),
        "command": study.command, "runner": runner_description, "machine": machine.describe(),
        "problem": {"name": study.problem.name, "digest": study.problem.digest(), "ts": study.problem.ts,
                    "state_names": list(study.problem.state_names)},
        "criteria": {"stabilised": f"feasible and ‖x_T‖∞ < {STABILISED_TOL}",
                     "upright": f"feasible and |theta_T|, |omega_T| < {UPRIGHT_TOL}",
                     "bound_violation": "above the summary's bound_tolerance"},
        "paper": PAPER, "phase_info": study.phase_info, "cache": study.cache.stats,
        "dataset": study.data, "training": study.training, "builds": study.builds,
        "closed_loops": flat_runs(study.closed),
        "sweep": [{"horizon": r["horizon"], "summary": r["summary"], "solve_ms": [t * 1e3 for t in r["solve_time"]]}
                  for r in study.sweep],
        "tables": {}, "checks": {}, "figures": [],
    }
    runs = rep["closed_loops"]
    if study.training:
        rep["tables"]["table2"] = table2(study.training)
        for row in rep["tables"]["table2"]:
            row["outputs"] = {"state": study.problem.nx * s.tail, "cost": 2, "imitation": study.problem.nu}[row["kind"]]
    if runs:
        rep["tables"]["table3"] = table3(runs)
        rep["tables"]["backends"] = backend_comparison(runs)
        # nh vs nh-nobounds, same network (Python, repeat 0)
        diffs, same_length = [], []
        for r in runs:
            if r["controller"] == "nh" and r["backend"] == "python" and r["repeat"] == 0:
                twin_task = r["task"].replace("nh/", "nh-nobounds/", 1)
                a = next(t for t in study.closed if t["id"] == r["task"])["runs"]
                bt = next((t for t in study.closed if t["id"] == twin_task), None)
                if bt is None:
                    continue
                xa = np.asarray(next(x for x in a if x["backend"] == "python" and x["repeat"] == 0)["states"])
                xb = np.asarray(next(x for x in bt["runs"] if x["backend"] == "python" and x["repeat"] == 0)["states"])
                k = min(len(xa), len(xb))
                diffs.append(float(np.max(np.abs(xa[:k] - xb[:k]))))
                same_length.append(len(xa) == len(xb))
        rep["checks"]["nh_vs_nobounds_max_state_diff"] = max(diffs) if diffs else None
        rep["checks"]["nh_vs_nobounds_same_length"] = all(same_length) if same_length else None
        base = next((r for r in runs if r["controller"] == "baseline" and r["backend"] == "python" and r["repeat"] == 0), None)
        fr = []
        for r in runs:
            if base is not None and r["controller"] == "nh" and r["backend"] == "python" and r["repeat"] == 0:
                k = min(len(r["solve_ms"]), len(base["solve_ms"]))
                fr.extend((np.asarray(r["solve_ms"][:k]) < np.asarray(base["solve_ms"][:k])).tolist())
        rep["checks"]["nh_faster_than_baseline_fraction"] = float(np.mean(fr)) if fr else None
    if study.sweep:
        rep["tables"]["sweep"] = sweep_rows(study.sweep, study.problem)
    figures = _figures(study, rep)
    rep["figures"] = figures
    rep["discussion"] = discussion(rep)
    rep["seconds"] = time.perf_counter() - started
    return rep


def _figures(study: Study, rep: dict) -> list[str]:
    from .plots import plot_closed_loops

    out_dir, files = study.out, []
    tag = " (quick)" if study.s.quick else ""
    if study.closed:
        first_py = lambda t, r: r["backend"] == "python" and r["repeat"] == 0  # noqa: E731
        fig3 = _closed_loop_objects(study, lambda t, r: first_py(t, r) and t["controller"] in ("short", "baseline", "nh"))
        fig3.sort(key=lambda c: ("short", "baseline", "nh").index(c.controller.split(" ")[0]))
        if fig3:
            plot_closed_loops(fig3, out_dir / "fig3_short_baseline_nh.png",
                              f"Fig. 3{tag}: short horizon, baseline, neural horizon (Python); * = infeasible")
            files.append("fig3_short_baseline_nh.png")
        approx = ("cost", "nh", "nh-nobounds", "imitation")
        fig4 = _closed_loop_objects(study, lambda t, r: first_py(t, r) and t["controller"] in approx)
        fig4.sort(key=lambda c: approx.index(c.controller.split(" ")[0]))
        if fig4:
            plot_closed_loops(fig4, out_dir / "fig4_approximation_based.png",
                              f"Fig. 4{tag}: all approximation-based controllers (Python); * = infeasible")
            files.append("fig4_approximation_based.png")
        figure_times(rep["closed_loops"], out_dir / "fig_solve_times.png")
        files.append("fig_solve_times.png")
    if study.sweep:
        figure_sweep(rep["tables"]["sweep"], out_dir / "fig2_horizon_sweep.png",
                     f"Fig. 2{tag}: baseline trajectory cost against horizon N (Python)")
        files.append("fig2_horizon_sweep.png")
    if "state" in study.training and study.data is not None:
        from .dataset import load_dataset
        from .network import load_network
        from .train import features_labels

        data = load_dataset(study.data["path"])
        xv, yv = features_labels(study.problem, data, "state", "val")
        errors = {}
        for k in study.training["state"]["kept"]:
            net = load_network(k["file"], kind="state")
            errors[k["seed"]] = np.abs(net(xv) - yv).max(axis=1)
        figure_assumption1(errors, study.s.gamma, out_dir / "fig_assumption1.png")
        files.append("fig_assumption1.png")
    return files


def render_markdown(rep: dict) -> str:
    s = rep["settings"]
    L: list[str] = []
    L.append(f"# Neural Horizon MPC: reproduction of the paper's study ({rep['mode']} run)")
    L.append("")
    L.append(f"Generated by `{rep['command'] or 'nhcodegen reproduce'}` ({rep['generator']}). Every number here is computed from "
             "the records in `report.json` (each closed loop's summary and per-step solve times are stored there); "
             "the paper's figures are quoted beside ours, never used to choose anything.")
    if rep["mode"] == "quick":
        L.append("")
        L.append("> **Quick run**: reduced data and training. Numbers of network-based controllers are not comparable to the paper.")
    m = rep["machine"]
    L += ["", f"- machine: {m['cpu']}, {m['cores']} cores; {m['os']}; IPOPT {m['ipopt']}; BLAS {m['blas']}",
          f"- tasks ran on: {rep['runner']}",
          f"- settings: M = {s['horizon']}, N = {s['horizon'] + s['tail']} (tail {s['tail']}), gamma = {s['gamma']}, "
          f"{s['samples']} + {s['val']} samples (seed {s['data_seed']}), {s['seeds']} seeds per network keeping {s['keep']}, "
          f"{s['epochs']} epochs, hidden {s['hidden']} tanh, {s['steps']} closed-loop steps, "
          f"{s['repeats']} run(s) per backend of every optimisation-based controller",
          f"- criteria: stabilised = {rep['criteria']['stabilised']}; bound violation = {rep['criteria']['bound_violation']}"]
    L += ["", "## Phases", ""]
    rows = []
    for ph, info in rep["phase_info"].items():
        rows.append([ph, info.get("status", ""), f"{info['seconds']:.1f}", json.dumps(rep["cache"].get(ph, {}), sort_keys=True)])
    L += _md_table(["phase", "status", "seconds", "cache (tasks)"], rows)
    if rep.get("dataset"):
        d = rep["dataset"]
        L += ["", f"Data set: `{d['file']}`, content hash `{d['content_hash'][:16]}`"
              + (f", reused from `{d['reused_from']}`" if d.get("reused_from") else "")
              + (f"; {d['solver']['failures']} failed solves redrawn, {d['solver']['chains']} chains" if d.get("solver") else "")]
    if "table2" in rep["tables"]:
        L += ["", "## Table II: R^2 of the networks (validation split)", ""]
        rows = []
        for r in rep["tables"]["table2"]:
            rows.append([r["label"], str(r["outputs"]), str(PAPER["outputs"][r["kind"]]), fmt_range(r["r2_val_min"], r["r2_val_max"]),
                         f"[{r['paper_r2'][0]}, {r['paper_r2'][1]}]", fmt_range(r["r2_train_min"], r["r2_train_max"]),
                         ", ".join(map(str, r["kept_seeds"])), f"{r['seeds_feasible']}/{r['seeds']}"])
        L += _md_table(["network", "outputs", "paper outputs", "R^2 val (kept)", "paper R^2", "R^2 train (kept)", "kept seeds",
                        "feasible closed loops (all seeds)"], rows)
        st = next((r for r in rep["tables"]["table2"] if r["kind"] == "state"), None)
        if st:
            L += ["", f"Assumption 1 for the state network (gamma = {st['a1_gamma']}): max ‖e‖∞ on the validation split "
                  f"{fmt_range(st['a1_max_err_min'], st['a1_max_err_max'])}; fraction of samples with ‖e‖∞ < gamma "
                  f"{fmt_range(st['a1_within_min'], st['a1_within_max'])}; holds for {st['a1_holds']}/{len(st['kept_seeds'])} kept networks.",
                  "", "![Assumption 1](fig_assumption1.png)"]
        for kind, t in rep["training"].items():
            if t.get("reused_from"):
                L += ["", f"The {kind} networks were reused from `{t['reused_from']}` (same data hash, problem and training settings)."]
    if "table3" in rep["tables"]:
        L += ["", "## Table III: closed-loop metrics (pure Python backend, as in the paper)", "",
              "Wall time: mean ± std over every step of every run (all kept networks, all repeats); J: range over networks.", ""]
        rows = []
        for r in (x for x in rep["tables"]["table3"] if x["backend"] == "python"):
            p = PAPER["table3"][r["controller"]]
            rows.append([r["label"], f"{fmt(p['ms_mean'])} ± {fmt(p['ms_std'])}", fmt_ms(r["time_ms"]), fmt_range(*p["J"]),
                         fmt_range(r["J_min"], r["J_max"]), p["feasible"], _feas_cell(r), f"{r['stabilised']}/{r['networks']}",
                         f"{fmt(r['max_input_violation'])} ({r['input_violating']}/{r['networks']})",
                         f"{fmt(r['max_state_violation'])} ({r['state_violating']}/{r['networks']})"])
        L += _md_table(["controller", "paper ms", "ours ms", "paper J", "ours J", "paper feasibility", "ours feasibility",
                        "stabilised", "max input viol. (nets)", "max state viol. (nets)"], rows)
        L += ["", "## Table III-b: generated C (cffi) against pure Python", "",
              "The runs of one controller and network alternate between the backends in one task (order C, Py, Py, C or "
              "Py, C, C, Py), so that a change in machine load affects both; the ratio pairs step t of the C run with step t "
              "of the Python run of the same repeat.", ""]
        rows = []
        for r in rep["tables"]["backends"]:
            c = next(x for x in rep["tables"]["table3"] if x["controller"] == r["controller"] and x["backend"] == "c")
            rows.append([r["label"], fmt_ms(r["c_ms"]), fmt_ms(r["python_ms"]), fmt(r["ratio_median_per_step"]), fmt(r["ratio_of_means"]),
                         fmt_range(c["J_min"], c["J_max"]), _feas_cell(c), fmt(r["J_max_rel_diff"]), "yes" if r["same_feasibility"] else "NO"])
        L += _md_table(["controller", "C ms", "Python ms", "Python/C (median per step)", "Python/C (means)", "C J",
                        "C feasibility", "max rel. J diff", "same feasibility"], rows)
        L += ["", "![Per-step solve times](fig_solve_times.png)"]
        L += ["", "## Figures 3 and 4: swing-up trajectories", "",
              "![Fig. 3](fig3_short_baseline_nh.png)", "", "![Fig. 4](fig4_approximation_based.png)"]
    if "sweep" in rep["tables"]:
        L += ["", "## Figure 2: baseline trajectory cost against the horizon", ""]
        rows = [[str(r["horizon"]), "yes" if r["feasible"] else f"no (step {r['first_failure_step']})", fmt(r["cost"]),
                 fmt(r["final_state_norm"]), "yes" if r["stabilised"] else "no", "yes" if r["upright"] else "no", fmt(r["mean_ms"])]
                for r in rep["tables"]["sweep"]]
        L += _md_table(["N", "feasible", "J", "‖x_T‖∞", "stabilised", "pole upright", "mean ms"], rows)
        L += ["", "![Fig. 2](fig2_horizon_sweep.png)"]
    L += ["", "## Discussion", ""]
    L += [f"- {d}" for d in rep["discussion"]]
    L += ["", f"Total time of this invocation: {rep['seconds']:.1f} s.", ""]
    return "\n".join(L)


# ============================================================================ entry point
def resolve_phases(spec: str | Sequence[str] | None) -> list[str]:
    if spec is None or spec == "all":
        return list(PHASES)
    wanted = [p.strip() for p in spec.split(",")] if isinstance(spec, str) else list(spec)
    bad = [p for p in wanted if p not in PHASES]
    if bad:
        raise NhError(f"--phases {','.join(wanted)}: unknown phase {bad[0]!r}; choose from {', '.join(PHASES)} or all")
    closure = set(wanted)
    for p in wanted:
        closure.update(PHASE_NEEDS[p])
    return [p for p in PHASES if p in closure]


def reproduce(out_dir: str | Path = "report", *, quick: bool = False, settings: Settings | None = None,
              workers: int | None = None, scheduler: str | None = None, reuse: Sequence[str | Path] | None = None,
              phases: str | Sequence[str] | None = None, progress: bool = True, command: str | None = None) -> dict:
    """Run the study and write ``report.md``, ``report.json`` and the PNGs into ``out_dir``."""
    started = time.perf_counter()
    settings = settings or (QUICK if quick else FULL)
    if workers is not None and workers < 1:
        raise NhError(f"--workers {workers}: must be at least 1")
    workers = workers or os.cpu_count() or 1
    phase_list = resolve_phases(phases)
    out = Path(out_dir)
    from .build import check_output_path

    check_output_path(out.absolute())  # builds go beneath it
    if scheduler is not None:
        check_scheduler_address(scheduler)
    missing = [str(d) for d in reuse or () if not Path(d).is_dir()]  # the defaults may be absent, a named one not
    if missing:
        raise NhError(f"--reuse {missing[0]}: no such directory; give a directory of earlier data sets or networks")
    reuse_dirs = [Path(d) for d in (("data", "models") if reuse is None else reuse)]
    runner = DaskRunner(scheduler) if scheduler else LocalRunner(workers)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        runner.close()
        raise NhError(f"-o {out}: cannot create the report directory ({exc.strerror})") from None
    try:
        study = Study(settings, out, runner, workers=workers, reuse=reuse_dirs, progress=progress, command=command)
        for phase in phase_list:
            getattr(study, f"phase_{phase}")()
        rep = build_report(study, started, phase_list, runner.description)
    finally:
        runner.close()
    rep = _jsonable(rep)
    _write_json(out / "report.json", rep)
    write_text_atomic(out / "report.md", render_markdown(rep))
    return rep
