#!/usr/bin/env bash
# The test suite: lint, then pytest. Run from a set-up checkout (scripts/setup.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
. .venv/bin/activate
ruff check drivebet data_tools eval tests
python -m pytest tests "$@"
