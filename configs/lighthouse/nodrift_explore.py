"""One lane of closed_loop.py: the NoDriftModel's exploring rounds (it drives with correlated
steering noise, the no-drift coach labels its steps, training continues on them), from the
no-drift coach's data and the shipped DT's frozen encoder; then its behaviour-cloning control
(the same rounds without return inputs).

    python -m jaxkart.experiment configs/lighthouse/nodrift_explore.py
"""

from configs.lighthouse import stages as s


def stages():
    # collect_nodrift, then the lane, then its control
    return [s.base()[1]] + s.nodrift_explore_lane() + s.nodrift_explore_lane(bc=True)
