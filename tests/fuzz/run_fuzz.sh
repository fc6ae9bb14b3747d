#!/usr/bin/env bash
# Fuzz a generated controller: compile tests/fuzz/fuzz_nhmpc.c with the build's generated
# sources under -fsanitize=fuzzer,address,undefined, replay the committed regression
# corpus (tests/fuzz/corpus/), then fuzz.
#
#   tests/fuzz/run_fuzz.sh BUILD_DIR SECONDS [CORPUS_DIR]          open-ended: fuzz for SECONDS
#   tests/fuzz/run_fuzz.sh BUILD_DIR --seed S --runs N [CORPUS_DIR] reproducible: N executions
#
# BUILD_DIR   a directory made by `nhcodegen build` (nhmpc.c, nhmpc_functions.c, ...)
# SECONDS     fuzzing time (libFuzzer -max_total_time, its own random seed); 0 = replay only
# --seed S --runs N  libFuzzer -seed=S -runs=N, with the harness built FUZZ_DETERMINISTIC (no
#             time limit decides an outcome): the same seed and corpus give the same run,
#             byte for byte, however loaded the machine is (what the test suite runs)
# CORPUS_DIR  writable working corpus (default: a fresh directory under the output
#             directory); new inputs go there, the committed corpus is only read
#
# Environment: FUZZ_OUT (output directory, default BUILD_DIR/fuzz), CLANG/CLANGXX (clang/clang++),
# FUZZ_ARGS (extra libFuzzer flags). Prints "seed S", "executions N", "seconds S", "crashes K"
# and exits 1 if the replay or the fuzzing found a crash (the input is saved as
# FUZZ_OUT/artifacts/crash-*, leak-*, timeout-* or oom-*), 2 on a usage or build error.
set -uo pipefail

usage() {
    echo "usage: $0 BUILD_DIR SECONDS [CORPUS_DIR]  or  $0 BUILD_DIR --seed S --runs N [CORPUS_DIR]" >&2
    exit 2
}
[ $# -ge 2 ] || usage
HERE="$(cd "$(dirname "$0")" && pwd)"
BUILD="$(cd "$1" && pwd)" || exit 2
shift
SEED=""
RUNS=""
SECONDS_TO_FUZZ=0
if [ "$1" = "--seed" ]; then
    [ $# -ge 4 ] && [ "$3" = "--runs" ] || usage
    SEED="$2"
    RUNS="$4"
    [[ "$SEED" =~ ^[0-9]+$ && "$RUNS" =~ ^[0-9]+$ ]] || usage
    shift 4
else
    SECONDS_TO_FUZZ="$1"
    [[ "$SECONDS_TO_FUZZ" =~ ^[0-9]+$ ]] || usage
    shift
fi
OUT="${FUZZ_OUT:-$BUILD/fuzz}"
CLANG="${CLANG:-clang}"
CLANGXX="${CLANGXX:-clang++}"
mkdir -p "$OUT/obj" "$OUT/artifacts" || exit 2
OUT="$(cd "$OUT" && pwd)"
CORPUS="${1:-$OUT/corpus}"
mkdir -p "$CORPUS" || exit 2
[ -f "$BUILD/manifest.json" ] || { echo "run_fuzz: $BUILD/manifest.json missing (not an nhcodegen build directory?)" >&2; exit 2; }
command -v "$CLANG" >/dev/null || { echo "run_fuzz: $CLANG not found (apt-get install clang libclang-rt-14-dev)" >&2; exit 2; }

# ---- compile (every object is rebuilt when its source is newer) -----------------------
SAN=(-fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer -g)
BIN="$OUT/fuzz_nhmpc"
now_ms() { echo $(( $(date +%s%N) / 1000000 )); }
secs() { printf '%d.%01d' $(( $1 / 1000 )) $(( ($1 % 1000) / 100 )); }
# the build's state and input boxes and its runtime option table (manifest.json, rendered from
# nhcodegen/options.py like the C dispatch itself) for the harness' oracle
BOX="$OUT/obj/fuzz_box.h"
python3 - "$BUILD/manifest.json" "$BOX.new" "$SEED" <<'EOF' || { echo "run_fuzz: cannot read $BUILD/manifest.json" >&2; exit 2; }
import json, math, sys
manifest = json.load(open(sys.argv[1]))
p = manifest["problem"]
def c(v):
    return "{" + ", ".join("INFINITY" if x == math.inf else "-INFINITY" if x == -math.inf else repr(float(x)) for x in v) + "}"
rows = [f'{{"{o["name"]}", {float(o["low"])!r}, {float(o["high"])!r}, {int(o["low_open"])}, {int(o["integer"])}}}'
        for o in manifest["ocp"]["runtime_options"]]
with open(sys.argv[2], "w") as f:
    f.write("/* the build's boxes and runtime options, from manifest.json */\n#include <math.h>\n")
    for k in ("x_lb", "x_ub", "u_lb", "u_ub"):
        f.write(f"#define FUZZ_{k.upper()} {c(p[k])}\n")
    f.write(f"#define FUZZ_U_REF {c(p.get('u_ref', [0.0] * len(p['u_lb'])))}\n")
    f.write("#define FUZZ_OPTIONS { \\\n    " + ", \\\n    ".join(rows) + " }\n")
    if sys.argv[3]:
        f.write("#define FUZZ_DETERMINISTIC 1\n")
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
if { [ "$SECONDS_TO_FUZZ" -gt 0 ] || [ -n "$RUNS" ]; } && [ "$crashes" -eq 0 ]; then
    if [ -n "$RUNS" ]; then
        BUDGET=(-seed="$SEED" -runs="$RUNS")
    else
        BUDGET=(-max_total_time="$SECONDS_TO_FUZZ")
    fi
    before=$(find "$OUT/artifacts" -type f | wc -l)
    t0=$(now_ms)
    "$BIN" "${COMMON[@]}" "${BUDGET[@]}" -print_final_stats=1 -len_control=50 \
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
    # the seed libFuzzer used (its own pick when none was given): rerun with --seed to reproduce
    echo "seed $(sed -n 's/^INFO: Seed: *//p' "$OUT/fuzz.log" | head -1)"
fi
echo "executions ${execs:-0}"
echo "seconds $(secs "$elapsed_ms")"
echo "corpus $(find "$CORPUS" -type f | wc -l)"
echo "crashes $crashes"
[ "$crashes" -eq 0 ]
