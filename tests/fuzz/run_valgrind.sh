#!/usr/bin/env bash
# Valgrind memcheck of a generated controller: compile tests/fuzz/leak_driver.c with the
# build's sources (-O2 -g, as the generated CMake builds them, plus debug info) and run
#
#   valgrind --leak-check=full --errors-for-leak-kinds=definite,indirect --error-exitcode=9
#            --suppressions=tests/fuzz/valgrind.supp leak_driver SOLVES CYCLES
#
#   tests/fuzz/run_valgrind.sh BUILD_DIR [SOLVES [CYCLES]]     (defaults 1000 100)
#
# Environment: VG_OUT (output directory, default BUILD_DIR/valgrind), CC/CXX (gcc/g++),
# VG_TRACK_ORIGINS=yes (origins of uninitialised values; about twice as slow).
# Cost: a solve takes ~50x longer under memcheck (~0.25 s for the short M = 8 controller).
# Prints valgrind's leak summary as "definitely_lost BYTES BLOCKS", "indirectly_lost ...",
# "possibly_lost ...", "still_reachable ...", "error_summary N", "suppressed N" and
# exits with valgrind's status (9 on an error or a definite/indirect leak).
set -uo pipefail

if [ $# -lt 1 ]; then
    echo "usage: $0 BUILD_DIR [SOLVES [CYCLES]]" >&2
    exit 2
fi
HERE="$(cd "$(dirname "$0")" && pwd)"
BUILD="$(cd "$1" && pwd)" || exit 2
SOLVES="${2:-1000}"
CYCLES="${3:-100}"
OUT="${VG_OUT:-$BUILD/valgrind}"
CC="${CC:-gcc}"
CXX="${CXX:-g++}"
mkdir -p "$OUT/obj" || exit 2
OUT="$(cd "$OUT" && pwd)"
[ -f "$BUILD/manifest.json" ] || { echo "run_valgrind: $BUILD is not an nhcodegen build directory" >&2; exit 2; }
command -v valgrind >/dev/null || { echo "run_valgrind: valgrind not found (apt-get install valgrind)" >&2; exit 2; }

FLAGS=(-g -I "$BUILD" -I /usr/include/coin)
OPT=-O2
OPT_FUNCTIONS=-O2
t0=$(date +%s)
# shellcheck source=compile_build.sh
. "$HERE/compile_build.sh"
compile_build "$HERE/leak_driver.c" || { echo "run_valgrind: compilation failed" >&2; exit 2; }
BIN="$OUT/leak_driver"
link_build run_valgrind "$BIN" || exit 2

t0=$(date +%s)
valgrind --tool=memcheck --leak-check=full --show-leak-kinds=definite,indirect,possible \
    --errors-for-leak-kinds=definite,indirect --error-exitcode=9 --track-origins="${VG_TRACK_ORIGINS:-no}" \
    --suppressions="$HERE/valgrind.supp" --gen-suppressions=all --log-file="$OUT/valgrind.log" \
    "$BIN" "$SOLVES" "$CYCLES" >"$OUT/driver.log" 2>&1
rc=$?
echo "run_valgrind: ran $SOLVES solves + $CYCLES init/free cycles in $(( $(date +%s) - t0 )) s"
cat "$OUT/driver.log"
num() { tr -d ',' <<<"$1"; }
leak() { # kind -> "BYTES BLOCKS" (0 0 when valgrind printed no such line: nothing of that kind)
    local line
    line=$(grep -E "^==[0-9]+== +$1: " "$OUT/valgrind.log" | tail -1)
    if [ -z "$line" ]; then echo "0 0"; return; fi
    sed -E 's/.*: +([0-9,]+) bytes in ([0-9,]+) blocks.*/\1 \2/' <<<"$line" | tr -d ','
}
echo "definitely_lost $(leak 'definitely lost')"
echo "indirectly_lost $(leak 'indirectly lost')"
echo "possibly_lost $(leak 'possibly lost')"
echo "still_reachable $(leak 'still reachable')"
echo "error_summary $(sed -nE 's/.*ERROR SUMMARY: ([0-9,]+) errors.*suppressed: ([0-9,]+).*/\1/p' "$OUT/valgrind.log" | tail -1 | tr -d ',')"
echo "suppressed $(sed -nE 's/.*ERROR SUMMARY: .*suppressed: ([0-9,]+).*/\1/p' "$OUT/valgrind.log" | tail -1 | tr -d ',')"
grep -E "^--[0-9]+-- +used_suppression" "$OUT/valgrind.log" | sed 's/^--[0-9]*-- *//' || true
echo "valgrind_exit $rc"
if [ "$rc" -ne 0 ]; then
    echo "run_valgrind: valgrind reported errors or leaks (full log: $OUT/valgrind.log):" >&2
    grep -E "^==[0-9]+== " "$OUT/valgrind.log" | head -80 >&2
fi
exit "$rc"
