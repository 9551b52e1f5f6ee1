"""Behaviour cloning baseline: the FullModel's network without return conditioning.

Same data, tokens, outputs and training as configs/full.py, but every return-to-go input is zero
(`model.condition_on_return = False`), so the network cannot use the return. Top-% behaviour
cloning keeps only the best training episodes by return:

    python train.py --config configs/bc.py --workdir runs/bc --config.init_encoder_from=runs/ae \
        --config.data.store=data/lighthouse_paper
    python train.py --config configs/bc.py --workdir runs/bc_top25 ... --config.data.top_fraction=0.25
"""

from configs import full


def get_config(arg=None):
    config = full.get_config(arg)
    config.model.condition_on_return = False  # the only difference from the FullModel
    return config
