"""What is in episode stores: steps to finish and returns per collection setting, as Markdown.

    python -m jaxkart.dataset_stats data/lighthouse_paper data/lighthouse_nodrift
    python -m jaxkart.dataset_stats data/lighthouse_hold --by hold_steps:5


One row per (store, controller, drift, noise level): episodes, how many finished, steps of the
finished ones (median, best = fewest, worst), returns (median, best), rescues, and the kart's
top speed (each episode's highest |velocity|: the median and the highest over the episodes;
above the difficulty's top speed only with a boost, such as a held drift's skid bonus), and the
throttle (the executed acceleration: its mean over every step, and the share of steps below
full, under 0.99: a coach lifts to 0 in sharp turns, an MSE head drives at 0.9-0.99). The same
numbers for a whole store are in its last row: the "coach episodes in the dataset" that a
controller trained on it is compared with. `--by KEY[:WIDTH]` splits each setting further by
an episode's meta.json field (numbers binned WIDTH wide: hold_steps:5 puts 0-4, 5-9, ... apart),
for example by the drift-hold exploration's hold length.

`--onsets WIDTH` prints, per store, where along the track its laps start their drifts: for
each WIDTH-metre stretch (by the distance driven, the rewards' sum), the share of the store's
laps with a drift onset there, as executed and (closed-loop stores) by the coach's own labels.
Where a learner skips a drift its data's coach starts, the two columns part.

    python -m jaxkart.dataset_stats data/lighthouse_hold_macro_start data/closed_loop/e2m_r1 \
        --onsets 20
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
        throttle = episode.array("actions")[:, 1]
        m = dict(m, max_speed=float(np.linalg.norm(episode.array("velocity"), axis=-1).max()),
                 throttle_sum=float(throttle.sum()), below_full=int((throttle < 0.99).sum()),
                 action_steps=len(throttle))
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
    steps_all = sum(m["action_steps"] for m in metas)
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
            "throttle_mean": sum(m["throttle_sum"] for m in metas) / steps_all if steps_all else None,
            "below_full": sum(m["below_full"] for m in metas) / steps_all if steps_all else None,
            **({by[0]: key[3]} if by else {})}


def distance_driven(rewards: np.ndarray) -> np.ndarray:
    """Metres driven after each step: the sum of (reward + 1), the reward being progress minus
    one per step."""
    return np.cumsum(np.asarray(rewards, np.float64) + 1.0)


def drift_starts(actions: np.ndarray) -> np.ndarray:
    """bool [T]: the steps that start a drift (drift flag set, its predecessor's not)."""
    drift = np.asarray(actions)[:, 2] > 0.5
    return drift & ~np.r_[False, drift[:-1]]


def drift_onsets(actions: np.ndarray, rewards: np.ndarray, width: float) -> set[int]:
    """The WIDTH-metre stretches (their first metre) where drifts start (`drift_starts`, by
    `distance_driven`)."""
    distance = distance_driven(rewards)
    return {int(distance[s] // width * width) for s in np.flatnonzero(drift_starts(actions))}


def onset_rows(store_dir: str, width: float, min_share: float = 0.1) -> list[dict]:
    """Per stretch of the track: the share of laps starting a drift there, executed and by the
    coach's labels (None where the store holds none); stretches below min_share in both left
    out."""
    executed, labelled, laps, with_labels = defaultdict(int), defaultdict(int), 0, 0
    for episode in episode_store.EpisodeStore(store_dir):
        laps += 1
        rewards = episode.array("rewards")
        for stretch in drift_onsets(episode.array("actions"), rewards, width):
            executed[stretch] += 1
        if "expert_actions" in episode.meta.get("arrays", ()):
            with_labels += 1
            for stretch in drift_onsets(episode.array("expert_actions"), rewards, width):
                labelled[stretch] += 1
    rows = []
    for stretch in sorted(set(executed) | set(labelled)):
        row = {"store": store_dir, "from_m": stretch, "laps": laps,
               "executed": executed[stretch] / laps,
               "coach_labels": labelled[stretch] / with_labels if with_labels else None}
        if max(row["executed"], row["coach_labels"] or 0.0) >= min_share:
            rows.append(row)
    return rows


def onsets_markdown(rows: list[dict], width: float) -> str:
    lines = ["| store | stretch (m) | laps | drift starts there, executed | by the coach's "
             "labels |", "|---|---|---|---|---|"]
    for r in rows:
        label = "-" if r["coach_labels"] is None else f"{r['coach_labels']:.0%}"
        lines.append(f"| {r['store']} | {r['from_m']}-{r['from_m'] + width:g} | {r['laps']} | "
                     f"{r['executed']:.0%} | {label} |")
    return "\n".join(lines)


def markdown(rows: list[dict], by: str | None = None) -> str:
    def fmt(x, digits=1):
        return "-" if x is None else (f"{x:.{digits}f}" if isinstance(x, float) else str(x))

    keys = ["store", "controller", "drift", "noise_level", *([by] if by else []), "episodes",
            "finished", "steps_median", "steps_best", "steps_worst", "return_median",
            "return_best", "rescues", "max_speed_median", "max_speed_max", "throttle_mean",
            "below_full"]
    titles = {"noise_level": "noise", "steps_median": "steps median", "steps_best": "steps best",
              "steps_worst": "steps worst", "return_median": "return median",
              "return_best": "return best", "max_speed_median": "top speed median (m/s)",
              "max_speed_max": "top speed max (m/s)", "throttle_mean": "throttle mean",
              "below_full": "steps below full throttle"}
    lines = ["| " + " | ".join(titles.get(k, k) for k in keys) + " |", "|---" * len(keys) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(fmt(r[k], 3 if k in ("throttle_mean", "below_full") else 1)
                                       for k in keys) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = list(argv if argv is not None else sys.argv[1:])
    by_text, onsets = None, None
    if "--onsets" in args:
        i = args.index("--onsets")
        try:
            onsets = float(args[i + 1])
            if onsets <= 0:
                raise ValueError
        except (IndexError, ValueError):
            print("error: --onsets needs a stretch length in metres > 0, e.g. --onsets 20",
                  file=sys.stderr)
            return 2
        del args[i:i + 2]
    if "--by" in args:
        i = args.index("--by")
        if i + 1 >= len(args):
            print("error: --by needs a meta.json field, e.g. --by hold_steps:5", file=sys.stderr)
            return 2
        by_text = args[i + 1]
        del args[i:i + 2]
    if not args:
        print("usage: python -m jaxkart.dataset_stats STORE [STORE ...] [--by KEY[:WIDTH]] "
              "[--onsets METRES]", file=sys.stderr)
        return 2
    try:
        by = parse_by(by_text)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rows = []
    for store in args:
        try:
            rows += onset_rows(store, onsets) if onsets else store_rows(store, by)
        except FileNotFoundError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    print(onsets_markdown(rows, onsets) if onsets else markdown(rows, by[0] if by else None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
