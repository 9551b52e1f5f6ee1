"""What the paper's configs share: the reference model sizes and its DT training recipe.

autoencoder.py, nodrift.py, drift.py and full.py call `paper_config`; as a config by itself it
is the FullModel trained from a random encoder.
"""

from configs import default
from jaxkart import models

# Paper: 150 episodes, 80/20 split -> 120 training episodes, batch of one episode: 120 steps
# per epoch. Warmup 100 epochs, 300-500 epochs in all.
STEPS_PER_EPOCH = 120


def paper_config(config, arg=None):
    """Sets the paper's model and DT schedule on a default config; `runlocal` keeps it tiny."""
    config.model = models.default_model_config()  # reference sizes (encoder 16/32/64/128, 3x128)
    config.model.context_length = 1024  # whole episodes (~600 steps; longer ones: long_episodes)
    config.model.max_timestep = 2000  # reference max_ep_len
    config.model.rtg_scale = 100.0  # the paper fed raw returns (~300); scaled here for stability
    config.data.window = "episode"  # whole-episode context, right-padded with a mask
    config.data.long_episodes = "skip"  # timed-out episodes (up to 1500 steps) are left out
    config.data.pad_multiple = 64  # pad to the longest kept episode (~600-700), not 1024
    config.data.batch_size = 1  # one whole episode per step
    config.optim.learning_rate = 1e-4  # paper: AdamW lr 1e-4
    config.optim.warmup_steps = 100 * STEPS_PER_EPOCH  # paper: linear warmup over 100 epochs
    config.optim.weight_decay = 1e-2  # torch.optim.AdamW's default (reference code)
    config.train.steps = 400 * STEPS_PER_EPOCH  # paper: 300-500 epochs
    config.train.log_every = 20  # steps between train metric records
    config.train.eval_every = 10 * STEPS_PER_EPOCH  # validation every 10 epochs
    config.train.checkpoint_every = 10 * STEPS_PER_EPOCH  # full checkpoint every 10 epochs
    if arg == "runlocal":
        config.model = default.tiny_model(config.model)
        config.model.context_length = 64
        config.data.window = "sliding"
        config.data.batch_size = 4
        config.optim.warmup_steps = 2
        config.train.steps = 20
        config.train.log_every = 5
        config.train.eval_every = 10
        config.train.checkpoint_every = 10
    elif arg:
        raise ValueError(f"unknown config argument {arg!r}; the only one is 'runlocal'")
    return config


def get_config(arg=None):
    return paper_config(default.get_config(), arg)
