"""Stage: the RGB autoencoder that gives the planner its first encoder (runs/paper/ae_rgb).

    python train.py --config configs/lighthouse/ae.py --workdir runs/paper/ae_rgb
"""

from configs import autoencoder
from configs.lighthouse import paths


def get_config(arg=None):
    del arg
    return paths.set_fields(
        autoencoder.get_config(), data__store=paths.PAPER, train__steps=1000,
        train__eval_every=500, train__checkpoint_every=250, train__max_eval_batches=50,
        train__progress_bar=False)
