#!/usr/bin/env bash
# Fuzz a generated controller: compile tests/fuzz/fuzz_nhmpc.c with the build's generated
# sources under -fsanitize=fuzzer,address,undefined, replay the committed regression
# corpus (tests/fuzz/corpus/), then fuzz for SECONDS.
#
#   tests/fuzz/run_fuzz.sh BUILD_DIR SECONDS [CORPUS_DIR]
#
# BUILD_DIR   a directory made by `nhcodegen build` (nhmpc.c, nhmpc_functions.c, ...)
# SECONDS     fuzzing time (libFuzzer -max_total_time); 0 = replay the corpus only
# CORPUS_DIR  writable working corpus (default: a fresh directory under the output
#             directory); new inputs go there, the committed corpus is only read
#
# Environment: FUZZ_OUT (output directory, default BUILD_DIR/fuzz), CLANG/CLANGXX (clang/clang++),
# FUZZ_ARGS (extra libFuzzer flags). Prints "executions N", "seconds S", "crashes K" and
# exits 1 if the replay or the fuzzing found a crash (the input is saved as
# FUZZ_OUT/artifacts/crash-*, leak-*, timeout-* or oom-*), 2 on a usage or build error.
set -uo pipefail

if [ $# -lt 2 ]; then
    echo "usage: $0 BUILD_DIR SECONDS [CORPUS_DIR]" >&2
    exit 2
fi
HERE="$(cd "$(dirname "$0")" && pwd)"
BUILD="$(cd "$1" && pwd)" || exit 2
SECONDS_TO_FUZZ="$2"
OUT="${FUZZ_OUT:-$BUILD/fuzz}"
CLANG="${CLANG:-clang}"
CLANGXX="${CLANGXX:-clang++}"
mkdir -p "$OUT/obj" "$OUT/artifacts" || exit 2
OUT="$(cd "$OUT" && pwd)"
CORPUS="${3:-$OUT/corpus}"
mkdir -p "$CORPUS" || exit 2
for f in nhmpc.c nhmpc_functions.c nhmpc.h nhmpc_functions.h; do
    [ -f "$BUILD/$f" ] || { echo "run_fuzz: $BUILD/$f missing (not an nhcodegen build directory?)" >&2; exit 2; }
done
command -v "$CLANG" >/dev/null || { echo "run_fuzz: $CLANG not found (apt-get install clang libclang-rt-14-dev)" >&2; exit 2; }

# ---- compile (every object is rebuilt when its source is newer) -----------------------
SAN=(-fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer -g)
BIN="$OUT/fuzz_nhmpc"
now_ms() { echo $(( $(date +%s%N) / 1000000 )); }
secs() { printf '%d.%01d' $(( $1 / 1000 )) $(( ($1 % 1000) / 100 )); }
# the build's state and input boxes (manifest.json) for the harness' checks
BOX="$OUT/obj/fuzz_box.h"
python3 - "$BUILD/manifest.json" "$BOX.new" <<'EOF' || { echo "run_fuzz: cannot read $BUILD/manifest.json" >&2; exit 2; }
import json, math, sys
p = json.load(open(sys.argv[1]))["problem"]
def c(v):
    return "{" + ", ".join("INFINITY" if x == math.inf else "-INFINITY" if x == -math.inf else repr(float(x)) for x in v) + "}"
with open(sys.argv[2], "w") as f:
    f.write("/* the build's boxes, from manifest.json */\n#include <math.h>\n")
    for k in ("x_lb", "x_ub", "u_lb", "u_ub"):
        f.write(f"#define FUZZ_{k.upper()} {c(p[k])}\n")
EOF
if cmp -s "$BOX.new" "$BOX"; then rm -f "$BOX.new"; else mv "$BOX.new" "$BOX"; rm -f "$OUT/obj/fuzz_nhmpc.o"; fi
FLAGS=("${SAN[@]}" -I "$BUILD" -I /usr/include/coin)
OPT=-O1
OPT_FUNCTIONS=-O0
CC="$CLANG"
CXX="$CLANGXX"
t0=$(date +%s)
# shellcheck source=compile_build.sh
. "$HERE/compile_build.sh"
compile_build "$HERE/fuzz_nhmpc.c" -D_POSIX_C_SOURCE=200809L -Wall -Wextra -include "$BOX" \
    || { echo "run_fuzz: compilation failed" >&2; exit 2; }
link_build run_fuzz "$BIN" "${SAN[@]}" || exit 2

# ---- sanitizer settings -----------------------------------------------------------------
export ASAN_OPTIONS="detect_leaks=1:abort_on_error=0:allocator_may_return_null=1${ASAN_OPTIONS:+:$ASAN_OPTIONS}"
export UBSAN_OPTIONS="halt_on_error=1:print_stacktrace=1${UBSAN_OPTIONS:+:$UBSAN_OPTIONS}"
export LSAN_OPTIONS="suppressions=$HERE/lsan.supp:print_suppressions=0${LSAN_OPTIONS:+:$LSAN_OPTIONS}"
COMMON=(-timeout=20 -rss_limit_mb=2048 -max_len=512 "-artifact_prefix=$OUT/artifacts/")
# shellcheck disable=SC2206
EXTRA=(${FUZZ_ARGS:-})

# ---- replay the committed regression corpus ------------------------------------------------
crashes=0
replayed=0
if compgen -G "$HERE/corpus/*" >/dev/null; then
    mapfile -t files < <(find "$HERE/corpus" -maxdepth 1 -type f | sort)
    replayed=${#files[@]}
    t0=$(now_ms)
    if ! "$BIN" "${COMMON[@]}" "${files[@]}" >"$OUT/replay.log" 2>&1; then
        crashes=$((crashes + 1))
        echo "run_fuzz: replay of the regression corpus FAILED:" >&2
        tail -40 "$OUT/replay.log" >&2
    fi
    echo "run_fuzz: replayed $replayed corpus inputs in $(secs $(( $(now_ms) - t0 ))) s"
fi
echo "replayed $replayed"

# ---- fuzz ---------------------------------------------------------------------------------
execs=0
elapsed_ms=0
if [ "$SECONDS_TO_FUZZ" -gt 0 ] && [ "$crashes" -eq 0 ]; then
    before=$(find "$OUT/artifacts" -type f | wc -l)
    t0=$(now_ms)
    "$BIN" "${COMMON[@]}" -max_total_time="$SECONDS_TO_FUZZ" -print_final_stats=1 -len_control=50 \
        "${EXTRA[@]}" "$CORPUS" "$HERE/corpus" >"$OUT/fuzz.log" 2>&1
    rc=$?
    elapsed_ms=$(( $(now_ms) - t0 ))
    execs=$(sed -n 's/^stat::number_of_executed_units: *//p' "$OUT/fuzz.log" | tail -1)
    [ -n "$execs" ] || execs=$(grep -o '^#[0-9]*' "$OUT/fuzz.log" | tail -1 | tr -d '#')
    after=$(find "$OUT/artifacts" -type f | wc -l)
    new=$((after - before))
    if [ "$rc" -ne 0 ] || [ "$new" -gt 0 ]; then
        crashes=$((crashes + (new > 0 ? new : 1)))
        echo "run_fuzz: the fuzzer found a crash (exit $rc):" >&2
        grep -E 'ERROR|CHECK|runtime error|SUMMARY|Test unit written|#[0-9]+ 0x' "$OUT/fuzz.log" | head -40 >&2
    fi
    tail -12 "$OUT/fuzz.log" | grep -E '^(#[0-9]+|stat::)' || true
fi
echo "executions ${execs:-0}"
echo "seconds $(secs "$elapsed_ms")"
echo "corpus $(find "$CORPUS" -type f | wc -l)"
echo "crashes $crashes"
[ "$crashes" -eq 0 ]
