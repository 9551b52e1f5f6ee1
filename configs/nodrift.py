"""The paper's NoDriftModel: predicts steer only (acceleration fixed at 1, never drifts, never
brakes), trained from scratch on the no-drift data.

    python train.py --config configs/nodrift.py --workdir runs/nodrift --config.data.store=data/nodrift
"""

from configs import default, paper


def get_config(arg=None):
    config = paper.paper_config(default.get_config(), arg)
    config.data.episode_filter = "nodrift"  # only episodes collected with drift off
    config.model.predict = ("steer",)  # the only learned output
    config.model.fixed_actions = dict(steer=0.0, acceleration=1.0, drift=0.0, brake=0.0)  # the rest
    return config
