"""The median-steps figure of a few controllers of an evaluation (its summary.json).

    .venv/bin/python scripts/plot_controllers.py runs/paper/eval/summary.json \
        --controllers coach,coach_drift,ai,DriftModel_k60_e2e_drifton --out key.png

Same bars as evaluate.py's median_steps.png (median, min/max whiskers, dashed coach and AI
lines), in the order given, for a figure that reads at a glance. It imports the installed jaxkart
(scripts/setup.sh installs it: pip install -e .).
"""

from __future__ import annotations

import argparse
import json
import sys

from jaxkart.evaluation import report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("summary", help="an evaluation's summary.json")
    parser.add_argument("--controllers", required=True, help="comma-separated, in plot order")
    parser.add_argument("--key", default="steps", choices=("steps", "return"))
    parser.add_argument("--out", required=True, help="the PNG to write")
    args = parser.parse_args(argv)
    try:
        with open(args.summary) as f:
            summary = json.load(f)
        rows = {row["controller"]: row for row in summary["table"]}
    except (OSError, ValueError, KeyError, TypeError) as error:
        print(f"plot_controllers: error: cannot read {args.summary} as an evaluation's "
              f"summary.json ({error}); give evaluate.py's summary.json", file=sys.stderr)
        return 2
    names = [n.strip() for n in args.controllers.split(",") if n.strip()]
    missing = [n for n in names if n not in rows]
    if not names or missing:
        print(f"plot_controllers: error: not in {args.summary}: {', '.join(missing) or '(none)'};"
              f" it has {', '.join(rows)}", file=sys.stderr)
        return 2
    runs = summary.get("runs_per_controller")
    track = summary.get("protocol", {}).get("track", "")
    label = "steps (lower is faster)" if args.key == "steps" else "return"
    report.plot_bars([rows[n] for n in names], args.key, args.out, label,
                       f"median {args.key}, {runs} runs on {track} (whiskers: min, max)")
    print(f"plot_controllers: wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
