"""Joining a multi-process JAX run (`jax.distributed`) from the command line, e.g. one fit over two machines:

    qsrk fit ... --method em --coordinator head:12345 --num-processes 2 --process-id 0    # on head
    qsrk fit ... --method em --coordinator head:12345 --num-processes 2 --process-id 1    # on the other

After joining, `jax.devices()` holds every process's devices and the EM E-step splits each batch over all of
them (docs/distributed.md); every process ends with the same parameters. Imports JAX only when joining.
"""

from __future__ import annotations

from .errors import QSRKError

FLAGS = ("--coordinator", "--num-processes", "--process-id")


def join_processes(coordinator: str | None, num_processes: int | None, process_id: int | None,
                   timeout_s: int = 300) -> bool:
    """jax.distributed.initialize for these flags' values; False (nothing done) when none is given.

    Raises QSRKError naming the flag when only some are given or a value is out of range, and when the run
    cannot be joined within timeout_s seconds (every process must start with the same coordinator and count).
    Must run before any other JAX computation of the process."""
    given = (coordinator, num_processes, process_id)
    if all(v is None for v in given):
        return False
    missing = [flag for flag, v in zip(FLAGS, given, strict=True) if v is None]
    if missing:
        raise QSRKError(f"{', '.join(missing)}: expected with {', '.join(f for f in FLAGS if f not in missing)} "
                        f"(a multi-process run needs all three), got none")
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise QSRKError(f"--coordinator: expected HOST:PORT (process 0 listens there), got {coordinator!r}")
    if num_processes < 1:
        raise QSRKError(f"--num-processes: expected an integer >= 1, got {num_processes}")
    if not 0 <= process_id < num_processes:
        raise QSRKError(f"--process-id: expected an integer from 0 to {num_processes - 1} (--num-processes "
                        f"{num_processes}), got {process_id}")
    import jax

    try:
        jax.distributed.initialize(coordinator, num_processes=num_processes, process_id=process_id,
                                   initialization_timeout=timeout_s)
    except Exception as err:  # jaxlib raises its own runtime error types (XlaRuntimeError, ...)
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise QSRKError(f"--coordinator: cannot join {coordinator} as process {process_id} of {num_processes}: "
                        f"{first}") from None
    return True
