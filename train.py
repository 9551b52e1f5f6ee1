"""Trains the autoencoder or a Decision Transformer; all logic is in jaxkart.training.

    python train.py --config configs/autoencoder.py --workdir runs/ae --config.data.store=data/episodes
    python train.py --config configs/full.py --workdir runs/full \\
        --config.init_encoder_from=runs/ae --config.data.store=data/episodes

Rerunning the same command resumes from the workdir's latest checkpoint. Any config field can
be overridden: --config.train.steps=1000, --config.model.frozen_encoder=True, ...
It restarts itself once with tcmalloc preloaded (jaxkart.malloc; JAXKART_MALLOC=system: not).
"""

import logging
import sys

from absl import app, flags
from ml_collections import config_flags

from jaxkart import cli

try:  # without --config, the default file and its overrides are read here
    config_flags.DEFINE_config_file("config", "configs/default.py", "Training config file.",
                                    lock_config=True)
except cli.BAD_FLAG as e:
    sys.exit(cli.flag_error(e, "train.py: "))
flags.DEFINE_string("workdir", None, "Directory for checkpoints, metrics and plots.")
FLAGS = flags.FLAGS


def main(argv):
    if len(argv) > 1:
        sys.exit(f"train.py: error: unexpected arguments {argv[1:]}")
    # Orbax logs every save step at INFO, jax its backend search: keep their warnings only.
    logging.getLogger("absl").addFilter(
        lambda record: record.levelno >= logging.WARNING or "orbax" not in record.pathname)
    logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)
    from jaxkart import malloc, training

    logging.info("memory allocator: %s", malloc.loaded())

    try:
        config = FLAGS.config
        config.task  # noqa: B018 - a config file that failed to load raises only when read
    except Exception as e:  # noqa: BLE001 - any failure of the user's config file
        sys.exit(f"train.py: error: cannot load --config: {cli.last_line(str(e))}")
    try:
        training.train_and_evaluate(config, FLAGS.workdir)
    except training.USER_ERRORS as e:
        sys.exit(f"train.py: error: {e}")


if __name__ == "__main__":
    from jaxkart import malloc

    malloc.reexec_with_tcmalloc()  # 1.3x faster steps (README, "Performance"); JAXKART_MALLOC=system
    app.run(main, flags_parser=cli.flags_parser("train.py: "))
