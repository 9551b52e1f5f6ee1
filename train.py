"""Trains the autoencoder or a Decision Transformer; all logic is in jaxkart.training.

    python train.py --config configs/autoencoder.py --workdir runs/ae --config.data.store=data/episodes
    python train.py --config configs/full.py --workdir runs/full \
        --config.init_encoder_from=runs/ae --config.data.store=data/episodes

Rerunning the same command resumes from the workdir's latest checkpoint. Any config field can
be overridden: --config.train.steps=1000, --config.model.frozen_encoder=True, ...
"""

import logging
import sys

from absl import app, flags
from ml_collections import config_flags

config_flags.DEFINE_config_file("config", "configs/default.py", "Training config file.",
                                lock_config=True)
flags.DEFINE_string("workdir", None, "Directory for checkpoints, metrics and plots.")
FLAGS = flags.FLAGS


def main(argv):
    if len(argv) > 1:
        sys.exit(f"train.py: error: unexpected arguments {argv[1:]}")
    # Orbax logs every save step at INFO; keep its warnings, drop the rest.
    logging.getLogger("absl").addFilter(
        lambda record: record.levelno >= logging.WARNING or "orbax" not in record.pathname)
    from jaxkart import training

    try:
        training.train_and_evaluate(FLAGS.config, FLAGS.workdir)
    except training.USER_ERRORS as e:
        sys.exit(f"train.py: error: {e}")


if __name__ == "__main__":
    app.run(main)
