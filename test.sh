#!/usr/bin/env bash
# The test suite: set up, then run every test.
set -euo pipefail
cd "$(dirname "$0")"
bash scripts/setup.sh
bash scripts/setup-aarch64.sh   # cross tools and arm64 sysroot: the aarch64 tests run, not skip
exec .venv/bin/python -m pytest -q "$@"
