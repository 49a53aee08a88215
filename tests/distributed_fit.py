"""One process of the multi-process EM fit of tests/test_distributed.py (and docs/distributed.md):

    python tests/distributed_fit.py PROCESS_ID NUM_PROCESSES COORDINATOR_PORT OUT.npz [PROBLEM.pkl]

With NUM_PROCESSES > 1 the process joins a jax.distributed run (coordinator on localhost:PORT, process 0 hosts
it; CPU collectives by gloo, JAX's default), so jax.devices() holds every process's CPU device and the E-step
shards each batch over all of them. NUM_PROCESSES 1 is the single-process reference. Every process builds the
same data and start (`problem`, or the pickle of its result the caller wrote, which saves each process the
sampling) and writes the fitted parameters and the log-posterior history to OUT.npz.
"""

from __future__ import annotations

import sys

import numpy as np

SEQUENCES, STEPS, ITERATIONS = 5, 8, 2  # 5 sequences on 2 devices: the padding of an uneven batch is exercised


def problem():
    """(spec, metrics [B, T, M] with NaNs, initial params): a 3-state, one-metric model (compiles fast), data
    from seed 1."""
    from qsr_kinematics.sampling import random_params, sample
    from qsr_kinematics.spec import ModelSpec, ObservationGroup, Variable

    spec = ModelSpec("qtc-only", (Variable("Q", ("-", "0", "+"), ("Q",), "qtc"),),
                     (ObservationGroup("speed", ("m3",), ("Q",), "diag"),))
    _, metrics, _ = sample(spec, random_params(spec, 0), SEQUENCES, STEPS, seed=1)
    metrics[np.random.default_rng(2).random(metrics.shape) < 0.1] = np.nan
    return spec, metrics, random_params(spec, 5)


def fit(spec, metrics, init):
    """MAP-EM over every JAX device (shard=True), ITERATIONS M-steps: (params, history)."""
    from qsr_kinematics.learning.em import EMOptions, array_source, fit_em

    return fit_em(spec, array_source(metrics), init, EMOptions(max_iters=ITERATIONS, tol=0.0, progress=False))


def as_arrays(params, history) -> dict[str, np.ndarray]:
    import jax

    leaves = {f"p{i}": np.asarray(a) for i, a in enumerate(jax.tree.leaves(params))}
    return {**leaves, "log_posterior": np.asarray(history["log_posterior"])}


def main(argv: list[str]) -> int:
    process_id, num_processes, port, out = int(argv[0]), int(argv[1]), int(argv[2]), argv[3]
    import pickle

    import jax

    if num_processes > 1:
        jax.distributed.initialize(f"localhost:{port}", num_processes=num_processes, process_id=process_id,
                                   initialization_timeout=60)
    devices = jax.devices()
    assert len(devices) == num_processes and len(jax.local_devices()) == 1, devices
    if len(argv) > 4:
        with open(argv[4], "rb") as f:
            spec, metrics, init = pickle.load(f)  # written by tests/test_distributed.py from problem()
    else:
        spec, metrics, init = problem()
    np.savez(out, **as_arrays(*fit(spec, metrics, init)), devices=len(devices))
    if num_processes > 1:
        jax.distributed.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
