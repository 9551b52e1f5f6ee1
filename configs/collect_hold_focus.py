"""The drift coach with drift-hold exploration focused where its laps are fast: 150 rendered
episodes of lighthouse, each drift held U{10..24} steps (then none for U{0..20}).

The range comes from the first hold data's own laps (`python -m jaxkart.dataset_stats
data/lighthouse_hold --by hold_steps:5`, docs/closed_loop.md): holds shorter than 10 steps never
earn the skid bonus (top speed 15 m/s, medians of 605-609 steps), and each of the 8 laps of
that data below 583 steps held its drifts 11 to 23 steps. It is a second draw of the
exploration, narrowed by the returns the first one found (a cross-entropy step over the hold
length); the steer, acceleration, brake and drift onsets stay the paper's heuristic with its
noise levels (30 without noise, 60 medium, 60 high). Race seeds 26_000 + i (no evaluation uses
them).

    python collect.py --config configs/collect_hold_focus.py
"""

from configs import collect_drift_hold, collect_small

DRIFT_HOLD_MIN, DRIFT_HOLD = 10, 24


def get_config():
    config = collect_small.get_config()
    config.store = "data/lighthouse_hold_focus"
    config.base_seed = 26_000
    config.schedule = collect_drift_hold.hold_schedule(DRIFT_HOLD, drift_hold_min=DRIFT_HOLD_MIN)
    return config
