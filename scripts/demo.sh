#!/usr/bin/env bash
# Fresh machine to report: install into .venv, generate the synthetic world, train the demo,
# evaluate against the baselines, write runs/demo/report.md. Extra arguments go to the demo.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/pip install -q -U pip
.venv/bin/pip install -q -e ".[dev]"
.venv/bin/python -m drivefuture_jax.runs.demo --out runs/demo "$@"
