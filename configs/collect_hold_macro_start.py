"""The drift coach with the DT's drift macro, from the evaluation protocol's kind of start:
150 rendered episodes of lighthouse, each drift held 16 steps, then none for 6 (dt.MACRO),
each episode starting with 1-15 steps of random steering drawn from its seed (the protocol's
start perturbation, jaxkart.evaluation.protocol.perturbation), 90 without noise and 60 at
medium noise.

configs/collect_hold_macro.py drives its 30 noiseless episodes from the same start, so they are
one lap 30 times (574 steps each); a DT evaluated by the protocol starts from a perturbed kart.
Here the noiseless coach's laps differ by their start, and they cover the states the protocol
starts from. Race seeds 28_000 + i (no evaluation uses them).

    python collect.py --config configs/collect_hold_macro_start.py
"""

from configs import collect_small
from configs.collect_hold_macro import COOLDOWN, HOLD

PERTURB_MAX_STEPS = 15  # jaxkart.evaluation.protocol.Protocol's perturb_max_steps


def get_config():
    config = collect_small.get_config()
    config.store = "data/lighthouse_hold_macro_start"
    config.base_seed = 28_000
    config.schedule = [dict(controller="coach", drift=True, noise_level=level, drift_hold=HOLD,
                            drift_hold_min=HOLD, drift_cooldown=COOLDOWN,
                            perturb_max_steps=PERTURB_MAX_STEPS, episodes=count)
                       for level, count in ((0.0, 90), (0.5, 60))]
    return config
