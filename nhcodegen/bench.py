"""``nhcodegen bench``: the performance figures in one invocation.

Each compared pair of controllers runs its closed loops interleaved step by step (each on
its own plant), so machine noise hits both alike; every ratio is the median of per-step
ratios over the steps both controllers ran. Offline figures (datagen, training, build)
are measured by running the real code; at reduced sizes they are projected linearly to
the paper's sizes and labelled as projections (``--full`` runs the paper sizes).
"""

from __future__ import annotations

import contextlib
import gc
import json
import os
import resource
import shutil
import subprocess
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from . import machine
from .options import defaults as option_defaults
from .bind import CController, main_program
from .build import build, check_output_path
from .codegen import BuildSettings
from .controllers import PythonMPC
from .ocp import OCP, OCPSpec
from .errors import NhError
from .problem import load_problem
from .simulate import solve_time_stats
from .variants import DEFAULT as DEFAULT_CONTROLLER

PAPER_SAMPLES, PAPER_EPOCHS = 30000, 2500


def interleaved(problem, controllers: dict[str, Any], steps: int) -> dict[str, dict[str, Any]]:
    """Closed loops stepped round-robin (rotating who goes first); per-step times kept
    (at the nominal parameters of a problem with run-time parameters)."""
    plant = problem.plant()
    names = list(controllers)
    state = {n: problem.x_init.copy() for n in names}
    times = {n: [] for n in names}
    fn_times = {n: [] for n in names}  # ms inside the generated functions (C controllers)
    iters = {n: [] for n in names}
    cost = {n: 0.0 for n in names}
    alive = {n: True for n in names}
    for c in controllers.values():
        c.reset()
    for t in range(steps):
        order = names[t % len(names):] + names[:t % len(names)]
        for n in order:
            if not alive[n]:
                continue
            x = state[n]
            u, info = controllers[n](x)
            times[n].append(info.solve_time * 1e3)
            if hasattr(controllers[n], "callback_time"):
                fn_times[n].append(controllers[n].callback_time() * 1e3)
            iters[n].append(info.iterations)
            if not info.success:
                alive[n] = False
                continue
            cost[n] += problem.stage_cost(x, u)
            state[n] = plant(x, u)
    return {n: {"ms": np.array(times[n]), "fn_ms": np.array(fn_times[n]), "iterations": int(np.sum(iters[n])),
                "iters": np.array(iters[n]), "cost": cost[n], "feasible": alive[n], "steps": len(times[n])} for n in names}


def shadowed(problem, controllers: dict[str, Any], leader: str, steps: int) -> dict[str, dict[str, np.ndarray]]:
    """The closed loop of ``controllers[leader]``, every other controller solving at the leader's
    state at each step too (who goes first rotating): different NLPs timed at the same states."""
    plant = problem.plant()
    names = list(controllers)
    rec = {n: {"ms": [], "iters": [], "ok": []} for n in names}
    for c in controllers.values():
        c.reset()
    x = problem.x_init.copy()
    for t in range(steps):
        u_leader = None
        for n in names[t % len(names):] + names[:t % len(names)]:
            u, info = controllers[n](x)
            rec[n]["ms"].append(info.solve_time * 1e3)
            rec[n]["iters"].append(info.iterations)
            rec[n]["ok"].append(info.success)
            if n == leader:
                u_leader, leader_ok = u, info.success
        if not leader_ok:
            break
        x = plant(x, u_leader)
    return {n: {k: np.array(v) for k, v in r.items()} for n, r in rec.items()}


def network_ceiling(runs: dict[str, dict[str, np.ndarray]], nh: str, baseline: str, free: str) -> dict[str, Any]:
    """Per IPOPT iteration, the medians of the solves after the first that succeeded, at the nh's
    states: the nh, the baseline, and ``free`` (the short controller: the nh's M stages, variables
    and rows without the network), so baseline / free is what any network could reach per iteration."""
    per = {}
    for n in (nh, baseline, free):
        r = runs[n]
        ok = r["ok"][1:]
        per[n] = float(np.median(r["ms"][1:][ok] / np.maximum(r["iters"][1:][ok], 1))) if ok.any() else float("nan")
    return {"steps": int(len(runs[nh]["ms"])), "per_iteration_ms": per,
            "baseline_over_nh": per[baseline] / per[nh], "baseline_over_free": per[baseline] / per[free],
            "network_terms_per_iteration_ms": per[nh] - per[free]}


def ipopt_floor(run: dict[str, Any]) -> dict[str, Any]:
    """What a C solve costs with the generated functions at zero cost: per step, the solve
    time minus the time inside the NLP callbacks (same adapter, same iterations, same run).
    Also the per-iteration split, so the share the generated code can still win is visible."""
    ms, fn = run["ms"], run["fn_ms"]
    it = np.maximum(run["iters"], 1)
    return {"floor_ms": solve_time_stats(ms - fn), "functions_ms": solve_time_stats(fn), "function_share": float(np.sum(fn) / np.sum(ms)),
            "floor_per_iteration_ms": float(np.median((ms - fn)[1:] / it[1:])) if ms.size > 1 else float("nan"),
            "functions_per_iteration_ms": float(np.median(fn[1:] / it[1:])) if ms.size > 1 else float("nan")}


def by_iterations(run: dict[str, Any]) -> dict[str, dict[str, float]]:
    """Median solve time of the steps after the first by their IPOPT iteration count: what one
    solve costs at equal iterations, so a ratio can be split into iterations and cost per solve."""
    ms, it = run["ms"][1:], run["iters"][1:]
    return {str(k): {"steps": int((it == k).sum()), "median_ms": float(np.median(ms[it == k]))} for k in np.unique(it)}


def _ratio(slow: np.ndarray, fast: np.ndarray) -> float:
    k = min(len(slow), len(fast))
    return float(np.median(slow[:k] / fast[:k])) if k else float("nan")


def scaling_horizons(problem, models: dict[int, str]) -> dict[int, int]:
    """M of each --scaling network (its metadata's), every one checked against its N before
    anything is built or run."""
    from .network import load_network

    horizons = {}
    for N, model in sorted(models.items()):
        meta = load_network(model, kind="state", n_in=problem.nx + problem.n_p).metadata
        M, tail = meta.get("horizon"), meta.get("tail")
        if not isinstance(M, int) or not isinstance(tail, int) or M + tail != N:
            raise NhError(f"--scaling {N}={model}: the network is for M = {M}, tail {tail}, not a full horizon of N = {N}")
        horizons[N] = M
    return horizons


def horizon_scaling(problem_ref: str, models: dict[int, str], out_dir: Path, steps: int) -> list[dict[str, Any]]:
    """C baseline N against C NH (M, N - M), each N with its own network (M and N - M are the
    network's, as its metadata records them), one interleaved pair per N."""
    problem = load_problem(problem_ref)
    horizons = scaling_horizons(problem, models)
    rows = []
    for N, model in sorted(models.items()):
        M = horizons[N]
        nh_dir, base_dir = out_dir / f"scaling_nh_{M}_{N - M}", out_dir / f"scaling_baseline_{N}"
        build(BuildSettings("nh", M, N - M, problem_ref, model), nh_dir)
        build(BuildSettings("baseline", N, 0, problem_ref, None), base_dir)
        with CController(base_dir) as base, CController(nh_dir) as nh:
            runs = interleaved(problem, {"c_baseline": base, "c_nh": nh}, steps)
        row = {"N": N, "M": M, "model": model, "ratio": _ratio(runs["c_baseline"]["ms"], runs["c_nh"]["ms"])}
        for n, r in runs.items():
            row[n] = {"median_ms": float(np.median(r["ms"])), "iterations": r["iterations"], "cost": r["cost"],
                      "feasible": r["feasible"], "floor_median_ms": ipopt_floor(r)["floor_ms"]["median"],
                      "max_after_first_ms": solve_time_stats(r["ms"])["max_after_first"]}
        rows.append(row)
    return rows


def format_scaling(rows: list[dict[str, Any]], steps: int) -> list[str]:
    """The horizon-scaling table: medians over the closed loop, IPOPT floor in brackets."""
    lines = [f"horizon scaling ({steps} steps, each N its own network; C medians in ms, IPOPT floor in brackets):",
             f"  {'N':>4}{'M':>4}{'baseline':>18}{'nh':>18}{'iters b/nh':>13}{'baseline/nh':>13}{'J baseline':>12}{'J nh':>11}"]
    for row in rows:
        b, n = row["c_baseline"], row["c_nh"]
        lines.append(f"  {row['N']:>4}{row['M']:>4}{b['median_ms']:>9.3f} ({b['floor_median_ms']:.3f})"
                     f"{n['median_ms']:>9.3f} ({n['floor_median_ms']:.3f}){b['iterations']:>7}/{n['iterations']:<5}"
                     f"{row['ratio']:>12.2f}x{b['cost']:>12.4f}{n['cost']:>11.4f}"
                     + ("" if b["feasible"] and n["feasible"] else "  (infeasible)"))
    return lines


# the builds whose instructions `bench --instructions` counts, and the ratios it forms (baseline over nh)
# the default controller beside the paper's nh, when it is another variant (nh-soft: the same
# problem with the tail bounds as a penalty, so its cost per solve is the figure a user gets)
DEFAULT_KEY = None if DEFAULT_CONTROLLER == "nh" else "c_" + DEFAULT_CONTROLLER.replace("-", "_")
INSTRUCTION_PAIRS = (("c_baseline", "c_nh"), ("c_baseline", DEFAULT_KEY), ("c_baseline_rti", "c_nh_rti"),
                     ("c_baseline_sqp", "c_nh_sqp"))


def _callgrind_instructions(main: Path, steps: int) -> int:
    """Instructions (callgrind's Ir) of ``main STEPS``: the build's own closed loop from x_init."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "callgrind.out"
        proc = subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", str(main), str(steps)],
                              capture_output=True, text=True)
        if proc.returncode != 0 or not out.is_file():
            raise NhError(f"bench --instructions: valgrind on {main} failed: {proc.stderr.strip().splitlines()[-1:]}")
        for line in out.read_text().splitlines():
            if line.startswith("summary:"):
                return int(line.split()[1])
    raise NhError(f"bench --instructions: no instruction count in valgrind's output for {main}")


def check_instructions(steps: int) -> None:
    """Refuse ``bench --instructions`` before any build when it cannot count."""
    if shutil.which("valgrind") is None:
        raise NhError("bench --instructions: valgrind not found; install it (apt-get install valgrind, or scripts/setup.sh)")
    if steps < 2:
        raise NhError(f"bench --instructions: --steps {steps}: needs at least 2 (a warm solve after the first)")


def instruction_counts(builds: dict[str, Path], steps: int) -> dict[str, Any]:
    """Instructions per warm solve of each build's closed loop (its main_NAME: the problem's plant
    from x_init), (Ir(STEPS) - Ir(1)) / (STEPS - 1) under valgrind's callgrind: the cold first
    solve and the program's set-up cancel, and the count is the same on any load. Two at a time."""
    check_instructions(steps)
    mains = {name: main_program(d) for name, d in builds.items()}
    jobs = [(name, n) for name in mains for n in (1, steps)]
    with ThreadPoolExecutor(max_workers=2) as pool:  # valgrind runs one core per process
        counts = dict(zip(jobs, pool.map(lambda job: _callgrind_instructions(mains[job[0]], job[1]), jobs)))
    per_solve = {name: (counts[(name, steps)] - counts[(name, 1)]) / (steps - 1) for name in mains}
    return {"steps": steps, "per_warm_solve": per_solve,
            "ratios": {f"{slow}_over_{fast}": per_solve[slow] / per_solve[fast]
                       for slow, fast in INSTRUCTION_PAIRS if slow in per_solve and fast in per_solve}}


def bench(out_dir: str | Path = "build/bench", steps: int = 250, full: bool = False, progress: bool = True,
          datagen_samples: int = 1000, train_epochs: int = 50, problem_ref: str = "pendulum",
          model: str | None = None, scaling: dict[int, str] | None = None, instructions: bool = False) -> dict[str, Any]:
    """The figures for any problem: NH (M, N - M) with its shipped or given network against the
    baseline N, both the problem's own horizons."""
    out_dir = Path(out_dir).absolute()
    check_output_path(out_dir)  # the builds go beneath it: refused now, not after the first build
    problem = load_problem(problem_ref)
    if scaling:  # a wrong --scaling network is refused now, not after the closed loops
        scaling_horizons(problem, scaling)
    if instructions:
        check_instructions(steps)
    N, M = problem.horizon, problem.short_horizon
    say = (lambda msg: print(f"bench: {msg}", flush=True)) if progress else (lambda msg: None)
    result: dict[str, Any] = {"machine": machine.describe(), "steps": steps, "problem": problem.name,
                              "horizons": {"N": N, "M": M}, "model": model}

    nh_settings = BuildSettings("nh", M, N - M, problem_ref, model)
    say(f"build from scratch: nh ({M}, {N - M})")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        build(nh_settings, Path(tmp) / "nh", force=True)
        result["build_from_scratch_s"] = time.perf_counter() - t0
    nh_dir, base_dir = out_dir / f"{problem.name}_nh_{M}_{N - M}", out_dir / f"{problem.name}_baseline_{N}"
    build(nh_settings, nh_dir)
    build(BuildSettings("baseline", N, 0, problem_ref, None), base_dir)
    short_dir = out_dir / f"{problem.name}_short_{M}"
    build(BuildSettings("short", M, 0, problem_ref, None), short_dir)
    default_dirs = {}
    if DEFAULT_KEY:
        default_dirs[DEFAULT_KEY] = out_dir / f"{problem.name}_{DEFAULT_CONTROLLER}_{M}_{N - M}"
        build(BuildSettings(DEFAULT_CONTROLLER, M, N - M, problem_ref, model), default_dirs[DEFAULT_KEY])
    # the pure-C SQP / RTI controllers of the same problems (nhcodegen/sqp.py)
    sqp_dirs = {f"{kind}_{solver}": out_dir / f"{problem.name}_{kind}_{solver}"
                for kind in ("nh", "baseline") for solver in ("rti", "sqp")}
    for key, d in sqp_dirs.items():
        kind, solver = key.split("_")
        build(BuildSettings(kind, M if kind == "nh" else N, N - M if kind == "nh" else 0, problem_ref,
                            model if kind == "nh" else None, solver=solver), d)

    say(f"closed loops, interleaved in pairs ({steps} steps)")
    # name -> (build, options on top of the controller's runtime defaults). "primal": the
    # primal-only warm start (the defaults warm-start the duals too); "mumps": IPOPT's MUMPS
    # instead of nhcodegen's KKT solver (MUMPS + primal: the controller before both, in the same run).
    variants = {
        "c_nh": (nh_dir, {}), "c_nh_primal": (nh_dir, {"warm_start": 0}),
        "c_nh_mumps": (nh_dir, {"linear_solver_mumps": 1}),
        "c_nh_mumps_primal": (nh_dir, {"linear_solver_mumps": 1, "warm_start": 0}),
        "c_baseline": (base_dir, {}), "c_baseline_primal": (base_dir, {"warm_start": 0}),
        "c_baseline_mumps": (base_dir, {"linear_solver_mumps": 1}),
        # a control-grade tolerance (not the default): compared with the Python baseline at the same tol
        "c_nh_tol6": (nh_dir, {"tol": 1e-6}),
        # the tail-bound rows in every solve (lazy_tail_rows 0: before the lazy tail bounds)
        "c_nh_rows": (nh_dir, {"lazy_tail_rows": 0}),
        # the nh's NLP without its network, solved at the nh's states only (network_ceiling)
        "c_short": (short_dir, {}),
        **{f"c_{key}": (d, {}) for key, d in sqp_dirs.items()},
        **{key: (d, {}) for key, d in default_dirs.items()},
    }
    # Each comparison runs as its own interleaved pair: a pair shares the machine's noise, and
    # no third controller evicts the pair's code and data from the caches between its steps (in
    # firmware a controller runs alone; 8 controllers interleaved made every C solve ~50 % slower).
    # A controller's figures come from the first pair it is in.
    pairs = [("c_baseline", "c_nh"), ("python_baseline", "c_nh"), ("c_nh_mumps_primal", "c_nh"),  # the targets; before/after
             ("c_nh_primal", "c_nh"), ("c_nh_mumps", "c_nh"), ("c_baseline_primal", "c_nh_primal"),
             ("c_baseline_mumps", "c_baseline"), ("python_baseline_tol6", "c_nh_tol6"), ("c_nh_rows", "c_nh"),
             *(pair for key in default_dirs for pair in (("c_baseline", key), (key, "c_nh"))),
             # the SQP / RTI controllers: against IPOPT, and RTI nh against RTI baseline
             ("c_nh", "c_nh_rti"), ("c_nh", "c_nh_sqp"), ("c_baseline_rti", "c_nh_rti"), ("c_baseline_sqp", "c_nh_sqp")]
    controllers: dict[str, Any] = {}
    result["closed_loops"], result["ratios"] = {}, {}
    try:
        for name, (build_dir, options) in variants.items():
            controllers[name] = CController(build_dir)
            for k, v in options.items():
                c = controllers[name]
                if c.set_option(k, v) != 0:
                    raise RuntimeError(f"option {k} rejected")
        controllers["python_baseline"] = PythonMPC(OCP(problem, OCPSpec("baseline", N)))
        controllers["python_baseline_tol6"] = PythonMPC(OCP(problem, OCPSpec("baseline", N), ipopt_options={"tol": 1e-6}))
        result["ipopt_floor"] = {}
        for slow, fast in pairs:
            runs = interleaved(problem, {slow: controllers[slow], fast: controllers[fast]}, steps)
            for n in ("c_nh", "c_baseline"):
                if n in runs and n not in result["ipopt_floor"]:
                    result["ipopt_floor"][n] = {**ipopt_floor(runs[n]), "by_iterations": by_iterations(runs[n])}
            for n, r in runs.items():
                result["closed_loops"].setdefault(n, {"solve_ms": solve_time_stats(r["ms"]), "iterations": r["iterations"],
                                                      "cost": r["cost"], "feasible": r["feasible"], "steps": r["steps"],
                                                      "measured_against": fast if n == slow else slow})
            result["ratios"][f"{slow}_over_{fast}"] = _ratio(runs[slow]["ms"], runs[fast]["ms"])
        trio = {n: controllers[n] for n in ("c_nh", "c_baseline", "c_short")}
        result["network_ceiling"] = network_ceiling(shadowed(problem, trio, "c_nh", steps), "c_nh", "c_baseline", "c_short")
    finally:
        for c in controllers.values():
            if isinstance(c, CController):
                c.close()
    result["runtime_defaults"] = option_defaults(tail_rows=True)
    if instructions:
        say(f"instructions per warm solve (valgrind callgrind, {steps} steps)")
        result["instructions"] = instruction_counts(
            {"c_nh": nh_dir, "c_baseline": base_dir, **default_dirs, **{f"c_{key}": d for key, d in sqp_dirs.items()}},
            steps)
    if scaling:
        say(f"horizon scaling: N = {', '.join(map(str, sorted(scaling)))}")
        result["horizon_scaling"] = horizon_scaling(problem_ref, scaling, out_dir, steps)

    say("datagen throughput")
    from .dataset import DataSpec, build_c_engine, generate

    n_gen = PAPER_SAMPLES if full else datagen_samples
    with tempfile.TemporaryDirectory() as tmp:
        val = n_gen // 6
        spec = DataSpec(problem_ref, M, N - M, 0.25, n_gen - val, val, 0)
        result["datagen"] = {}
        for engine in ("c", "python"):  # the C engine's Phi_gamma build is timed separately
            build_s = 0.0
            if engine == "c":
                t0 = time.perf_counter()
                build_c_engine(spec, problem)
                build_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            generate(spec, Path(tmp) / f"d_{engine}.npz", progress=False, engine=engine)
            gen_s = time.perf_counter() - t0
            result["datagen"][engine] = {"samples": n_gen, "seconds": gen_s, "samples_per_s": n_gen / gen_s,
                                         "build_seconds": build_s, "paper_size_seconds": gen_s * PAPER_SAMPLES / n_gen,
                                         "projected": not full}
            if full:
                break  # the Python engine at paper size takes several minutes; measured at small sizes only

        say("training throughput (one paper-size state network)")
        from .dataset import load_dataset
        from .train import TrainSpec, features_labels, fit

        data = load_dataset(Path(tmp) / "d_c.npz")
        x, y = features_labels(problem, data, "state", "train")
        reps = -(-25000 // len(x))
        x, y = np.tile(x, (reps, 1))[:25000], np.tile(y, (reps, 1))[:25000]  # paper-size batch workload
        epochs = PAPER_EPOCHS if full else train_epochs
        fit(x[:64], y[:64], TrainSpec("state", epochs=1), seed=0)  # torch's one-off start-up is not training time
        t0 = time.perf_counter()
        fit(x, y, TrainSpec("state", epochs=epochs), seed=0)
        tr_s = time.perf_counter() - t0
        result["training"] = {"samples": 25000, "epochs": epochs, "seconds": tr_s, "paper_size_seconds": tr_s * PAPER_EPOCHS / epochs,
                              "projected": not full, "threads": 1}
    return result


def _ms(value: float | None) -> str:
    """A figure of the table; a loop that stopped at its first solve has no largest solve after it."""
    return f"{'-':>9}" if value is None else f"{value:>9.3f}"


def format_table(r: dict[str, Any]) -> str:
    m = r["machine"]
    h = r["horizons"]
    lines = [f"machine: {m['cpu']}, {m['cores']} cores; IPOPT {m['ipopt']}; BLAS {m['blas']}",
             f"problem {r['problem']}: nh ({h['M']}, {h['N'] - h['M']}) against baseline N = {h['N']}", "",
             f"{'closed loop (' + str(r['steps']) + ' steps, ms)':<24}{'median':>9}{'p95':>9}{'p99':>9}{'max':>9}{'max>0':>9}"
             f"{'iters':>7}{'J':>11}  feasible"]
    for name, c in r["closed_loops"].items():
        s = c["solve_ms"]
        lines.append(f"{name:<24}" + "".join(_ms(s[k]) for k in ("median", "p95", "p99", "max", "max_after_first"))
                     + f"{c['iterations']:>7}{c['cost']:>11.4f}  {c['feasible']}")
    for name, f in r.get("ipopt_floor", {}).items():
        s = f["floor_ms"]
        lines.append(f"{'IPOPT floor of ' + name:<24}" + "".join(_ms(s[k]) for k in ("median", "p95", "p99", "max", "max_after_first"))
                     + f"   functions {100 * f['function_share']:.0f} % of the time; per iteration "
                     f"IPOPT {f['floor_per_iteration_ms']:.3f} + functions {f['functions_per_iteration_ms']:.3f} ms")
    for name, f in r.get("ipopt_floor", {}).items():
        if f.get("by_iterations"):
            lines.append(f"{'by iterations ' + name:<24}" + ", ".join(
                f"{k}: {v['median_ms']:.3f} ms ({v['steps']})" for k, v in sorted(f["by_iterations"].items(), key=lambda kv: int(kv[0]))[:6]))
    lines.append("(max>0: the largest solve after the cold first one; IPOPT floor: the solve time minus the time in the "
                 "generated functions, i.e. the solve with free functions; by iterations: the median solve of the steps after the "
                 "first with that many IPOPT iterations (how many steps))")
    if r.get("network_ceiling"):
        c = r["network_ceiling"]
        per = c["per_iteration_ms"]
        lines.append(f"network at zero cost (c_short, the nh's {h['M']} stages without the network, and c_baseline, both solved at "
                     f"c_nh's states, {c['steps']} steps): per IPOPT iteration c_baseline / c_nh {c['baseline_over_nh']:.2f}x, "
                     f"c_baseline / c_short {c['baseline_over_free']:.2f}x (what any network could reach at equal iterations); "
                     f"the network's terms {c['network_terms_per_iteration_ms']:.3f} of c_nh's {per['c_nh']:.3f} ms per iteration")
    lines += ["", "ratios (median of per-step ratios, same run):"]
    lines += [f"  {k:<38}{v:>7.2f}x" for k, v in r["ratios"].items()]
    if r.get("instructions"):
        ins = r["instructions"]
        lines += ["", f"instructions per warm solve (valgrind callgrind of main_NAME {ins['steps']}; load-independent):",
                  "  " + ", ".join(f"{k} {v / 1e6:.3f} M" for k, v in ins["per_warm_solve"].items())]
        lines += [f"  {k:<38}{v:>7.2f}x" for k, v in ins["ratios"].items()]
    if r.get("horizon_scaling"):
        lines += ["", *format_scaling(r["horizon_scaling"], r["steps"])]
    verdict = nh_verdict(r)
    if verdict:
        lines.append(verdict)
    t = r["training"]
    lines.append("")
    for engine, d in r["datagen"].items():
        built = f" (+ {d['build_seconds']:.1f} s to build Phi_gamma)" if engine == "c" else ""
        lines.append(f"datagen {engine:<7}{d['samples']} samples in {d['seconds']:.1f} s ({d['samples_per_s']:.1f}/s){built}; "
                     f"30 000 samples: {d['paper_size_seconds']:.0f} s{' (projected)' if d['projected'] else ''}")
    lines += [
              f"training     {t['epochs']} epochs x 25 000 samples in {t['seconds']:.1f} s; 2 500 epochs: "
              f"{t['paper_size_seconds']:.0f} s{' (projected)' if t['projected'] else ''}",
              f"build        nh ({h['M']}, {h['N'] - h['M']}) from scratch in {r['build_from_scratch_s']:.1f} s"]
    return "\n".join(lines)


def nh_verdict(r: dict[str, Any]) -> str:
    """One line when the NH controller is slower than the baseline of its problem, with why."""
    ratio = r["ratios"].get("c_baseline_over_c_nh", float("nan"))
    floor = r.get("ipopt_floor", {})
    if not (ratio < 1.0) or set(floor) != {"c_nh", "c_baseline"}:
        return ""
    loops = r["closed_loops"]
    nh, base = floor["c_nh"], floor["c_baseline"]
    same = sorted(set(nh.get("by_iterations", {})) & set(base.get("by_iterations", {})), key=int)
    equal = "; at equal iterations (median ms): " + ", ".join(
        f"{k}: baseline {base['by_iterations'][k]['median_ms']:.3f} vs nh {nh['by_iterations'][k]['median_ms']:.3f}"
        for k in same[:3]) if same else ""
    return (f"NH is slower than the baseline here ({ratio:.2f}x): IPOPT iterations {loops['c_nh']['iterations']} vs "
            f"{loops['c_baseline']['iterations']}; per iteration IPOPT {nh['floor_per_iteration_ms']:.3f} vs "
            f"{base['floor_per_iteration_ms']:.3f} ms, functions {nh['functions_per_iteration_ms']:.3f} vs "
            f"{base['functions_per_iteration_ms']:.3f} ms{equal}")


def write(result: dict[str, Any], path: Path) -> None:
    path.write_text(json.dumps(result, indent=2, sort_keys=True) + "\n")


def time_limit_study(out_dir: str | Path, time_limit: float, starts: int, seed: int = 0, problem_ref: str = "pendulum",
                     model: str | None = None, controller: str = "nh", clock: str = "wall",
                     progress: bool = True) -> dict[str, Any]:
    """How late a time limit can act: ``starts`` solves from random states of the box (many
    infeasible, some through the restoration phase), the handle reset every 50 as after a fault,
    each limited to ``time_limit`` seconds of wall-clock (``clock="wall"``: max_wall_time) or
    CPU time (``"cpu"``: max_cpu_time, which another process cannot advance, so a loaded machine
    shows what a quiet one would). Per solve the return time, its thread CPU time (wall minus CPU:
    time the process was not running), the longest stretch between two time checks
    (``time_check_gap``; under max_wall_time, return <= time_limit + 2 gaps) and whether the
    thread was switched out during it. After each solve a fixed unit of work (about 0.2 ms) is
    timed on the wall clock: on a virtual machine the host can hold the thread without a context
    switch the guest sees, and that unit shows how long (the "machine stall" figures)."""
    if clock not in ("wall", "cpu"):
        raise NhError(f"clock {clock!r}: choose wall or cpu", args_named=("clock",))
    if not (time_limit > 0 and np.isfinite(time_limit)):
        raise NhError(f"time_limit {time_limit}: must be a positive number of seconds", args_named=("time_limit",))
    if starts < 1:
        raise NhError(f"starts {starts}: must be at least 1", args_named=("starts",))
    out_dir = Path(out_dir).absolute()
    check_output_path(out_dir)
    problem = load_problem(problem_ref)
    N, M = problem.horizon, problem.short_horizon
    horizon, tail = (M, N - M) if controller != "baseline" else (N, 0)
    build_dir = out_dir / f"{problem.name}_{controller}_{horizon}_{tail}"
    build(BuildSettings(controller, horizon, tail, problem_ref, model if tail else None), build_dir)
    rng = np.random.default_rng(seed)
    wall, cpu, gap, statuses = np.empty(starts), np.empty(starts), np.empty(starts), {}
    switched, probe, probe_switched = np.zeros(starts, dtype=bool), np.empty(starts), np.zeros(starts, dtype=bool)
    report_every = max(1, starts // 20)
    # Python's cyclic collector would add its pauses to the CPU time measured around a solve
    gc.collect()
    gc.disable()
    with contextlib.ExitStack() as stack:
        stack.callback(gc.enable)
        c = stack.enter_context(CController(build_dir))
        if c.set_option(f"max_{clock}_time", time_limit) != 0:
            raise NhError(f"time_limit {time_limit}: the controller refused it", args_named=("time_limit",))
        for i in range(starts):
            if i % 50 == 0:
                c.reset()
            x = rng.uniform(problem.x_lb, problem.x_ub)
            before = thread_context_switches()
            t_cpu = time.thread_time()
            _, info = c(x)
            cpu[i] = time.thread_time() - t_cpu
            after = thread_context_switches()
            wall[i], gap[i], switched[i] = info.solve_time, c.time_check_gap(), after != before
            t_probe = time.perf_counter()
            sum(range(PROBE_LENGTH))
            probe[i] = time.perf_counter() - t_probe
            probe_switched[i] = thread_context_switches() != after
            statuses[info.status] = statuses.get(info.status, 0) + 1
            if progress and (i + 1) % report_every == 0:
                print(f"bench: time limit {i + 1}/{starts}", flush=True)
    late = wall - time_limit
    worst = int(np.argmax(late))
    return {"machine": machine.describe(), "load_average": os.getloadavg()[0], "problem": problem.name, "controller": controller,
            "horizon": horizon, "tail": tail, "clock": clock,
            "limit_ms": time_limit * 1e3, "starts": starts, "seed": seed, "statuses": statuses,
            "return_ms": {"max": float(wall.max() * 1e3), "p99_9": float(np.percentile(wall, 99.9) * 1e3)},
            "cpu_ms": {"max": float(cpu.max() * 1e3), "p99_9": float(np.percentile(cpu, 99.9) * 1e3)},
            "worst_overrun_ms": float(late[worst] * 1e3), "gap_at_worst_ms": float(gap[worst] * 1e3),
            "preempted_at_worst_ms": float((wall[worst] - cpu[worst]) * 1e3),
            "worst_cpu_overrun_ms": float((cpu - time_limit).max() * 1e3),
            "gap_ms": {"median": float(np.median(gap) * 1e3), "p99_9": float(np.percentile(gap, 99.9) * 1e3), "max": float(gap.max() * 1e3)},
            "past_limit": int((late > 0).sum()), "within_bound": int((wall <= time_limit + 2 * gap + 1e-9).sum()),
            "switched_out": int(switched.sum()), "unswitched": _unswitched(late[~switched], gap[~switched], wall[~switched]),
            "machine_stall": _stalls(probe[~probe_switched])}


PROBE_LENGTH = 20000  # sum(range(n)) runs in C: a fixed unit of work of about 0.2 ms


def thread_context_switches() -> int:
    """Voluntary plus involuntary context switches of the calling thread so far."""
    usage = resource.getrusage(resource.RUSAGE_THREAD)
    return usage.ru_nvcsw + usage.ru_nivcsw


def _unswitched(late: np.ndarray, gap: np.ndarray, wall: np.ndarray) -> dict[str, Any]:
    """The solves that kept the processor, as far as the guest's scheduler knows; how often they
    ran more than 1 ms past the limit, per second of solving, compares with the machine stalls
    of the unit of work per second of it."""
    if late.size == 0:
        return {"solves": 0}
    worst = int(np.argmax(late))
    return {"solves": int(late.size), "worst_overrun_ms": float(late[worst] * 1e3), "gap_at_worst_ms": float(gap[worst] * 1e3),
            "overrun_p99_9_ms": float(np.percentile(late, 99.9) * 1e3), "over_1ms": int((late > 1e-3).sum()),
            "solves_seconds": float(wall.sum()),
            "gap_p99_9_ms": float(np.percentile(gap, 99.9) * 1e3), "gap_max_ms": float(gap.max() * 1e3)}


def _stalls(probe: np.ndarray) -> dict[str, Any]:
    """How much longer (wall clock) than its fastest run the fixed unit of work took, over the
    units that ran without a context switch."""
    if probe.size == 0:
        return {"units": 0}
    excess = probe - probe.min()
    return {"units": int(probe.size), "unit_min_us": float(probe.min() * 1e6), "excess_max_ms": float(excess.max() * 1e3),
            "excess_p99_9_ms": float(np.percentile(excess, 99.9) * 1e3), "over_1ms": int((excess > 1e-3).sum()),
            "units_seconds": float(probe.sum())}


def format_time_limit(r: dict[str, Any]) -> str:
    m = r["machine"]
    return "\n".join([
        f"# max_{r['clock']}_time {r['limit_ms']:g} ms: {r['problem']} {r['controller']} ({r['horizon']}, {r['tail']}), {r['starts']} random states "
        f"of the box (seed {r['seed']}); {m['cpu']}, load average {r['load_average']:.1f}",
        f"statuses: {', '.join(f'{k} {v}' for k, v in sorted(r['statuses'].items()))}",
        f"return: max {r['return_ms']['max']:.2f} ms, p99.9 {r['return_ms']['p99_9']:.2f} ms; thread CPU: max {r['cpu_ms']['max']:.2f} ms, "
        f"p99.9 {r['cpu_ms']['p99_9']:.2f} ms",
        f"worst overrun {r['worst_overrun_ms']:.2f} ms (its gap {r['gap_at_worst_ms']:.2f} ms, not running {r['preempted_at_worst_ms']:.2f} ms); "
        f"worst CPU-time overrun {r['worst_cpu_overrun_ms']:.2f} ms",
        f"time-check gap: median {r['gap_ms']['median']:.3f} ms, p99.9 {r['gap_ms']['p99_9']:.3f} ms, max {r['gap_ms']['max']:.3f} ms",
        f"past the limit: {r['past_limit']}; within limit + 2 gaps: {r['within_bound']} of {r['starts']}"
        + (" (the bound of max_wall_time)" if r["clock"] == "cpu" else ""),
        _format_unswitched(r),
        _format_stalls(r["machine_stall"]),
    ])


def _format_unswitched(r: dict[str, Any]) -> str:
    u = r["unswitched"]
    if not u["solves"]:
        return f"every solve was switched out at least once ({r['switched_out']})"
    return (f"{r['switched_out']} solves switched out by the scheduler; the other {u['solves']}: worst overrun "
            f"{u['worst_overrun_ms']:.2f} ms (its gap {u['gap_at_worst_ms']:.2f} ms), overrun p99.9 {u['overrun_p99_9_ms']:.2f} ms, "
            f"{u['over_1ms']} over 1 ms past the limit in {u['solves_seconds']:.1f} s of solving, "
            f"gap p99.9 {u['gap_p99_9_ms']:.3f} ms, max {u['gap_max_ms']:.3f} ms")


def _format_stalls(s: dict[str, Any]) -> str:
    if not s["units"]:
        return "machine stall: no unit of work ran without a context switch"
    return (f"machine stall (a fixed {s['unit_min_us']:.0f} us unit of work after each solve, wall clock, the "
            f"{s['units']} units without a context switch, {s['units_seconds']:.1f} s in all): longest "
            f"{s['excess_max_ms']:.2f} ms over its fastest, p99.9 {s['excess_p99_9_ms']:.3f} ms, {s['over_1ms']} over 1 ms")
