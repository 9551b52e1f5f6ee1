"""The paper's dataset: 150 rendered episodes of lighthouse by the aim-point coach.

Drift on and drift off, each 15 without noise, 30 with medium and 30 with high noise.

    python collect.py --config configs/collect_paper.py
"""

from configs import collect_small


def get_config():
    config = collect_small.get_config()
    config.store = "data/lighthouse_paper"
    config.base_seed = 10_000
    config.schedule = [
        dict(controller="coach", drift=drift, noise_level=level, episodes=count)
        for drift in (True, False)
        for level, count in ((0.0, 15), (0.5, 30), (1.0, 30))
    ]
    return config
