"""How long this machine holds a running process, with no solver in it.

    python scripts/stall_probe.py [--processes P] [--seconds T]

P processes each read the monotonic clock in a tight loop for T seconds; each reports the
longest stretch between two consecutive reads (a loop pass takes well under a microsecond, so a
stretch is time the process did not run), how much thread CPU time the clock charged to it, and
how many stretches exceeded 10 ms and 50 ms. Any solve timed on the wall clock on the same
machine, under the same load, can be that much longer than its work.
"""

import argparse
import multiprocessing as mp
import time


def spin(seconds: float) -> tuple[float, float, int, int]:
    start = last = time.monotonic()
    last_cpu = time.thread_time()
    longest = cpu_in_longest = 0.0
    over_10 = over_50 = 0
    while last - start < seconds:
        now, cpu = time.monotonic(), time.thread_time()
        gap = now - last
        if gap > longest:
            longest, cpu_in_longest = gap, cpu - last_cpu
        over_10 += gap > 0.010
        over_50 += gap > 0.050
        last, last_cpu = now, cpu
    return longest, cpu_in_longest, over_10, over_50


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--processes", type=int, default=1)
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    if args.processes < 1 or not args.seconds > 0:
        ap.error(f"--processes {args.processes} --seconds {args.seconds:g}: need at least one process and a positive time")
    with mp.get_context("spawn").Pool(args.processes) as pool:
        results = pool.map(spin, [args.seconds] * args.processes)
    for i, (longest, cpu, over_10, over_50) in enumerate(results):
        print(f"process {i}: longest stretch not run {longest * 1e3:.1f} ms (thread CPU charged in it "
              f"{cpu * 1e3:.1f} ms); stretches over 10 ms: {over_10}, over 50 ms: {over_50}, in {args.seconds:g} s")


if __name__ == "__main__":
    main()
