"""The study: its settings, its content-keyed cache, its jobs and its phases.

Every phase hands its jobs to a :class:`nhcodegen.parallel.Runner` (local processes or a Dask
cluster) and stores each result in the cache as it arrives, so that an interrupted run
resumes where it stopped. The jobs reuse the pipeline's own code: data generation
(:func:`nhcodegen.dataset.generate`), one training seed (:func:`nhcodegen.train.seed_job`, the
job ``nhcodegen train`` runs), a build (:func:`nhcodegen.build.build`) and closed loops of the
controllers ``nhcodegen simulate`` makes (:func:`nhcodegen.controllers.make_python_controller`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .. import __version__, variants
from ..errors import NhError
from ..files import write_text_atomic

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
# the paper's MPC warm-starts every solve from the last plan and nothing else: the product's re-seeding
# of a solve whose objective rose (the runtime option reseed_starts) is left out of its tables
PAPER_RESEED_STARTS = 0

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
def digest(payload: Any) -> str:
    blob = json.dumps(payload, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json(path: Path, data: Any) -> None:
    write_text_atomic(path, json.dumps(jsonable(data), indent=1, sort_keys=True) + "\n")


def read_json(path: Path) -> Any | None:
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
        return digest({"phase": phase, "cache_version": CACHE_VERSION, "nhcodegen": __version__, **payload})

    def path(self, phase: str, key: str, suffix: str = ".json") -> Path:
        return self.dir / f"{phase}-{key}{suffix}"

    def load(self, phase: str, key: str) -> dict | None:
        rec = read_json(self.path(phase, key))
        return rec if isinstance(rec, dict) and rec.get("key") == key else None

    def store(self, phase: str, key: str, record: dict) -> dict:
        record = {**record, "key": key, "phase": phase}
        write_json(self.path(phase, key), record)
        return record

    def count(self, phase: str, what: str, n: int = 1) -> None:
        s = self.stats.setdefault(phase, {})
        s[what] = s.get(what, 0) + n


def say(progress: bool, msg: str) -> None:
    if progress:
        print(f"reproduce: {msg}", file=sys.stderr, flush=True)


# ============================================================================ jobs
# Top-level functions of plain data (paths, names, numbers): they run the same in a local
# worker process and on a Dask worker (nhcodegen.parallel gives each process one job at a time).
def build_job(job: tuple) -> dict:
    """Generate and compile one C controller (skipped by ``build`` when up to date)."""
    from ..build import build
    from ..codegen import BuildSettings

    controller, horizon, tail, problem, model_path, out_dir = job
    result = build(BuildSettings(controller, horizon, tail, problem, model_path), out_dir)
    return {"controller": controller, "dir": out_dir, "model": model_path, **result}


def _closed_loop_record(r, backend_repeat: int, position: int, horizon: int, tail: int) -> dict:
    return {"backend": r.backend, "repeat": backend_repeat, "position": position,
            "summary": r.summary(horizon=horizon, tail=tail, problem=r.problem.name),
            "states": r.states.tolist(), "inputs": r.inputs.tolist(), "solve_time": r.solve_time.tolist(),
            "iterations": r.iterations.tolist(), "statuses": list(r.statuses), "first_failure_step": r.first_failure_step}


def closed_loops_job(job: tuple) -> dict:
    """Closed loops of one controller (one network), the backends in the given order, back to back."""
    from ..controllers import make_python_controller
    from ..problem import load_problem
    from ..simulate import run_closed_loop

    problem_spec, controller, horizon, tail, model_path, build_dir, order, steps = job
    problem = load_problem(problem_spec)
    controllers: dict[str, Any] = {}
    if "python" in order:
        controllers["python"], _ = make_python_controller(problem, controller, horizon, tail, model_path,
                                                          reseed_starts=PAPER_RESEED_STARTS)
    if "c" in order:
        from ..bind import CController

        controllers["c"] = CController(build_dir)
        if "reseed_starts" in controllers["c"].manifest.get("ocp", {}).get("runtime_defaults", {}):
            if controllers["c"].set_option("reseed_starts", PAPER_RESEED_STARTS) != 0:
                raise RuntimeError(f"{build_dir}: the controller refused reseed_starts {PAPER_RESEED_STARTS}")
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


def sweep_job(job: tuple) -> dict:
    """One baseline closed loop with horizon N (pure Python), for Fig. 2."""
    from ..controllers import make_python_controller
    from ..problem import load_problem
    from ..simulate import run_closed_loop

    problem_spec, horizon, steps = job
    problem = load_problem(problem_spec)
    controller, _ = make_python_controller(problem, "baseline", horizon, 0, None, reseed_starts=PAPER_RESEED_STARTS)
    return _closed_loop_record(run_closed_loop(problem, controller, steps=steps), 0, 0, horizon, 0)


# ============================================================================ phases
class Study:
    """The phases of one study; ``runner`` runs their jobs (``scheduler``: its Dask address, if any,
    for the data chains, which :func:`nhcodegen.dataset.generate` runs itself)."""

    def __init__(self, settings: Settings, out_dir: Path, runner, *, workers: int, reuse: Sequence[Path],
                 progress: bool, command: str | None, scheduler: str | None = None):
        from ..problem import load_problem

        self.s, self.out, self.runner, self.workers = settings, Path(out_dir).absolute(), runner, workers
        self.scheduler = scheduler
        self.reuse, self.progress, self.command = [Path(d) for d in reuse], progress, command
        self.cache = Cache(self.out)
        self.problem = load_problem(settings.problem)
        self.phase_info: dict[str, dict[str, Any]] = {}
        self.data: dict[str, Any] | None = None
        self.training: dict[str, dict[str, Any]] = {}
        self.builds: dict[str, dict[str, Any]] = {}
        self.closed: list[dict[str, Any]] = []
        self.sweep: list[dict[str, Any]] = []

    def run(self, fn: Callable[[Any], Any], jobs: Sequence[Any], on_done: Callable[[int, Any], None], desc: str,
            **init: Any) -> None:
        """The jobs on the study's runner, each result stored by ``on_done`` as it arrives."""
        if not jobs:
            return
        from tqdm import tqdm

        with tqdm(total=len(jobs), desc=desc, unit="task", disable=not self.progress, leave=True) as bar:
            def done(i: int, result: Any) -> None:
                on_done(i, result)
                bar.update()

            self.runner.map(fn, jobs, on_done=done, **init)

    # ---------------------------------------------------------------- data
    def data_spec(self):
        from ..dataset import DataSpec

        s = self.s
        return DataSpec(s.problem, s.horizon, s.tail, s.gamma, s.samples, s.val, s.data_seed)

    def _data_matches(self, meta: dict, spec) -> bool:
        from ..dataset import FORMAT, FORMAT_VERSION

        return (meta.get("format") == FORMAT and meta.get("format_version") == FORMAT_VERSION
                and meta.get("problem_digest") == self.problem.digest()
                and all(meta.get(k) == v for k, v in spec.recorded().items()))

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
        from ..dataset import generate, load_dataset

        t0 = time.perf_counter()
        spec = self.data_spec()
        key = self.cache.key("data", {"spec": dataclasses.asdict(spec), "problem": self.problem.digest()})
        path = self.cache.path("data", key, ".npz")
        rec = self.cache.load("data", key)
        status = "cached"
        if rec is None or not path.is_file():
            prior = self._find_prior_data(spec)
            if prior is not None:
                say(self.progress, f"data: reusing {prior} (same settings and problem digest; verifying its content hash)")
                load_dataset(prior)  # verifies the content hash
                tmp = path.with_name(f".{path.name}.tmp")
                shutil.copyfile(prior, tmp)
                os.replace(tmp, path)
                status, source = "reused", str(prior.absolute())
            else:
                say(self.progress, f"data: generating {spec.samples} + {spec.val} samples of Phi_gamma (gamma = {spec.gamma})")
                generate(spec, path, workers=self.workers, scheduler=self.scheduler, progress=self.progress,
                         command=self.command)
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
        say(self.progress, f"data: {status} ({path.name}, content hash {data.meta['content_hash'][:12]})")

    # ---------------------------------------------------------------- train
    def train_spec(self, kind: str):
        from ..train import TrainSpec

        return TrainSpec(kind, epochs=self.s.epochs, hidden=tuple(self.s.hidden))

    def _base(self, kind: str) -> str:
        return f"{self.problem.name}_{kind}_{self.s.horizon}_{self.s.tail}"

    def _expected_training(self, kind: str) -> dict[str, Any]:
        spec = dataclasses.asdict(self.train_spec(kind))
        spec["hidden"] = list(spec["hidden"])
        return {**spec, "seeds": self.s.seeds, "keep": self.s.keep}

    def _find_prior_training(self, kind: str) -> tuple[Path, dict, list[Path]] | None:
        """A ``nhcodegen train`` output whose kept networks provably match this study."""
        from ..network import load_network

        expected = self._expected_training(kind)
        for d in self.reuse:
            report_path = d / f"{self._base(kind)}_train.json"
            report = read_json(report_path) if report_path.is_file() else None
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
        from ..network import MLP
        from ..train import network_metadata

        meta = network_metadata(self.problem, self.train_spec(kind), res, horizon=self.s.horizon, tail=self.s.tail,
                                gamma=self.s.gamma, data_hash=self.data["content_hash"],
                                data_command=self.data.get("command"), train_command=self.command, seeds=self.s.seeds,
                                keep=self.s.keep, reproduce_key=key)
        net = MLP([np.asarray(w) for w in res["weights"]], [np.asarray(b) for b in res["biases"]],
                  *(np.asarray(a) for a in res["scaling"]), jsonable(meta))
        net.save(path)
        return net.metadata

    def phase_train(self) -> None:
        from ..network import load_network
        from ..train import init_worker, rank_key, seed_job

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
                    say(self.progress, f"train {kind}: reusing {report_path} (same data hash, problem and training settings)")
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
                    def done(i, res, kind=kind, todo=todo, tdir=tdir, key=key, seeds_meta=seeds_meta):
                        seed = todo[i]
                        seeds_meta[seed] = self._save_seed(kind, res, tdir / f"{self._base(kind)}_seed{seed}.npz", key)

                    if todo:
                        say(self.progress, f"train {kind}: {len(todo)} of {self.s.seeds} seeds to train "
                                            f"({self.s.epochs} epochs, {self.s.samples} samples) on {self.runner.description}")
                    self.run(seed_job, [(self.train_spec(kind), seed) for seed in todo], done, f"train {kind}",
                             initializer=init_worker, initargs=(self.data["path"],))
                    self.cache.count("train", "seed-computed", len(todo))
                    order = sorted(seeds_meta, key=lambda s: (rank_key(seeds_meta[s]["closed_loop"]), s))
                    kept_seeds = order[:self.s.keep]
                    kept = [f"{self._base(kind)}_seed{s}.npz" for s in kept_seeds]
                    seeds = [{"seed": s, "kept": s in kept_seeds, **seeds_meta[s]["metrics"],
                              "closed_loop": seeds_meta[s]["closed_loop"],
                              "train_seconds": seeds_meta[s]["training"]["seconds"]} for s in sorted(seeds_meta)]
                    status, source = ("computed" if todo else "cached"), None
                    write_json(tdir / f"{self._base(kind)}_train.json",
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
            say(self.progress, f"train {kind}: {status}; kept seeds {[k['seed'] for k in kept_info]}")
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
            bkey = digest({"controller": cfg["controller"], "horizon": cfg["horizon"], "tail": cfg["tail"],
                            "problem": self.problem.digest(), "network": None if net is None else net["digest"]})
            bdir = self.cache.dir / "builds" / f"{cfg['controller']}-{bkey}"
            jobs.append((cfg["controller"], cfg["horizon"], cfg["tail"], self.s.problem, None if net is None else net["file"], str(bdir)))
            ids.append(self.config_id(cfg))

        def done(i, res):
            self.builds[ids[i]] = res
            self.cache.count("build", "cached" if res["skipped"] else "computed")

        say(self.progress, f"build: {len(jobs)} C controllers (skipped when the input hash is unchanged)")
        self.run(build_job, jobs, done, "build C controllers")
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
        from ..ocp import DEFAULT_IPOPT_OPTIONS
        from ..simulate import SUMMARY_FORMAT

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
                                            "order": order, "steps": self.s.steps, "ipopt": DEFAULT_IPOPT_OPTIONS,
                                            "summary": SUMMARY_FORMAT})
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

        say(self.progress, f"closed loops: {len(jobs)} of {len(jobs) + len(records)} tasks to run on {self.runner.description}")
        self.run(closed_loops_job, jobs, done, "closed loops")
        self.closed = [records[i] for i in sorted(records)]
        self.phase_info["closed"] = {"status": "done", "seconds": time.perf_counter() - t0, "tasks": len(records),
                                     "run_now": len(jobs), "concurrent_workers": self.runner.workers}

    # ---------------------------------------------------------------- sweep
    def phase_sweep(self) -> None:
        from ..ocp import DEFAULT_IPOPT_OPTIONS
        from ..simulate import SUMMARY_FORMAT

        t0 = time.perf_counter()
        records: dict[int, dict] = {}
        jobs, metas = [], []
        for i, n in enumerate(self.s.sweep):
            key = self.cache.key("sweep", {"problem": self.problem.digest(), "horizon": n, "steps": self.s.steps,
                                           "ipopt": DEFAULT_IPOPT_OPTIONS, "summary": SUMMARY_FORMAT})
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

        say(self.progress, f"horizon sweep: {len(jobs)} of {len(self.s.sweep)} baseline closed loops to run")
        self.run(sweep_job, jobs, done, "horizon sweep")
        self.sweep = [records[i] for i in sorted(records)]
        self.phase_info["sweep"] = {"status": "done", "seconds": time.perf_counter() - t0, "points": len(records),
                                    "run_now": len(jobs)}
