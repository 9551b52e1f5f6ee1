"""One lane of closed_loop.py: round 0, then the DriftModel offline and its Online-DT rounds."""

from configs.lighthouse import stages as s


def stages():
    return s.base() + s.dt_lane()
