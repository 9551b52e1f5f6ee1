"""One lane of closed_loop.py: round 0, then DAgger for the image planner."""

from configs.lighthouse import stages as s


def stages():
    return s.base() + s.planner_lane()
