#!/usr/bin/env bash
# The test suite: set up, then run every test.
set -euo pipefail
cd "$(dirname "$0")"
bash scripts/setup.sh
bash scripts/setup-aarch64.sh   # cross tools and arm64 sysroot: the aarch64 tests run, not skip
bash scripts/setup-cortex-m7.sh  # arm-none-eabi-gcc, newlib, qemu-system-arm: the bare-metal tests run, not skip
# one pytest worker per core; a test file stays on one worker (its fixtures are built once)
exec .venv/bin/python -m pytest -q -n auto --dist loadfile "$@"
