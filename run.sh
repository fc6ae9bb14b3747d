#!/usr/bin/env bash
# The main job: set up, then run the default controller end to end and report.
set -euo pipefail
cd "$(dirname "$0")"
bash scripts/setup.sh
exec .venv/bin/python -m nhcodegen.main_job "$@"
