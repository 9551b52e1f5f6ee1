"""Any two rows of an evaluation, run by run: a model against its control, or two rounds.

    python -m jaxkart.evaluation.pairs runs/closed_loop/eval FullModel_s0:BC_s0 A:B ...

evaluate.py's report pairs every row with the coaches only. This reads an evaluation's
runs.csv (evaluate.py --out, or a merged report) and prints, for each CONTROLLER:REFERENCE,
the runs where the controller was faster, tied and slower, the median and mean difference in
steps and the two-sided exact sign test's p (ties dropped), as the report's paired table does.
"""

from __future__ import annotations

import argparse
import sys

from jaxkart.evaluation import merge, report
from jaxkart.evaluation.protocol import UNPERTURBED, EvaluationError


def table(path, pairs: list[str]) -> list[dict]:
    """The paired rows of `pairs` ("A:B") in the evaluation at `path`."""
    _, rows = merge.read_report(path)
    records = [r for r in map(merge._typed, rows) if r["run"] != UNPERTURBED]
    names = {r["controller"] for r in records}
    out = []
    for spec in pairs:
        name, sep, reference = spec.partition(":")
        if not sep or not name or not reference:
            raise EvaluationError(f"{spec!r} is not CONTROLLER:REFERENCE (two row names)")
        missing = [n for n in (name, reference) if n not in names]
        if missing:
            raise EvaluationError(f"{path} has no row {', '.join(missing)}; its rows: "
                                  f"{', '.join(sorted(names))}")
        row = report.pair(records, name, reference)
        if row is None:
            raise EvaluationError(f"{name} and {reference} share no run (same seed and start)")
        out.append(row)
    return out


def markdown(rows: list[dict]) -> str:
    lines = ["| Controller | Reference | Runs | Faster | Tied | Slower | Median difference | "
             "Mean difference | p |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['controller']} | {r['reference']} | {r['pairs']} | {r['faster']} | "
                     f"{r['tied']} | {r['slower']} | {r['median_difference']:g} | "
                     f"{r['mean_difference']:.2f} | {r['sign_test_p']:.3g} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("evaluation", help="an evaluation's output directory (its runs.csv)")
    parser.add_argument("pairs", nargs="+", help="CONTROLLER:REFERENCE, two row names")
    args = parser.parse_args(argv)
    try:
        rows = table(args.evaluation, args.pairs)
    except EvaluationError as e:
        sys.exit(f"pairs: error: {e}")
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
