"""Trains the autoencoder or a Decision Transformer; all logic is in jaxkart.training.

    python train.py --config configs/autoencoder.py --workdir runs/ae --config.data.store=data/episodes
    python train.py --config configs/full.py --workdir runs/full \\
        --config.init_encoder_from=runs/ae --config.data.store=data/episodes

Rerunning the same command resumes from the workdir's latest checkpoint. Any config field can
be overridden: --config.train.steps=1000, --config.model.frozen_encoder=True, ...
It restarts itself once with tcmalloc preloaded (jaxkart.malloc; JAXKART_MALLOC=system: not).

Several processes train as one run (jax.distributed; docs/scaling.md): start the same command
on each with --coordinator_address=HOST:PORT (process 0's) --num_processes=N --process_id=I,
or under SLURM / on a Cloud TPU slice with JAXKART_DISTRIBUTED=1 and no flags (JAX reads the
cluster's environment). With neither, one process, as always.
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
flags.DEFINE_string("coordinator_address", None, "Several processes: HOST:PORT of process 0, "
                    "where the others join it (jax.distributed.initialize).")
flags.DEFINE_integer("num_processes", None, "Several processes: how many train this run.")
flags.DEFINE_integer("process_id", None, "Several processes: this one's index, 0 .. N-1.")
FLAGS = flags.FLAGS


def main(argv):
    if len(argv) > 1:
        sys.exit(f"train.py: error: unexpected arguments {argv[1:]}")
    # Orbax logs every save step at INFO, jax its backend search: keep their warnings only.
    logging.getLogger("absl").addFilter(
        lambda record: record.levelno >= logging.WARNING or "orbax" not in record.pathname)
    logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)
    from jaxkart import distributed, malloc, training

    # Before anything starts JAX's backend; without the flags or JAXKART_DISTRIBUTED=1 a no-op.
    try:
        distributed.initialize(FLAGS.coordinator_address, FLAGS.num_processes, FLAGS.process_id)
    except (RuntimeError, ValueError) as e:  # no coordinator, settings missing or wrong
        sys.exit(f"train.py: error: cannot join the other processes: "
                 f"{cli.last_line(str(e) or repr(e))}")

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
