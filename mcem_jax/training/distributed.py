"""Several processes, several hosts: ``jax.distributed`` around the same programs.

Training lays every (point, seed) pair on one batch axis sharded over ``jax.devices()``, which
after :func:`initialize` are the devices of *all* processes. Every process runs the same command
with the same config; each computes its own devices' share, and the per-iteration metrics are
gathered to every process (``process_allgather``), so each holds the whole result. Only process
0 writes files. On CPUs the processes exchange data with gloo.

    # host A (also the coordinator)           # host B
    mcem-jax sweep CFG --grid ... \\           mcem-jax sweep CFG --grid ... \\
      --coordinator A:12355 \\                   --coordinator A:12355 \\
      --num-processes 2 --process-id 0          --num-processes 2 --process-id 1

On a cluster that JAX detects (SLURM, Open MPI, Cloud TPU), ``--coordinator auto`` reads
everything from the environment.
"""

from __future__ import annotations

import jax


def initialize(coordinator: str | None, num_processes: int | None = None,
               process_id: int | None = None) -> None:
    """Join a multi-process run (must come before anything touches a device)."""
    if coordinator is None:
        return
    jax.config.update("jax_cpu_collectives_implementation", "gloo")   # CPU devices only
    if coordinator == "auto":
        jax.distributed.initialize()
    else:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                                   process_id=process_id)


def is_main() -> bool:
    """True on the process that writes results (process 0, or the only one)."""
    return jax.process_index() == 0
