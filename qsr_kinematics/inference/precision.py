"""Full float32 in every matrix product of the library's compiled calls.

JAX's DEFAULT matmul precision lets an accelerator run a float32 product as TF32 (NVIDIA GPUs since Ampere: a
10-bit mantissa, about 3 decimal digits) or as bfloat16 passes (TPUs). That is fine for a neural net and wrong
here: the emissions are quadratic forms of the metrics (phi(x) @ W, terms of 1e3 cancelling to a log-density
of order 1), and the factored predict is a chain of products whose rounding compounds over 1e5 steps. Every
compiled entry point of the engine and the learners traces its body under
`jax.default_matmul_precision("highest")`, so each dot_general asks for full float32 whatever the caller's
setting; on CPU every precision is full float32 already, so nothing changes there (tests/test_precision.py
checks the compiled modules).
"""

from __future__ import annotations

import functools

import jax


def full_precision(fn):
    """fn traced with every matrix product at Precision.HIGHEST (use under `jax.jit`, which traces it)."""

    @functools.wraps(fn)
    def traced_at_highest(*args, **kwargs):
        with jax.default_matmul_precision("highest"):
            return fn(*args, **kwargs)

    return traced_at_highest


def precise_jit(fn, **jit_options):
    """jax.jit(full_precision(fn), **jit_options): the library's one way to compile an array function."""
    return jax.jit(full_precision(fn), **jit_options)
