"""What is in episode stores: steps to finish and returns per collection setting, as Markdown.

    python -m jaxkart.dataset_stats data/lighthouse_paper data/lighthouse_nodrift

One row per (store, controller, drift, noise level): episodes, how many finished, steps of the
finished ones (median, best = fewest, worst), returns (median, best), rescues, and the kart's
top speed (each episode's highest |velocity|: the median and the highest over the episodes;
above the difficulty's top speed only with a boost, such as a held drift's skid bonus). The same
numbers for a whole store are in its last row: the "coach episodes in the dataset" that a
controller trained on it is compared with.
"""

from __future__ import annotations

import statistics
import sys
from collections import defaultdict

import numpy as np

from jaxkart import episode_store


def store_rows(store_dir: str) -> list[dict]:
    """Rows of one store: one per setting, then the store as a whole ("all")."""
    groups = defaultdict(list)
    for episode in episode_store.EpisodeStore(store_dir):
        m = episode.meta
        m = dict(m, max_speed=float(np.linalg.norm(episode.array("velocity"), axis=-1).max()))
        groups[(m.get("controller"), m.get("drift"), m.get("noise_level"))].append(m)
    rows = [_row(store_dir, key, metas) for key, metas in sorted(groups.items(), key=str)]
    rows.append(_row(store_dir, ("all", None, None), [m for ms in groups.values() for m in ms]))
    return rows


def _row(store_dir, key, metas) -> dict:
    controller, drift, noise = key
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
            "max_speed_max": max(speeds) if speeds else None}


def markdown(rows: list[dict]) -> str:
    def fmt(x, digits=1):
        return "-" if x is None else (f"{x:.{digits}f}" if isinstance(x, float) else str(x))

    lines = ["| store | controller | drift | noise | episodes | finished | steps median | "
             "steps best | steps worst | return median | return best | rescues | "
             "top speed median (m/s) | top speed max (m/s) |",
             "|---" * 14 + "|"]
    for r in rows:
        lines.append("| " + " | ".join(fmt(r[k]) for k in (
            "store", "controller", "drift", "noise_level", "episodes", "finished",
            "steps_median", "steps_best", "steps_worst", "return_median", "return_best",
            "rescues", "max_speed_median", "max_speed_max")) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    stores = (argv if argv is not None else sys.argv[1:])
    if not stores:
        print("usage: python -m jaxkart.dataset_stats STORE [STORE ...]", file=sys.stderr)
        return 2
    rows = []
    for store in stores:
        try:
            rows += store_rows(store)
        except FileNotFoundError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
