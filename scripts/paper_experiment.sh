#!/usr/bin/env bash
# The paper's experiment, configs/lighthouse/paper.py (resumable): `--list` its stages,
# `--dry_run` its commands, stage names to run only those; then scripts/paper_results.sh.
cd "$(dirname "$0")/.." && exec .venv/bin/python -m jaxkart.experiment configs/lighthouse/paper.py "$@"
