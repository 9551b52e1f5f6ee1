"""One lane of closed_loop.py: the drift coach's episodes with drift-hold exploration, and the
shipped DriftModel trained on them with their true returns (stages.hold_lane).

    python -m jaxkart.experiment configs/lighthouse/drift_hold.py
"""

from configs.lighthouse import stages as s


def stages():
    return s.hold_lane()
