"""The README's main job: build the default controller, run it, compare, report.

    ./run.sh            (set-up, then ``python -m nhcodegen.main_job``)

Steps: build the default (8, 22) neural horizon controller (variants.DEFAULT, skipped when up
to date), build and run the firmware example through the top-level CMake, run the closed loops
(pure-Python baseline, the same controller in pure Python and in C through cffi), verify C against Python,
write the timing report, and print a summary table.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from .variants import DEFAULT

REPO = Path(__file__).resolve().parents[1]
NH = f"{DEFAULT} (8, 22)"


def _cli(*args: str) -> dict:
    proc = subprocess.run([sys.executable, "-m", "nhcodegen.cli", *args, "--json"], capture_output=True, text=True)
    if proc.returncode != 0:
        sys.stderr.write(proc.stderr)
        raise SystemExit(f"main job: nhcodegen {' '.join(args)} failed")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _firmware(build_dir: Path, out: Path) -> dict:
    cmake_dir = out / "cmake"
    subprocess.run(["cmake", "-S", str(REPO), "-B", str(cmake_dir), f"-DNHMPC_BUILD_DIR={build_dir.resolve()}",
                    "-DCMAKE_BUILD_TYPE=Release"], check=True, capture_output=True)
    subprocess.run(["cmake", "--build", str(cmake_dir), "--parallel", "2"], check=True, capture_output=True)
    proc = subprocess.run([str(cmake_dir / "examples" / "firmware" / "firmware_pendulum")], capture_output=True, text=True)
    summary = dict(line[2:].split(" ", 1) for line in proc.stdout.splitlines() if line.startswith("# "))
    return {"exit": proc.returncode, **{k: float(v) for k, v in summary.items()}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="run.sh", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-o", "--output", default=str(REPO / "out"), help="where builds and reports go")
    args = parser.parse_args(argv)
    out = Path(args.output)
    build_dir = out / "nhmpc"
    print(f"[1/6] nhcodegen build --horizon 8 --tail 22 -o {build_dir}", flush=True)
    built = _cli("build", "--horizon", "8", "--tail", "22", "-o", str(build_dir))
    print("      " + ("up to date" if built["skipped"] else f"built in {built['seconds']:.1f} s"), flush=True)
    print("[2/6] firmware example (plain C, through the top-level CMake: the controller, its runtime and IPOPT)", flush=True)
    fw = _firmware(build_dir, out)
    print(f"[3/6] closed loops: baseline (Python), {DEFAULT} (Python), {DEFAULT} (C through cffi)", flush=True)
    rows = [
        ("baseline N=30", "python", _cli("simulate", "--controller", "baseline", "--horizon", "30")),
        (NH, "python", _cli("simulate", "--controller", DEFAULT, "--horizon", "8", "--tail", "22")),
        (NH, "c/cffi", _cli("simulate", "--backend", "c", "--build", str(build_dir))),
    ]
    print(f"[4/6] nhcodegen verify {build_dir}", flush=True)
    ver = _cli("verify", str(build_dir))
    report_dir = out / "report"
    print(f"[5/6] nhcodegen report {build_dir} -o {report_dir}", flush=True)
    rep = _cli("report", str(build_dir), "-o", str(report_dir))
    print("[6/6] summary\n", flush=True)
    print(f"{'controller':<16}{'backend':<10}{'feasible':>9}{'cost J':>11}{'median ms':>11}{'p95 ms':>9}{'max ms':>9}{'iters':>7}")
    for name, backend, s in rows:
        ms = s["solve_ms"]
        print(f"{name:<16}{backend:<10}{str(s['feasible']):>9}{s['cost']:>11.4f}{ms['median']:>11.3f}{ms['p95']:>9.3f}"
              f"{ms['max']:>9.3f}{s['iterations']['total']:>7}")
    print(f"{NH:<16}{'firmware':<10}{str(fw.get('feasible') == 1.0):>9}{fw.get('cost', float('nan')):>11.4f}"
          f"{'':>11}{'':>9}{fw.get('max_solve_ms', float('nan')):>9.3f}{'':>7}   (mean {fw.get('mean_solve_ms', float('nan')):.3f} ms)")
    py, c = rows[1][2], rows[2][2]
    rel = abs(c["cost"] - py["cost"]) / py["cost"]
    print(f"\nC vs Python {DEFAULT}: |dJ|/J = {rel:.2e}; C median speed-up over Python baseline: "
          f"{rows[0][2]['solve_ms']['median'] / c['solve_ms']['median']:.1f}x")
    print(f"verify: {'passed' if ver['passed'] else 'FAILED ' + ', '.join(ver['failed_checks'])} "
          f"(max |du0| / max(1, |u0|) {ver['max_u0_diff']:.1e}, objective rel. {ver['max_objective_rel_diff']:.1e}, "
          f"iterations equal {100 * ver['iterations_equal_fraction']:.0f} %)")
    c_ms = rep["c_solve_ms"]
    print(f"report: {report_dir}/report.md  (C median {c_ms['median']:.2f} ms, p99 {c_ms['p99']:.2f}, max {c_ms['max']:.2f}; "
          f"Python/C {rep['speedup_python_over_c']['median_of_pairwise_ratios']:.1f}x; Ts {rep['deadline']['ts_ms']:g} ms)")
    ok = all(s["feasible"] for _, _, s in rows) and fw["exit"] == 0 and rel < 1e-4 and ver["passed"]
    print("main job: " + ("OK" if ok else "FAILED"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
