"""Several training processes as one run (jax.distributed): joining them, and who writes what.

One process drives every device of its machine: the batch is split over a 1-D ("data",) mesh
(see `jaxkart.training.make_mesh`). Past one machine, one process per host joins the others
through `jax.distributed.initialize` before JAX starts its backend; the mesh then holds the
devices of every process, process by process, and each process reads its own rows of every
global batch (`jaxkart.input_pipeline.train_dataset`).

Who does what, with several processes:

- every process takes every step, every validation, and calls every Orbax save and restore
  (Orbax's CheckpointManager is multi-process aware: one checkpoint for all, its JSON items
  and the rename that finishes a step written by process 0);
- the project's own files (config.json, files.json, `<step>.corrupt`, metrics.jsonl,
  tensorboard/, learning_curves.png, an embedding cache on disk) and the progress bar are
  process 0's (`is_main`), with a `barrier` where the others must wait for them.

With neither the flags nor JAXKART_DISTRIBUTED=1, nothing here changes a run: one process, as
before. docs/scaling.md says how to start each kind of cluster.
"""

from __future__ import annotations

import logging
import os

import jax
import numpy as np

ENV_VAR = "JAXKART_DISTRIBUTED"  # "1": join the cluster the environment describes (SLURM, TPU)


def requested(coordinator_address: str | None = None, num_processes: int | None = None,
              process_id: int | None = None, environ=os.environ) -> bool:
    """Whether to join a cluster: any of the three settings given, or JAXKART_DISTRIBUTED=1."""
    given = (coordinator_address, num_processes, process_id)
    return any(value is not None for value in given) or environ.get(ENV_VAR, "") == "1"


def initialize(coordinator_address: str | None = None, num_processes: int | None = None,
               process_id: int | None = None) -> bool:
    """Joins this process to the others (`jax.distributed.initialize`) if `requested`; True if
    it did. Call it before anything starts JAX's backend (jax.devices(), any computation).

    A setting left None is found by JAX from the environment: SLURM, Open MPI, Cloud TPU, or
    JAX_COORDINATOR_ADDRESS. On CPU the processes reduce over gloo (TCP), unless
    JAX_CPU_COLLECTIVES_IMPLEMENTATION chose another.
    """
    if not requested(coordinator_address, num_processes, process_id):
        return False
    if "JAX_CPU_COLLECTIVES_IMPLEMENTATION" not in os.environ:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address, num_processes, process_id)
    logging.info("process %d of %d (%d local devices of %d)", jax.process_index(),
                 jax.process_count(), jax.local_device_count(), jax.device_count())
    return True


def is_main() -> bool:
    """True in the process that writes the run's own files (process 0; the only one alone)."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Waits until every process gets here (a no-op alone); `name` must be the same in all."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def sum_over_processes(value: float) -> float:
    """`value` added up over the processes (every process must call it; alone: `value`)."""
    if jax.process_count() == 1:
        return value
    from jax.experimental import multihost_utils

    return float(np.sum(multihost_utils.process_allgather(np.asarray(value, np.float32))))
