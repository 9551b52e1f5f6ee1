"""One lane of closed_loop.py: the Online DT's rounds with exploration (noisy rollouts of the
lane's latest DriftModel, their true returns, training continued), after round 0.

    python -m jaxkart.experiment configs/lighthouse/dt_explore.py
"""

from configs.lighthouse import stages as s


def stages():
    return s.base() + [dict(name="nodrift", run="train", config="configs/lighthouse/dt.py:nodrift",
                            workdir=f"{s.paths.RUNS}/nodrift"),
                       dict(name="drift_r0", run="train",
                            config="configs/lighthouse/dt.py:drift_k60",
                            workdir=s.dt.workdir(0))] + s.dt_explore_lane()
