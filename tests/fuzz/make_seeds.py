"""Write hand-made seed inputs for fuzz_nhmpc (the byte format of tests/fuzz/fuzz_nhmpc.c).

    python tests/fuzz/make_seeds.py OUT_DIR

The committed regression corpus (tests/fuzz/corpus/) is these seeds plus inputs the
fuzzer found, minimised with -merge=1. Format: a header byte (bit 7: no initial init of
slot 0), then operations, each an opcode byte (op % 8) and its arguments.
"""
import math
import struct
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from nhcodegen.options import RUNTIME_OPTIONS  # noqa: E402  (the harness picks options by table index)

INIT, SOLVE, LOOP, OPTION, TRAJ, RESET, FREE, MISC = range(8)
OPTION_INDEX = {o.name: i for i, o in enumerate(RUNTIME_OPTIONS)}


def raw_state(*x):
    return bytes([0]) + b"".join(struct.pack("<d", v) for v in x)


def special_state(*k):
    return bytes([1, *k])


def near(mode, scale_idx, *d):  # mode 2 hanging, 3 upright; d in [-1, 1)
    return bytes([mode, scale_idx]) + b"".join(struct.pack("<h", int(v * 32767)) for v in d)


def solve(state, slot=0, null_h=False, null_x=False, null_u=False, null_info=False):
    flags = (slot << 4) | null_h | (null_x << 1) | (null_u << 2) | (null_info << 3)
    return bytes([SOLVE, flags]) + state


def loop(slot=0, steps=8, restart=None, noise=0):
    out = bytes([LOOP, slot | (0x80 if restart else 0), steps - 1])
    if restart:
        out += bytes([restart[0]]) + b"".join(struct.pack("<h", int(v * 32767)) for v in restart[1:])
    return out + bytes([noise % 8, 64]) * 4 * steps


def option(name, value, slot=0, kind=0, null_name=False, null_h=False):
    """set_option of the table's option ``name`` (or an index, for kind 2: the invalid names)."""
    flags = slot | (kind << 3) | (0x40 if null_name else 0) | (0x80 if null_h else 0)
    index = OPTION_INDEX[name] if isinstance(name, str) else name
    return bytes([OPTION, flags, index]) + bytes([0]) + struct.pack("<d", value)


def raw_option(name, value, slot=0):
    flags = slot | (3 << 3)
    return bytes([OPTION, flags, len(name)]) + name + bytes([0]) + struct.pack("<d", value)


def simple(op, flags=0):
    return bytes([op, flags])


names_ = [o.name for o in RUNTIME_OPTIONS]
SEEDS = {
    "closed_loop_hanging": b"\x00" + loop(steps=8) + simple(TRAJ) + loop(steps=8),
    "nan_inf_x0": b"\x00" + solve(special_state(2, 4, 5, 3)) + solve(special_state(6, 7, 9, 10)) + loop(steps=3)
                  + solve(raw_state(math.nan, math.pi, 0, 0)) + simple(TRAJ),
    "bounds_edges": b"\x00" + solve(special_state(15, 0, 0, 0)) + solve(special_state(17, 0, 0, 0))
                    + solve(special_state(20, 0, 0, 0)) + solve(special_state(19, 24 + 17, 0, 0))
                    + solve(special_state(0, 24 + 20, 48 + 19, 48 + 20)),
    "denormals": b"\x00" + solve(raw_state(5e-324, math.pi, -2.2250738585072009e-308, 1e-310)) + loop(steps=2),
    "huge_in_box": b"\x00" + solve(raw_state(1.999999, 18.8, 9.99999, -9.99999)) + loop(steps=4),
    "near_hanging": b"\x00" + solve(near(2, 3, 0.1, -0.2, 0.3, -0.4)) + solve(near(2, 6, 0.9, -0.9, 0.9, -0.9))
                    + solve(near(3, 4, 0.5, 0.5, -0.5, 0.5)),
    "null_pointers": b"\x00" + solve(near(2, 0, 0, 0, 0, 0), null_h=True) + solve(near(2, 0, 0, 0, 0, 0), null_x=True)
                     + solve(near(2, 0, 0, 0, 0, 0), null_u=True) + solve(near(2, 0, 0, 0, 0, 0), null_info=True)
                     + option("max_iter", 10, null_name=True) + option("max_iter", 10, null_h=True) + simple(TRAJ, 0x80)
                     + simple(RESET, 0x80) + simple(MISC, 1) + simple(MISC, 2) + simple(MISC, 3),
    "options_valid": b"\x00" + b"".join(option(names_[i], v) for i, v in enumerate([20, 0.01, 1e-6, 1e-4, 1e-6, 0.1, 1, 0]))
                     + loop(steps=4),
    "options_invalid": b"\x00" + b"".join(option(names_[i], v) for i, v in enumerate([-1, 0, -1e-6, 0, math.inf, -0.1, 2, 13]))
                       + option("max_iter", 2.5) + option("print_level", 1e30) + option("acceptable_tol", math.nan) + option("mu_init", 1e21)
                       + b"".join(option(i, 1.0, kind=2) for i in range(20)) + loop(steps=2),
    "raw_option_names": b"\x00" + raw_option(b"max_iter\x00junk", 5) + raw_option(b"tol\xff", 1e-3)
                        + raw_option(b"linear_solver", 1) + raw_option(b"", 1) + loop(steps=2),
    "warm_start_duals": b"\x00" + option("warm_start", 1) + loop(steps=8) + simple(RESET) + loop(steps=4),
    "max_iter_zero": b"\x00" + loop(steps=3) + option("max_iter", 0) + loop(steps=8, noise=0) + simple(TRAJ),
    "two_handles": b"\x00" + bytes([INIT | (1 << 3)]) + loop(slot=0, steps=3) + loop(slot=1, steps=3)
                   + simple(FREE, 0) + loop(slot=1, steps=2) + simple(FREE, 1) + simple(FREE, 1) + simple(TRAJ, 1),
    "init_twice_same_slot": b"\x00" + loop(steps=2) + bytes([INIT]) + simple(TRAJ) + loop(steps=2),
    "no_init": b"\x80" + solve(near(2, 0, 0, 0, 0, 0)) + simple(TRAJ) + simple(RESET) + simple(FREE) + option("max_iter", 1)
               + loop() + bytes([INIT]) + loop(steps=2),
    "fail_then_safe_input": b"\x00" + loop(steps=3) + solve(special_state(2, 0, 0, 0))
                            + solve(special_state(11, 0, 0, 0)) + solve(near(2, 7, 1, 1, 1, 1))
                            + option("max_iter", 0) + solve(near(2, 4, 0.3, 0.3, 0.3, 0.3)) * 9 + simple(TRAJ),
    "tiny_cpu_time": b"\x00" + option("max_cpu_time", 1e-9) + loop(steps=4) + option("max_cpu_time", 5e-324) + loop(steps=2),
    "mu_init_huge": b"\x00" + option("mu_init", 1e20) + option("tol", 1e-300) + loop(steps=3),
    "warm_start_pushes": b"\x00" + option("warm_start", 1) + b"".join(option(names_[i], v) for i, v in
                                                          [(9, 1e-9), (10, 1e-9), (11, 1e-9), (12, 1e-9), (13, 1e-9),
                                                           (14, 1e-3), (15, 0.7), (12, 0.5), (14, 1e5)])
                         + loop(steps=6),
    "wall_time_limit": b"\x00" + option("max_wall_time", 1e-6) + loop(steps=3) + option("max_wall_time", 1e20) + option("max_cpu_time", 1e20) + loop(steps=2),
    # a switch given a tiny positive value must be refused (the oracle once accepted it)
    "switch_options_tiny_values": b"\x00" + option("linear_solver_mumps", 4.78e-299) + option("warm_start", 0.5)
                                  + option("warm_start_mu_init", 5e-324) + option("linear_solver_mumps", 1)
                                  + loop(steps=2) + option("linear_solver_mumps", 0) + loop(steps=2),
    "print_level_loud_then_quiet": b"\x00" + option("print_level", 5) + loop(steps=2) + option("print_level", 0) + loop(steps=2),
}


def main(out):
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for name, data in SEEDS.items():
        (out / f"seed_{name}").write_bytes(data)
    print(f"wrote {len(SEEDS)} seeds to {out}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "corpus")
