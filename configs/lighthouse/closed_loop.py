"""The closed-loop experiment on lighthouse, from nothing to the final models, one stage per
config file (configs/lighthouse/stages.py lists them):

    python -m jaxkart.experiment configs/lighthouse/closed_loop.py           # all, resumable
    python -m jaxkart.experiment configs/lighthouse/closed_loop.py --list    # the stages
    python -m jaxkart.experiment configs/lighthouse/closed_loop.py planner_r1 eval_planner_r1

Round 0 is the offline recipe (the coach's data). Then DAgger rounds for the image planner and
Online-DT rounds for the DriftModel and the NoDriftModel. The lanes can also run side by side
on two cores: planner_dagger.py, dt_online.py, dt_explore.py and nodrift_explore.py.
"""

from configs.lighthouse import drift_macro, final
from configs.lighthouse import stages as s


def stages():
    return (s.base() + s.planner_lane() + s.dt_lane() + s.dt_explore_lane()
            + s.nodrift_explore_lane() + s.nodrift_explore_lane(bc=True) + s.hold_lane()
            + [x for x in drift_macro.stages() if x["name"] != "collect_drift_hold"]
            + final.new_stages(drift_macro.stages())
            + [s.report()])
