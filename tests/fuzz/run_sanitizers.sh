#!/usr/bin/env bash
# ASan + UBSan closed loop: compile a generated controller's sources and the firmware
# example (examples/firmware/firmware_pendulum.c, the 250-step swing-up against its own
# cart-pole model) with -fsanitize=address,undefined -fno-omit-frame-pointer, run it with
# leak detection and halt-on-UB, and check that it runs clean and swings up.
#
#   tests/fuzz/run_sanitizers.sh BUILD_DIR
#
# BUILD_DIR is a directory made by `nhcodegen build` for the pendulum (the default
# neural-horizon build swings up; --controller short does not: it goes infeasible at
# step 69 and the firmware exits 1 although the run is clean).
# Environment: SAN_OUT (output directory, default BUILD_DIR/sanitize), CC/CXX (gcc/g++).
# Prints "exit_code N", "sanitizer_reports N", "feasible 0|1"; exits 0 only when the
# firmware exited 0 (feasible swing-up, final state within 0.01) with no sanitizer report.
set -uo pipefail

if [ $# -lt 1 ]; then
    echo "usage: $0 BUILD_DIR" >&2
    exit 2
fi
HERE="$(cd "$(dirname "$0")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"
BUILD="$(cd "$1" && pwd)" || exit 2
OUT="${SAN_OUT:-$BUILD/sanitize}"
CC="${CC:-gcc}"
CXX="${CXX:-g++}"
mkdir -p "$OUT/obj" || exit 2
OUT="$(cd "$OUT" && pwd)"
[ -f "$BUILD/manifest.json" ] || { echo "run_sanitizers: $BUILD is not an nhcodegen build directory" >&2; exit 2; }

SAN=(-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=undefined -g)
FLAGS=("${SAN[@]}" -I "$BUILD" -I /usr/include/coin)
OPT=-O1
OPT_FUNCTIONS=-O0
t0=$(date +%s)
# shellcheck source=compile_build.sh
. "$HERE/compile_build.sh"
compile_build "$REPO/examples/firmware/firmware_pendulum.c" || { echo "run_sanitizers: compilation failed" >&2; exit 2; }
BIN="$OUT/firmware_pendulum_asan"
link_build run_sanitizers "$BIN" "${SAN[@]}" || exit 2

export ASAN_OPTIONS="detect_leaks=1:abort_on_error=0:strict_string_checks=1:detect_stack_use_after_return=1:check_initialization_order=1${ASAN_OPTIONS:+:$ASAN_OPTIONS}"
export UBSAN_OPTIONS="halt_on_error=1:print_stacktrace=1${UBSAN_OPTIONS:+:$UBSAN_OPTIONS}"
export LSAN_OPTIONS="suppressions=$HERE/lsan.supp:print_suppressions=1${LSAN_OPTIONS:+:$LSAN_OPTIONS}"
t0=$(date +%s)
"$BIN" >"$OUT/firmware.csv" 2>"$OUT/sanitizer.log"
rc=$?
reports=$(grep -cE 'ERROR: (AddressSanitizer|LeakSanitizer)|runtime error:|SUMMARY: (AddressSanitizer|UndefinedBehaviorSanitizer|LeakSanitizer)' "$OUT/sanitizer.log")
# LeakSanitizer's "Suppressions used:" table: count, bytes, pattern
suppressed=$(awk '/Suppressions used:/ {f = 1; next} f && / leak:/ {n += $1; b += $2} END {printf "%d (%d bytes)", n, b}' "$OUT/sanitizer.log")
echo "run_sanitizers: ran in $(( $(date +%s) - t0 )) s"
grep '^#' "$OUT/firmware.csv"
echo "exit_code $rc"
echo "sanitizer_reports $reports"
echo "suppressed_leaks $suppressed"
if [ "$reports" -ne 0 ]; then
    echo "run_sanitizers: sanitizer reports (full log: $OUT/sanitizer.log):" >&2
    head -60 "$OUT/sanitizer.log" >&2
fi
[ "$rc" -eq 0 ] && [ "$reports" -eq 0 ]
