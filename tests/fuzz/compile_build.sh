# Sourced by run_fuzz.sh, run_sanitizers.sh and run_valgrind.sh: compile the controller
# sources of a build directory (the generated C, the runtime, the C++ IPOPT adapter; never
# the prebuilt libnhmpc.a, so that sanitizers and valgrind see our code) plus the
# caller's own driver, two compilers at a time. Objects are rebuilt when stale.
#
# The caller sets: BUILD, OUT (objects go to $OUT/obj), CC and CXX, the array FLAGS (flags
# for every object: sanitizers, -g, includes), OPT (optimisation of our code) and
# OPT_FUNCTIONS (of NAME_functions.c, CasADi's straight-line code, which compiles several
# times faster at -O0 and stays instrumented). compile_build DRIVER.c [EXTRA_FLAGS...] then
# fills the array objs, or returns 1 when a compilation failed.
# The controller's name (manifest "name"; nhmpc before --name). The drivers speak the default
# name: for another one, build_name writes $OUT/obj/shim/nhmpc.h and nhmpc_functions.h, which
# include NAME.h / NAME_functions.h and map every nhmpc_X / NHMPC_X they declare onto NAME_X.
build_name() {
    python3 -c 'import json, sys; print(json.load(open(sys.argv[1])).get("name", "nhmpc"))' "$BUILD/manifest.json" 2>/dev/null \
        || echo nhmpc
}
NAME="$(build_name)"
if [ "$NAME" != nhmpc ]; then
    SHIM="$OUT/obj/shim"
    mkdir -p "$SHIM" || return 1
    for pair in "$NAME.h:nhmpc.h" "${NAME}_functions.h:nhmpc_functions.h"; do
        src="${pair%%:*}" dst="${pair##*:}"
        { echo "#include \"$src\""
          grep -ohE "\b(${NAME}|${NAME^^})_[A-Za-z0-9_]+" "$BUILD/$src" | sort -u \
              | sed -E "s/^${NAME}_(.*)/#define nhmpc_\1 ${NAME}_\1/; s/^${NAME^^}_(.*)/#define NHMPC_\1 ${NAME^^}_\1/"
        } >"$SHIM/$dst.new" && { cmp -s "$SHIM/$dst.new" "$SHIM/$dst" && rm -f "$SHIM/$dst.new" || mv "$SHIM/$dst.new" "$SHIM/$dst"; }
    done
    FLAGS=(-I "$SHIM" "${FLAGS[@]}")
fi

compile_one() { # compiler source object flags...
    local cc="$1" src="$2" obj="$3"
    shift 3
    if [ ! -f "$obj" ] || [ "$src" -nt "$obj" ] || [ "$BUILD/$NAME.h" -nt "$obj" ]; then
        "$cc" "$@" "${FLAGS[@]}" -c "$src" -o "$obj"
    fi
}

compile_build() { # driver.c [driver flags...]
    local driver="$1" src base obj p
    shift
    local pids=()
    objs=()
    mkdir -p "$OUT/obj" || return 1
    obj="$OUT/obj/$(basename "${driver%.*}").o"
    objs+=("$obj")
    compile_one "$CC" "$driver" "$obj" "$OPT" -std=c99 "$@" & pids+=($!)
    for src in "$BUILD"/*.c "$BUILD"/*.cpp; do
        [ -f "$src" ] || continue
        base="$(basename "$src")"
        [ "$base" = "main_$NAME.c" ] && continue
        obj="$OUT/obj/${base%.*}.o"
        objs+=("$obj")
        case "$base" in
            "${NAME}_functions.c") compile_one "$CC" "$src" "$obj" "$OPT_FUNCTIONS" -std=c99 & pids+=($!) ;;
            *.cpp) compile_one "$CXX" "$src" "$obj" "$OPT" -std=c++11 & pids+=($!) ;;
            *) compile_one "$CC" "$src" "$obj" "$OPT" -std=c99 & pids+=($!) ;;
        esac
        if [ ${#pids[@]} -ge 2 ]; then wait "${pids[0]}" || return 1; pids=("${pids[@]:1}"); fi
    done
    for p in "${pids[@]}"; do wait "$p" || return 1; done
}

# link_build TOOL BIN [FLAGS...]: link the objects of compile_build into BIN with $CXX (the
# IPOPT adapter is C++) and report "TOOL: built BIN in S s" (S counted from the caller's t0).
link_build() {
    local tool="$1" bin="$2"
    shift 2
    rm -f "$bin"
    "$CXX" "$@" "${objs[@]}" -lipopt -lm -o "$bin" || { echo "$tool: link failed" >&2; return 1; }
    echo "$tool: built $bin in $(( $(date +%s) - t0 )) s"
}
