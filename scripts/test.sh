#!/usr/bin/env bash
# The whole test suite (unit tests, doctests, notebooks) on CPU.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/setup_env.sh
python -m pytest -q "$@"
