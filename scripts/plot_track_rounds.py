"""One figure of a model's rounds on several tracks: finish rate and median steps (as a share of
the game AI's in the same evaluation) per round, one line per track.

    .venv/bin/python scripts/plot_track_rounds.py \
        --series dt5=runs/tracks/five_tracks/screen:DriftModel_5tracks_dt5 \
        --series d1=runs/tracks/five_dagger/screen:DriftModel_5tracks_d1 \
        --tracks lighthouse,zengarden,snowtuxpeak,candela_city,fortmagma --out rounds.png

Each --series is LABEL=EVALS:CONTROLLER, EVALS a directory of per-track evaluations
(<EVALS>/<track>/summary.json, as jaxkart.track_report reads), in round order. A lap that did
not finish counts at the time limit, so a median at the limit means most laps were lost. It
imports the installed jaxkart (scripts/setup.sh installs it: pip install -e .).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from jaxkart import fileio, track_report


def read_series(specs: list[str], tracks: list[str]) -> list[tuple[str, dict[str, dict]]]:
    """[(label, {track: {"finish_rate", "vs_ai"}})], from jaxkart.track_report's rows of each
    series' evaluations; ValueError with a one-line reason."""
    out = []
    for spec in specs:
        label, eq, rest = spec.partition("=")
        evals, colon, controller = rest.rpartition(":")
        if not (eq and colon and label and evals and controller):
            raise ValueError(f"--series {spec!r}: give LABEL=EVALS_DIR:CONTROLLER")
        try:
            summaries = track_report.read_tracks(Path(evals))
            missing = [t for t in tracks if t not in summaries]
            if missing:
                raise ValueError(f"no {missing[0]}/summary.json under {evals}: evaluate "
                                 f"{missing[0]} into it first")
            table = track_report.rows({t: summaries[t] for t in tracks}, set())
        except SystemExit as error:
            raise ValueError(str(error).removeprefix("error: ")) from None
        except (KeyError, TypeError) as error:
            raise ValueError(f"cannot read the summary.json files under {evals} as "
                             f"evaluations' ({error!r})") from None
        cells = {r["track"]: {"finish_rate": r["finish_rate"], "vs_ai": r["vs_ai"]}
                 for r in table if r["controller"] == controller}
        for track in tracks:
            if track not in cells or cells[track]["vs_ai"] is None:
                has = [r["controller"] for r in summaries[track]["table"]]
                raise ValueError(f"{evals}/{track}/summary.json has no "
                                 f"{'ai' if track in cells else controller} row; it has "
                                 f"{', '.join(has)}")
        out.append((label, cells))
    return out


def plot(series, tracks: list[str], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [label for label, _ in series]
    fig, (left, right) = plt.subplots(1, 2, figsize=(10.5, 4.0), dpi=110)
    for track in tracks:
        left.plot(labels, [cells[track]["finish_rate"] for _, cells in series], "o-",
                  label=track)
        right.plot(labels, [cells[track]["vs_ai"] for _, cells in series], "o-", label=track)
    left.set_ylim(-0.05, 1.05)
    left.set_ylabel("finish rate")
    left.set_title("laps finished")
    right.axhline(1.0, color="tab:red", linestyle="--", linewidth=1, label="game AI")
    right.set_ylabel("median steps / the AI's (lower is faster)")
    right.set_title("median steps against the game AI")
    right.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.005, 1.0), frameon=False)
    fig.tight_layout()
    fileio.save_figure(fig, path, format="png")
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--series", action="append", required=True,
                        help="LABEL=EVALS_DIR:CONTROLLER, one per round, in order")
    parser.add_argument("--tracks", required=True, help="comma-separated tracks")
    parser.add_argument("--out", required=True, help="the PNG to write")
    args = parser.parse_args(argv)
    tracks = [t for t in args.tracks.split(",") if t]
    try:
        series = read_series(args.series, tracks)
    except ValueError as error:
        print(f"plot_track_rounds: error: {error}", file=sys.stderr)
        return 2
    plot(series, tracks, args.out)
    print(f"plot_track_rounds: wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
