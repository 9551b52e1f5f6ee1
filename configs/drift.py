"""The paper's DriftModel: NoDrift's best checkpoint trained further on all data, now predicting
steer and drift (acceleration fixed at 1).

    python train.py --config configs/drift.py --workdir runs/drift \
        --config.init_from=runs/nodrift --config.data.store=data/episodes,data/nodrift
"""

from configs import default, paper


def get_config(arg=None):
    config = paper.paper_config(default.get_config(), arg)
    config.init_from = ""  # set to the NoDrift workdir (its best checkpoint) on the command line
    config.data.episode_filter = "all"  # drift and no-drift episodes
    config.model.predict = ("steer", "drift")  # learned outputs
    config.model.fixed_actions = dict(steer=0.0, acceleration=1.0, drift=0.0, brake=0.0)  # the rest
    return config
