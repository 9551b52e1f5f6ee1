"""The drift coach with the DT's drift macro itself: 150 rendered episodes of lighthouse, each
drift held 16 steps, then none for 6 (dt.MACRO), at the paper's noise levels (30 without noise,
60 medium, 60 high). The first hold sets drew the cooldown per episode, U{0..20}; after a hold
their data mostly says "no drift", even where the heuristic starts one, so a DT trained on them
skips those drifts (docs/closed_loop.md, session 13). Here every episode drives one style, the
one the DT drives with. Race seeds 27_000 + i (no evaluation uses them).

    python collect.py --config configs/collect_hold_macro.py
"""

from configs import collect_drift_hold, collect_small
from jaxkart import controllers

HOLD, COOLDOWN = controllers.DRIFT_MACRO  # configs/lighthouse/dt.py's MACRO


def get_config():
    config = collect_small.get_config()
    config.store = "data/lighthouse_hold_macro"
    config.base_seed = 27_000
    config.schedule = collect_drift_hold.hold_schedule(HOLD, drift_hold_min=HOLD,
                                                       drift_cooldown=COOLDOWN)
    return config
