"""Stage: one training track's coach episodes for the multi-track models.

    python collect.py --config configs/tracks/collect.py:zengarden
    python collect.py --config configs/tracks/collect.py:zengarden_x5   # 150 more laps

30 rendered laps per track: drift on and off, each 4 without noise, 6 with medium and 5 with high
noise (the paper's lighthouse mix of 150, scaled down to leave room for 10 tracks). Race seeds
70_000 + 1000 * (the track's index in split.TRAIN) + i, which no evaluation uses.

`<track>_xN`: N times that mix (N <= 6) in its own store, data/tracks/<track>_xN, race seeds
from 70_000 + 1000 * index + 100 on (none of the first 30 laps' seeds).
"""

from configs import collect_small
from configs.tracks import split

MIX = ((0.0, 4), (0.5, 6), (1.0, 5))


def store(track: str) -> str:
    return f"data/tracks/{track}"


def get_config(track="lighthouse"):
    times = 1
    name, _, factor = track.rpartition("_x")
    if name and factor.isdigit() and 1 <= int(factor) <= 6:
        track, times = name, int(factor)
    if track not in split.TRAIN:
        raise ValueError(f"{track!r} is not a training track (configs/tracks/split.py: "
                         f"{', '.join(split.TRAIN)}): held-out tracks are never collected")
    config = collect_small.get_config()
    config.track = track
    config.store = store(track) + (f"_x{times}" if times > 1 else "")
    config.base_seed = 70_000 + 1000 * split.TRAIN.index(track) + (100 if times > 1 else 0)
    config.max_steps = 1500  # the coach laps every training track in at most 906 steps
    config.schedule = [dict(controller="coach", drift=drift, noise_level=level,
                            episodes=count * times)
                       for drift in (True, False) for level, count in MIX]
    return config
