#!/usr/bin/env bash
# Idempotent set-up of the bare-metal target (nhcodegen build --target cortex-m7): Debian's
# gcc-arm-none-eabi (with its binutils: arm-none-eabi-size), newlib for it (libnewlib-arm-none-eabi:
# the hard-float Cortex-M7 multilib and librdimon, semihosting) and qemu-system-arm (the MPS2 AN500
# board that runs the image). Then a check: a probe image prints through semihosting under qemu
# (its FPU reporting double precision) and its instruction count (-icount shift=0, see baremetal/board.h) is the same in two runs.
# Safe to run again: installed packages are skipped; the check takes about a second.
set -euo pipefail
cd "$(dirname "$0")/.."

PACKAGES=(gcc-arm-none-eabi binutils-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm)
SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
say() { echo "setup-cortex-m7: $*"; }

missing=()
for pkg in "${PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
    say "apt-get update"
    $SUDO apt-get update -qq
    say "installing Debian packages: ${missing[*]}"
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi
qemu-system-arm -machine help | grep -q '^mps2-an500 ' || { echo "setup-cortex-m7: error: qemu-system-arm has no mps2-an500 machine" >&2; exit 1; }

# ---- check: start-up, linker script, FPU, semihosting and the counter on the emulated board ----
probe=$(mktemp -d)
trap 'rm -rf "$probe"' EXIT
cat > "$probe/probe.c" <<'C'
#include <math.h>
#include <stdio.h>
#include "board.h"
int main(void)
{
    volatile double x = 0.5;
    uint32_t t0;
    int i;
    board_init();
    t0 = board_ticks();
    for (i = 0; i < 1000; ++i) x = sin(x) + 0.5;
    /* MVFR0[11:8] = 2: the FPU does double precision (FPv5-D16) */
    printf("probe %.6f %lu dp%lu\n", x, (unsigned long)board_instructions(t0, board_ticks()),
           (unsigned long)((*(volatile uint32_t *)0xE000EF40u >> 8) & 0xFu));
    return 0;
}
C
arm-none-eabi-gcc -mcpu=cortex-m7 -mfpu=fpv5-d16 -mfloat-abi=hard -mthumb -O2 -std=c99 -Wall -Wextra -Werror \
    -Ibaremetal "$probe/probe.c" baremetal/board.c baremetal/startup.c -Tbaremetal/mps2_an500.ld --specs=rdimon.specs \
    -lm -o "$probe/probe.elf"
run() { timeout 60 qemu-system-arm -M mps2-an500 -display none -monitor none -serial none \
    -semihosting-config enable=on,target=native -icount shift=0,sleep=off -kernel "$probe/probe.elf"; }
first=$(run); second=$(run)
case "$first" in
    "probe "*" dp2") ;;
    *) echo "setup-cortex-m7: error: the probe image printed '$first' under qemu-system-arm -M mps2-an500" >&2; exit 1 ;;
esac
[ "$first" = "$second" ] || { echo "setup-cortex-m7: error: two runs counted differently ('$first', '$second')" >&2; exit 1; }
say "ready: arm-none-eabi-gcc $(arm-none-eabi-gcc -dumpversion), $(qemu-system-arm --version | head -n 1); probe: ${first#probe }"
