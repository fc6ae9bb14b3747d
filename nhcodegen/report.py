"""``nhcodegen report``: timing and size report of a built controller for edge targets.

Everything in the report comes from runs made by this invocation: the C and the
pure-Python controller run interleaved in lockstep (C first on even steps, Python first
on odd ones) so that a noisy machine slows both alike, and the speed ratio is taken
pair by pair, step by step.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from . import machine
from .bind import CController, main_program
from .errors import NhError
from .files import check_new_file, write_text_atomic
from .limits import check as check_size
from .simulate import solve_time_stats
from .verify import lockstep, python_twin


def code_size(binary: Path) -> dict[str, int]:
    """text/data/bss of an ELF file (GNU size, Berkeley format)."""
    from . import targets  # picks the size tool of the binary's architecture

    return targets.code_size(binary)


def _name(build_dir: Path) -> str:
    from .bind import build_name, read_manifest

    return build_name(read_manifest(Path(build_dir)))


def memory_of_solves(build_dir: Path, steps: int = 20) -> dict[str, Any]:
    """Peak heap and stack of the generated closed loop, from valgrind's massif (--stacks=yes)."""
    if shutil.which("valgrind") is None:
        return {"available": False, "reason": "valgrind not installed (apt-get install valgrind)"}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "massif.out"
        proc = subprocess.run(["valgrind", "--tool=massif", "--stacks=yes", f"--massif-out-file={out}",
                               str(main_program(build_dir)), str(steps)], capture_output=True, text=True, timeout=900)
        if proc.returncode not in (0, 1) or not out.is_file():
            return {"available": False, "reason": "massif run failed"}
        heap = stack = total = 0
        for snap in out.read_text().split("snapshot=")[1:]:
            h = int(re.search(r"mem_heap_B=(\d+)", snap).group(1))
            e = int(re.search(r"mem_heap_extra_B=(\d+)", snap).group(1))
            s = int(re.search(r"mem_stacks_B=(\d+)", snap).group(1))
            heap, stack, total = max(heap, h + e), max(stack, s), max(total, h + e + s)
    return {"available": True, "steps": steps, "peak_heap_bytes": heap, "peak_stack_bytes": stack, "peak_total_bytes": total,
            "note": "whole process running main_NAME: IPOPT (and its linear solver) allocate per solve; the controller handle is allocated once"}


def _summary_lines(stdout: str) -> dict[str, str]:
    return dict(line[2:].split(" ", 1) for line in stdout.splitlines() if line.startswith("# ") and " " in line[2:])


def cross_section(native_dir: Path, cross_dir: Path, steps: int) -> dict[str, Any]:
    """Run a cross build's main_NAME under qemu beside the native one: same closed loop?"""
    from . import targets

    native = _summary_lines(subprocess.run([str(main_program(native_dir)), str(steps)], capture_output=True, text=True).stdout)
    name = _name(cross_dir)
    t0 = time.perf_counter()
    emulated = _summary_lines(targets.run_under_qemu(cross_dir, [str(steps)], program=f"main_{name}"))
    seconds = time.perf_counter() - t0
    cost_n, cost_e = float(native["cost"]), float(emulated["cost"])
    return {"build": str(cross_dir), "target": "aarch64-linux-gnu", "steps": steps,
            "cost_native": cost_n, "cost_qemu": cost_e, "cost_rel_diff": abs(cost_e - cost_n) / max(1e-12, abs(cost_n)),
            "feasible_native": native["feasible"] == "1", "feasible_qemu": emulated["feasible"] == "1",
            "final_state_qemu": [float(v) for v in emulated["final_state"].split()],
            "qemu_wall_s": seconds, "qemu_mean_solve_ms": float(emulated["mean_solve_ms"]),
            # the keys keep the default name's spelling whatever the build's name
            "sizes": {"libnhmpc_a_bytes": (cross_dir / f"lib{name}.a").stat().st_size,
                      "libnhmpc_a": targets.code_size(cross_dir / f"lib{name}.a"),
                      "main_nhmpc": targets.code_size(cross_dir / f"main_{name}")},
            "note": "times under qemu user-mode emulation on this x86 machine are not target timings"}


def _target_of(build_dir: Path) -> str:
    from .bind import read_manifest

    return read_manifest(build_dir).get("target", {}).get("name", "native")


def _plots(out_dir: Path, c_ms: np.ndarray, py_ms: np.ndarray, ts_ms: float, title: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.2))
    ax.plot(c_ms, label="C (cffi)")
    ax.plot(py_ms, label="Python (CasADi + IPOPT)", alpha=0.8)
    ax.axhline(ts_ms, color="red", linestyle="--", label=f"Ts = {ts_ms:g} ms")
    ax.set_yscale("log")
    ax.set_xlabel("closed-loop step")
    ax.set_ylabel("solve time [ms]")
    ax.set_title(title)
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(out_dir / "solve_time_series.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(8, 3.2))
    bins = np.logspace(np.log10(max(1e-3, min(c_ms.min(), py_ms.min()))), np.log10(max(c_ms.max(), py_ms.max())), 40)
    ax.hist(c_ms, bins=bins, alpha=0.7, label="C (cffi)")
    ax.hist(py_ms, bins=bins, alpha=0.7, label="Python")
    ax.axvline(ts_ms, color="red", linestyle="--", label="Ts")
    ax.set_xscale("log")
    ax.set_xlabel("solve time [ms]")
    ax.set_ylabel("steps")
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(out_dir / "solve_time_histogram.png", dpi=110)
    plt.close(fig)
    return ["solve_time_series.png", "solve_time_histogram.png"]


def report(build_dir: str | Path, out_dir: str | Path | None = None, steps: int | None = None,
           progress: bool = False, cross: str | Path | None = None, problem=None, param: str | None = None) -> dict[str, Any]:
    """``problem`` (optional) must be the one the build was made for (it is read from the build)."""
    build_dir = Path(build_dir)
    out_dir = Path(out_dir) if out_dir else build_dir / "report"
    if problem is not None:  # refuse before anything is written
        from .bind import build_problem, read_manifest
        from .problem import check_same_problem

        check_same_problem(build_problem(build_dir, read_manifest(build_dir)), problem, f"build {build_dir}")
    check_new_file(out_dir / "report.json", "-o")  # refused before the run; created only once there is a report
    with CController(build_dir) as c:
        problem, py = python_twin(build_dir, c.manifest, problem)
        steps = check_size("steps", problem.steps if steps is None else steps)
        from .parameters import parse_schedule

        ls = lockstep(problem, py, c, steps, progress, schedule=parse_schedule(param, problem))
        man = c.manifest
    c_ms, py_ms = ls.c_time * 1e3, ls.py_time * 1e3
    ratio = py_ms / c_ms
    ts_ms = problem.ts * 1e3
    lib, runtime = build_dir / f"lib{_name(build_dir)}.a", build_dir / "libnhmpc_runtime.a"
    result: dict[str, Any] = {
        "build": str(build_dir), "controller": man["ocp"]["controller"], "horizon": man["ocp"]["horizon"],
        "tail": man["ocp"]["tail"], "target": man["settings"].get("target", "native"), "steps": int(len(c_ms)),
        "c_solve_ms": solve_time_stats(c_ms), "python_solve_ms": solve_time_stats(py_ms),
        "speedup_python_over_c": {"median_of_pairwise_ratios": float(np.median(ratio)), "min": float(ratio.min()),
                                  "max": float(ratio.max())},
        "iterations": {"c_total": int(ls.c_iter.sum()), "c_max": int(ls.c_iter.max()), "python_total": int(ls.py_iter.sum()),
                       "equal_fraction": float(np.mean(ls.c_iter == ls.py_iter))},
        "deadline": {"ts_ms": ts_ms, "margin_at_max_ms": ts_ms - float(c_ms.max()), "margin_at_p99_ms": ts_ms - float(np.percentile(c_ms, 99)),
                     "steps_over_ts": int((c_ms > ts_ms).sum()), "steps_over_quarter_ts": int((c_ms > ts_ms / 4).sum())},
        "sizes": {"libnhmpc_a_bytes": lib.stat().st_size, "main_nhmpc": code_size(main_program(build_dir)),
                  "runtime_a_bytes": runtime.stat().st_size if runtime.is_file() else 0},
        "memory": memory_of_solves(build_dir),
        "machine": machine.describe(), "c_flags": man.get("c_flags"), "cxx_flags": man.get("cxx_flags"),
        "timing_note": "C times are measured inside nhmpc_solve (wall clock); Python times around casadi's nlpsol call. "
                       "The two controllers run interleaved in one process; ratios are per step.",
    }
    if cross is not None:
        from . import cortexm, targets

        if _target_of(Path(cross)) in targets.BARE_METAL:  # a firmware image: its own closed loop, its counts
            result["cross"] = cortexm.cross_section(build_dir, Path(cross))
        else:
            result["cross"] = cross_section(build_dir, Path(cross), result["steps"])
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise NhError(f"-o {out_dir}: cannot create the report directory ({exc.strerror})") from None
    result["plots"] = _plots(out_dir, c_ms, py_ms, ts_ms, f"{result['controller']} ({result['horizon']}, {result['tail']})")
    write_text_atomic(out_dir / "report.json", json.dumps(result, indent=2, sort_keys=True) + "\n")
    write_text_atomic(out_dir / "report.md", markdown(result))
    result["files"] = ["report.md", "report.json", *result["plots"]]
    return result


def markdown(r: dict[str, Any]) -> str:
    c, p, d, m = r["c_solve_ms"], r["python_solve_ms"], r["deadline"], r["machine"]
    mem = r["memory"]
    size = r["sizes"]["main_nhmpc"]
    lines = [
        f"# Timing report: {r['controller']} controller (horizon {r['horizon']}, tail {r['tail']}), target {r['target']}",
        "",
        f"{r['steps']} closed-loop steps, C and pure-Python controllers interleaved in lockstep in one process.",
        "",
        "| solve time [ms] | median | p95 | p99 | max | mean | std |",
        "|---|---|---|---|---|---|---|",
        f"| C (cffi) | {c['median']:.3f} | {c['p95']:.3f} | {c['p99']:.3f} | {c['max']:.3f} | {c['mean']:.3f} | {c['std']:.3f} |",
        f"| Python | {p['median']:.3f} | {p['p95']:.3f} | {p['p99']:.3f} | {p['max']:.3f} | {p['mean']:.3f} | {p['std']:.3f} |",
        "",
        f"Python / C, median of the per-step ratios: **{r['speedup_python_over_c']['median_of_pairwise_ratios']:.1f}x** "
        f"(range {r['speedup_python_over_c']['min']:.1f}x to {r['speedup_python_over_c']['max']:.1f}x).",
        "",
        f"Iterations: C {r['iterations']['c_total']} in total (max {r['iterations']['c_max']} per solve), Python "
        f"{r['iterations']['python_total']}; equal in {100 * r['iterations']['equal_fraction']:.1f} % of the steps.",
        "",
        f"Deadline Ts = {d['ts_ms']:g} ms: margin {d['margin_at_max_ms']:.3f} ms at the worst step, {d['margin_at_p99_ms']:.3f} ms at p99; "
        f"{d['steps_over_ts']} steps over Ts, {d['steps_over_quarter_ts']} over Ts/4.",
        "",
        "| size | bytes |", "|---|---|",
        f"| libnhmpc.a | {r['sizes']['libnhmpc_a_bytes']} |",
        f"| main_nhmpc text / data / bss | {size['text']} / {size['data']} / {size['bss']} |",
        "",
    ]
    if mem.get("available"):
        lines += [f"Memory (valgrind massif, {mem['steps']} solves of main_nhmpc): peak heap {mem['peak_heap_bytes']} B, "
                  f"peak stack {mem['peak_stack_bytes']} B. {mem['note']}.", ""]
    else:
        lines += [f"Memory: not measured ({mem.get('reason')}).", ""]
    x = r.get("cross")
    if x and "instructions" in x:  # a bare-metal image
        from .cortexm import markdown as cortexm_markdown

        lines += cortexm_markdown(x)
    elif x:
        s = x["sizes"]
        lines += [f"## {x['target']} (cross build {x['build']})", "",
                  f"main_nhmpc under qemu-aarch64, {x['steps']} steps: J = {x['cost_qemu']:.10f} against {x['cost_native']:.10f} "
                  f"natively (relative difference {x['cost_rel_diff']:.1e}); feasible {x['feasible_qemu']}.", "",
                  "| aarch64 size | text | data | bss |", "|---|---|---|---|",
                  f"| libnhmpc.a ({s['libnhmpc_a_bytes']} bytes) | {s['libnhmpc_a']['text']} | {s['libnhmpc_a']['data']} | {s['libnhmpc_a']['bss']} |",
                  f"| main_nhmpc | {s['main_nhmpc']['text']} | {s['main_nhmpc']['data']} | {s['main_nhmpc']['bss']} |", "",
                  f"Under emulation the run took {x['qemu_wall_s']:.1f} s ({x['qemu_mean_solve_ms']:.1f} ms per solve): {x['note']}.", ""]
    lines += [f"Machine: {m['cpu']}, {m['cores']} cores, {m['os']}; compiler {m['compiler']}; IPOPT {m['ipopt']}; BLAS {m['blas']}.",
              f"C flags: `{' '.join(r['c_flags'] or [])}`; C++ flags: `{' '.join(r['cxx_flags'] or [])}`.", "",
              r["timing_note"], "", "![solve time](solve_time_series.png)", "", "![histogram](solve_time_histogram.png)", ""]
    return "\n".join(lines)
