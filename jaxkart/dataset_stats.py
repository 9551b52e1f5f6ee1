"""What is in episode stores: steps to finish and returns per collection setting, as Markdown.

    python -m jaxkart.dataset_stats data/lighthouse_paper data/lighthouse_nodrift
    python -m jaxkart.dataset_stats data/lighthouse_hold --by hold_steps:5


One row per (store, controller, drift, noise level): episodes, how many finished, steps of the
finished ones (median, best = fewest, worst), returns (median, best), rescues, and the kart's
top speed (each episode's highest |velocity|: the median and the highest over the episodes;
above the difficulty's top speed only with a boost, such as a held drift's skid bonus). The same
numbers for a whole store are in its last row: the "coach episodes in the dataset" that a
controller trained on it is compared with. `--by KEY[:WIDTH]` splits each setting further by
an episode's meta.json field (numbers binned WIDTH wide: hold_steps:5 puts 0-4, 5-9, ... apart),
for example by the drift-hold exploration's hold length.
"""

from __future__ import annotations

import statistics
import sys
from collections import defaultdict

import numpy as np

from jaxkart import episode_store


def parse_by(text: str | None) -> tuple[str, int] | None:
    """"hold_steps:5" -> ("hold_steps", 5); "round" -> ("round", 0); None -> None."""
    if not text:
        return None
    key, _, width = text.partition(":")
    if not key or (width and (not width.isdigit() or int(width) < 1)):
        raise ValueError(f"--by takes a meta.json field and an optional bin width, e.g. "
                         f"hold_steps:5 or round, not {text!r}")
    return key, int(width or 0)


def _bin(value, width: int):
    if value is None or not width or not isinstance(value, (int, float)):
        return value
    low = int(value) // width * width
    return f"{low}-{low + width - 1}"


def store_rows(store_dir: str, by: tuple[str, int] | None = None) -> list[dict]:
    """Rows of one store: one per setting (and `by` value), then the store as a whole."""
    groups = defaultdict(list)
    for episode in episode_store.EpisodeStore(store_dir):
        m = episode.meta
        m = dict(m, max_speed=float(np.linalg.norm(episode.array("velocity"), axis=-1).max()))
        key = (m.get("controller"), m.get("drift"), m.get("noise_level"))
        groups[key + ((_bin(m.get(by[0]), by[1]),) if by else ())].append(m)
    rows = [_row(store_dir, key, metas, by) for key, metas in
            sorted(groups.items(), key=lambda kv: [_order(x) for x in kv[0]])]
    everything = ("all", None, None) + ((None,) if by else ())
    rows.append(_row(store_dir, everything, [m for ms in groups.values() for m in ms], by))
    return rows


def _order(x):
    """Sort key of a group's field: numbers and bins ("6-10") by value, then the rest."""
    if isinstance(x, (int, float)) and not isinstance(x, bool):
        return (0, float(x), "")
    if isinstance(x, str) and x.split("-")[0].isdigit():
        return (0, float(x.split("-")[0]), x)
    return (1, 0.0, str(x))


def _row(store_dir, key, metas, by=None) -> dict:
    controller, drift, noise = key[:3]
    finished = [m for m in metas if m.get("finished")]
    steps = [int(m["steps"]) for m in finished]
    returns = [float(m["return"]) for m in metas]
    speeds = [m["max_speed"] for m in metas]
    return {"store": store_dir, "controller": controller, "drift": drift, "noise_level": noise,
            "episodes": len(metas), "finished": len(finished),
            "steps_median": statistics.median(steps) if steps else None,
            "steps_best": min(steps) if steps else None,
            "steps_worst": max(steps) if steps else None,
            "return_median": statistics.median(returns) if returns else None,
            "return_best": max(returns) if returns else None,
            "rescues": sum(int(m.get("rescues", 0)) for m in metas),
            "max_speed_median": statistics.median(speeds) if speeds else None,
            "max_speed_max": max(speeds) if speeds else None,
            **({by[0]: key[3]} if by else {})}


def markdown(rows: list[dict], by: str | None = None) -> str:
    def fmt(x, digits=1):
        return "-" if x is None else (f"{x:.{digits}f}" if isinstance(x, float) else str(x))

    keys = ["store", "controller", "drift", "noise_level", *([by] if by else []), "episodes",
            "finished", "steps_median", "steps_best", "steps_worst", "return_median",
            "return_best", "rescues", "max_speed_median", "max_speed_max"]
    titles = {"noise_level": "noise", "steps_median": "steps median", "steps_best": "steps best",
              "steps_worst": "steps worst", "return_median": "return median",
              "return_best": "return best", "max_speed_median": "top speed median (m/s)",
              "max_speed_max": "top speed max (m/s)"}
    lines = ["| " + " | ".join(titles.get(k, k) for k in keys) + " |", "|---" * len(keys) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(fmt(r[k]) for k in keys) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = list(argv if argv is not None else sys.argv[1:])
    by_text = None
    if "--by" in args:
        i = args.index("--by")
        if i + 1 >= len(args):
            print("error: --by needs a meta.json field, e.g. --by hold_steps:5", file=sys.stderr)
            return 2
        by_text = args[i + 1]
        del args[i:i + 2]
    if not args:
        print("usage: python -m jaxkart.dataset_stats STORE [STORE ...] [--by KEY[:WIDTH]]",
              file=sys.stderr)
        return 2
    try:
        by = parse_by(by_text)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rows = []
    for store in args:
        try:
            rows += store_rows(store, by)
        except FileNotFoundError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    print(markdown(rows, by[0] if by else None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
