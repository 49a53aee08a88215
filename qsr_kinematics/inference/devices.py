"""Placing a batch of sequences over the JAX devices (and jax.distributed processes).

Every inference function is parallel over the batch axis, so called on inputs sharded on that axis (a one-axis
`Mesh` named "batch", `NamedSharding(mesh, PartitionSpec("batch"))`) XLA runs each device's sequences on that
device and returns outputs sharded the same way: nothing else is needed for filtering, smoothing, Viterbi or the
likelihood (tests/test_sharding.py). These helpers make that placement for a whole batch held on the host:

    mesh = batch_mesh()                                   # None on one device
    metrics, lengths, labels, weights = pad_batch(metrics, lengths, labels, mesh.size)
    metrics, lengths = (place(a, batch_sharding(mesh)) for a in (metrics, lengths))

The EM E-step (learning/em.py) and `pipeline.predict` (hence `qsrk filter|smooth|viterbi`) use them whenever
there is more than one device.
"""

from __future__ import annotations

import jax
import numpy as np


def batch_mesh(shard: bool = True):
    """A one-axis Mesh ("batch") over jax.devices() (every process's after jax.distributed.initialize), or None
    when shard is False or there is one device."""
    devices = jax.devices()
    if not shard or len(devices) == 1:
        return None
    return jax.sharding.Mesh(np.array(devices), ("batch",))


def batch_sharding(mesh) -> jax.sharding.NamedSharding:
    """Arrays split on their leading (batch) axis over the mesh's devices."""
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))


def place(a, sharding):
    """`a`, the whole batch (the same in every process), split over the sharding's devices; None stays None.
    Each process places only its own devices' slices, so this also serves a mesh over several jax.distributed
    processes, where jax.device_put would first compare the values across processes and fail on NaN (a missing
    metric)."""
    if a is None:
        return None
    host = np.asarray(a)
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


def pad_batch(metrics, lengths, labels, multiple: int):
    """(metrics [B', T, M], lengths [B'], labels [B', T, V] or None, weights [B']) with B' the next multiple of
    `multiple`: the added sequences have length 1, all-NaN metrics, labels -1 and weight 0."""
    metrics, lengths = np.asarray(metrics), np.asarray(lengths)
    b, t_len, m = metrics.shape
    pad = (-b) % multiple
    weights = np.ones(b + pad, np.float32)
    if not pad:
        return metrics, lengths, labels, weights
    weights[b:] = 0.0
    metrics = np.concatenate([metrics, np.full((pad, t_len, m), np.nan, metrics.dtype)])
    lengths = np.concatenate([lengths, np.ones(pad, lengths.dtype)])
    if labels is not None:
        labels = np.asarray(labels)
        labels = np.concatenate([labels, np.full((pad,) + labels.shape[1:], -1, labels.dtype)])
    return metrics, lengths, labels, weights


def gather(a):
    """`a` as an array this process can read: a batch-sharded result of a multi-process run (jax.distributed;
    docs/distributed.md) spans other processes' devices, so it is gathered first; replicated ones are readable."""
    if isinstance(a, jax.Array) and not a.is_fully_addressable and not a.is_fully_replicated:
        from jax.experimental import multihost_utils

        return multihost_utils.process_allgather(a, tiled=True)
    return a


def on_devices(metrics, lengths, labels=None, shard: bool = True):
    """(metrics, lengths, labels, batch) ready for an inference call: padded to a multiple of the device count
    and placed split on the batch axis when there are several devices (batch_mesh), else as given; batch is
    the number of real sequences (slice outputs [:batch])."""
    batch = int(np.shape(metrics)[0])
    mesh = batch_mesh(shard)
    if mesh is None:
        return metrics, lengths, labels, batch
    metrics, lengths, labels, _ = pad_batch(metrics, lengths, labels, mesh.size)
    sharding = batch_sharding(mesh)
    return place(metrics, sharding), place(lengths, sharding), place(labels, sharding), batch
