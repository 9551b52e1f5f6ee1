"""The drift coach with drift-hold exploration: 150 rendered episodes of lighthouse.

The paper's coach (drift on) with its noise levels (30 without noise, 60 medium, 60 high), and
each drift it starts held for U{1..30} steps, then none for U{0..20} (controllers.Coach's
drift_hold). The heuristic alone lets go of its drifts before the game's skid bonus builds up,
so none of the paper's data is ever faster than the top speed; held drifts are. Race seeds
25_000 + i (no evaluation uses them).

    python collect.py --config configs/collect_drift_hold.py
"""

from configs import collect_small

DRIFT_HOLD = 30


def hold_schedule(drift_hold: int, **hold) -> list[dict]:
    """The drift coach at the paper's noise levels (30 without noise, 60 medium, 60 high), its
    drifts held U{1..drift_hold} steps (hold: more coach options, e.g. drift_hold_min)."""
    return [dict(controller="coach", drift=True, noise_level=level, drift_hold=drift_hold,
                 episodes=count, **hold)
            for level, count in ((0.0, 30), (0.5, 60), (1.0, 60))]


def get_config():
    config = collect_small.get_config()
    config.store = "data/lighthouse_hold"
    config.base_seed = 25_000
    config.schedule = hold_schedule(DRIFT_HOLD)
    return config
