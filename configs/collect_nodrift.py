"""The paper's separate no-drift dataset (NoDriftModel): 150 episodes, 30 / 60 / 60.

    python collect.py --config configs/collect_nodrift.py
"""

from configs import collect_small


def get_config():
    config = collect_small.get_config()
    config.store = "data/lighthouse_nodrift"
    config.base_seed = 20_000
    config.schedule = [
        dict(controller="coach", drift=False, noise_level=level, episodes=count)
        for level, count in ((0.0, 30), (0.5, 60), (1.0, 60))
    ]
    return config
