"""Autoencoder pretraining of the image encoder (the paper's): MSE reconstruction of every frame.

    python train.py --config configs/autoencoder.py --workdir runs/ae --config.data.store=data/episodes
    python train.py --config configs/autoencoder.py:runlocal ...   # tiny, for a quick check

Grayscale variant: --config.model.grayscale=True (the DT that uses it must say so too).
"""

from configs import default, paper


def get_config(arg=None):
    config = paper.paper_config(default.get_config(), arg)
    config.task = "autoencoder"  # encoder + mirrored decoder, reconstruction loss
    config.data.batch_size = 32  # frames per step (paper: 32)
    config.data.horizontal_flip = True  # paper's augmentation
    config.optim.learning_rate = 1e-3  # paper: AdamW lr 1e-3
    config.optim.warmup_steps = 500  # short warmup (the paper states none)
    config.train.steps = 30_000  # ~13 epochs of 72k training frames (120 episodes x 600), batch 32
    config.train.eval_every = 3_000  # validation MSE over max_eval_batches
    config.train.checkpoint_every = 3_000  # full checkpoints
    config.train.max_eval_batches = 200  # 6400 validation frames per evaluation
    if arg == "runlocal":
        config.data.batch_size = 8
        config.optim.warmup_steps = 2
        config.train.steps = 20
        config.train.eval_every = 10
        config.train.checkpoint_every = 10
        config.train.max_eval_batches = 4
    return config
