#!/usr/bin/env bash
# Idempotent set-up of the 64-bit ARM Linux target (nhcodegen build --target aarch64-linux-gnu):
#   1. host tools from Debian: the cross compilers (gcc- and g++-aarch64-linux-gnu, with their
#      binutils, aarch64-linux-gnu-size among them) and qemu-user (qemu-aarch64) to run the result;
#   2. an arm64 sysroot unpacked from Debian's arm64 .deb files (IPOPT 3.11 and its runtime:
#      MUMPS, Scotch, BLAS, LAPACK, gfortran, libstdc++, glibc) into a directory of our own.
#      Nothing arm64 is installed into the system: coinor-libipopt1v5 is not Multi-Arch, so
#      it could not sit beside the native one anyway. dpkg only learns that arm64 exists
#      (dpkg --add-architecture arm64) so that apt-get can download its packages.
#
# The sysroot is $NHMPC_SYSROOT, by default ${XDG_CACHE_HOME:-~/.cache}/nhcodegen/sysroot-aarch64;
# nhcodegen, cmake/aarch64-linux-gnu.cmake and the tests look in the same place.
# Safe to run again: every step skips what is already there.
set -euo pipefail
cd "$(dirname "$0")/.."

SYSROOT="${NHMPC_SYSROOT:-${XDG_CACHE_HOME:-$HOME/.cache}/nhcodegen/sysroot-aarch64}"
TRIPLE=aarch64-linux-gnu
HOST_PACKAGES=(gcc-aarch64-linux-gnu g++-aarch64-linux-gnu binutils-aarch64-linux-gnu qemu-user file)
# arm64 packages of the sysroot: the IPOPT headers and library, its whole run-time closure
# (checked below), and the C library the cross compiler links against inside the sysroot
SYSROOT_PACKAGES=(
    coinor-libipopt-dev coinor-libipopt1v5 libmumps-seq-5.5 libscotch-7.0 libblas3 liblapack3
    libgfortran5 libstdc++6 libgcc-s1 zlib1g libbz2-1.0 liblzma5
    libc6 libc6-dev linux-libc-dev libcrypt1 libcrypt-dev
)
SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
say() { echo "setup-aarch64: $*"; }
updated=0
apt_update() { if [ "$updated" -eq 0 ]; then say "apt-get update"; $SUDO apt-get update -qq; updated=1; fi; }

# ---- 1. host tools --------------------------------------------------------------------
missing=()
for pkg in "${HOST_PACKAGES[@]}"; do
    if [ "$pkg" = qemu-user ] && { command -v qemu-aarch64 || command -v qemu-aarch64-static; } >/dev/null 2>&1; then
        continue  # qemu-user-static serves as well
    fi
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
    apt_update
    say "installing Debian packages: ${missing[*]}"
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi

# ---- 2. the arm64 sysroot -------------------------------------------------------------
STAMPS="$SYSROOT/.nhcodegen"
DEBS="$SYSROOT/.debs"
if [ "$(cat "$STAMPS/complete" 2>/dev/null)" = "${SYSROOT_PACKAGES[*]}" ]; then
    say "sysroot $SYSROOT is complete, nothing to do"
    exit 0
fi
mkdir -p "$STAMPS/packages" "$DEBS"
if ! dpkg --print-foreign-architectures | grep -qx arm64; then
    say "dpkg --add-architecture arm64 (package lists only; nothing arm64 is installed)"
    $SUDO dpkg --add-architecture arm64
    updated=0
    apt_update
fi
for pkg in "${SYSROOT_PACKAGES[@]}"; do
    [ -f "$STAMPS/packages/$pkg" ] && continue
    deb=$(ls "$DEBS/${pkg}_"*_arm64.deb 2>/dev/null | head -n 1 || true)
    if [ -z "$deb" ]; then
        # apt-get download writes into the current directory; as root it warns about the
        # _apt sandbox unless that user may write there
        chown _apt "$DEBS" 2>/dev/null || true
        if ! (cd "$DEBS" && apt-get download -qq "$pkg:arm64" 2>/dev/null); then
            apt_update
            (cd "$DEBS" && apt-get download -qq "$pkg:arm64")
        fi
        deb=$(ls "$DEBS/${pkg}_"*_arm64.deb | head -n 1)
    fi
    say "unpacking $(basename "$deb")"
    dpkg-deb -x "$deb" "$SYSROOT"
    basename "$deb" > "$STAMPS/packages/$pkg"
done

# dpkg-deb -x runs no maintainer scripts: make what update-alternatives would have made
# (libblas.so.3 and liblapack.so.3 point at the reference implementations) ...
LIBDIR="$SYSROOT/usr/lib/$TRIPLE"
for lib in blas lapack; do
    for so in "lib$lib.so.3" "lib$lib.so"; do
        if [ -e "$LIBDIR/$lib/$so" ] && [ ! -e "$LIBDIR/$so" ]; then ln -sfn "$lib/$so" "$LIBDIR/$so"; fi
    done
done
# ... and turn absolute symbolic links into relative ones, so they resolve inside the sysroot
while IFS= read -r -d '' link; do
    target=$(readlink "$link")
    case "$target" in
        /*) ln -sfn "$(realpath -m --relative-to="$(dirname "$link")" "$SYSROOT$target")" "$link" ;;
    esac
done < <(find "$SYSROOT" -path "$DEBS" -prune -o -type l -print0)

# ---- 3. check: every library the IPOPT closure needs is in the sysroot, and a program ----
#         linked against it runs under qemu
READELF="$TRIPLE-readelf"
search=("$SYSROOT/lib/$TRIPLE" "$LIBDIR" "$SYSROOT/usr/lib" "$SYSROOT/lib" "$LIBDIR/blas" "$LIBDIR/lapack")
find_lib() { local d; for d in "${search[@]}"; do [ -e "$d/$1" ] && { echo "$d/$1"; return 0; }; done; return 1; }
todo=("$SYSROOT/usr/lib/libipopt.so.1"); seen=" "; absent=()
while [ ${#todo[@]} -gt 0 ]; do
    file="${todo[0]}"; todo=("${todo[@]:1}")
    for need in $("$READELF" -d "$file" | sed -n 's/.*(NEEDED).*\[\(.*\)\]/\1/p'); do
        case "$seen" in *" $need "*) continue ;; esac
        seen="$seen$need "
        if path=$(find_lib "$need"); then todo+=("$path"); else absent+=("$need"); fi
    done
done
if [ ${#absent[@]} -gt 0 ]; then
    echo "setup-aarch64: error: the sysroot lacks ${absent[*]} (needed by libipopt.so.1); add its package to SYSROOT_PACKAGES" >&2
    exit 1
fi
[ -f "$SYSROOT/usr/include/coin/IpStdCInterface.h" ] || { echo "setup-aarch64: error: no IpStdCInterface.h in $SYSROOT" >&2; exit 1; }

QEMU=$(command -v qemu-aarch64 || command -v qemu-aarch64-static)
probe=$(mktemp -d)
trap 'rm -rf "$probe"' EXIT
cat > "$probe/probe.c" <<'EOF'
#include <stdio.h>
#include "IpStdCInterface.h"
/* min (x - 0.25)^2 on [0, 1]: exercises IPOPT, MUMPS, BLAS and LAPACK */
static Bool f(Index n, Number *x, Bool nx, Number *v, UserDataPtr u) { (void)n; (void)nx; (void)u; *v = (x[0] - 0.25) * (x[0] - 0.25); return TRUE; }
static Bool gf(Index n, Number *x, Bool nx, Number *g, UserDataPtr u) { (void)n; (void)nx; (void)u; g[0] = 2.0 * (x[0] - 0.25); return TRUE; }
static Bool g(Index n, Number *x, Bool nx, Index m, Number *v, UserDataPtr u) { (void)n; (void)x; (void)nx; (void)m; (void)v; (void)u; return TRUE; }
static Bool jg(Index n, Number *x, Bool nx, Index m, Index ne, Index *r, Index *c, Number *v, UserDataPtr u)
{ (void)n; (void)x; (void)nx; (void)m; (void)ne; (void)r; (void)c; (void)v; (void)u; return TRUE; }
static Bool h(Index n, Number *x, Bool nx, Number s, Index m, Number *l, Bool nl, Index ne, Index *r, Index *c, Number *v, UserDataPtr u)
{
    (void)n; (void)x; (void)nx; (void)m; (void)l; (void)nl; (void)ne; (void)u;
    if (v == NULL) { r[0] = 0; c[0] = 0; } else { v[0] = 2.0 * s; }
    return TRUE;
}
int main(void)
{
    Number xl[1] = {0.0}, xu[1] = {1.0}, x[1] = {0.9}, obj = 0.0;
    IpoptProblem p = CreateIpoptProblem(1, xl, xu, 0, NULL, NULL, 0, 1, 0, f, g, gf, jg, h);
    int status;
    AddIpoptIntOption(p, "print_level", 0);
    AddIpoptStrOption(p, "sb", "yes");
    status = IpoptSolve(p, x, NULL, &obj, NULL, NULL, NULL, NULL);
    FreeIpoptProblem(p);
    printf("ipopt %s\n", status == 0 && x[0] > 0.2499 && x[0] < 0.2501 ? "ok" : "failed");
    return status;
}
EOF
"$TRIPLE-gcc" --sysroot="$SYSROOT" -std=c99 -I"$SYSROOT/usr/include/coin" "$probe/probe.c" -o "$probe/probe" \
    -L"$SYSROOT/usr/lib" -Wl,-rpath-link,"$SYSROOT/usr/lib:$LIBDIR:$SYSROOT/lib/$TRIPLE" -lipopt -lm
if [ "$("$QEMU" -L "$SYSROOT" "$probe/probe")" != "ipopt ok" ]; then
    echo "setup-aarch64: error: a program linked against the arm64 IPOPT does not run under $QEMU -L $SYSROOT" >&2
    exit 1
fi
echo "${SYSROOT_PACKAGES[*]}" > "$STAMPS/complete"  # a changed package list redoes the check
say "sysroot ready: $SYSROOT ($(du -sh --exclude=.debs "$SYSROOT" | cut -f1)); $TRIPLE-gcc $("$TRIPLE-gcc" -dumpversion), $("$QEMU" --version | head -n 1)"
