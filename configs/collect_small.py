"""The small default collection: 8 rendered laps of lighthouse: the coach (drift on and off, three
noise levels) and the game AI.

    python collect.py --config configs/collect_small.py
"""

import ml_collections


def get_config():
    config = ml_collections.ConfigDict()
    config.store = "data/lighthouse_small"  # episode store directory (created)
    config.track = "lighthouse"  # any track of jaxkart.env.list_tracks()
    config.laps = 1  # laps per episode
    config.max_steps = 1500  # truncate an episode after this many steps (reference: 1500)
    config.render = True  # store images (the models need them)
    config.difficulty = 0  # race difficulty: AI level and every kart's top speed (paper: 0)
    config.base_seed = 0  # episode i uses race/noise seed base_seed + i
    config.workers = 0  # worker processes, one game each (0: one per core)
    # Groups of episodes, in order: controller "coach" (drift, noise_level 0 / 0.5 / 1) or "ai".
    config.schedule = [
        dict(controller="coach", drift=drift, noise_level=level, episodes=1)
        for drift in (True, False)
        for level in (0.0, 0.5, 1.0)
    ] + [dict(controller="ai", episodes=2)]
    return config
