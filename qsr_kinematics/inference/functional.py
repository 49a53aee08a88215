"""Exact inference as pure functions of (engine, params, arrays): they work inside `jax.jit`, `vmap` and `grad`.

    log_likelihood(engine, params, metrics, lengths=None, labels=None)  -> [B]        log p(m_1:T_b)
    filter(engine, params, metrics, ...)   -> FilterResult   marginals p(v_t | m_1:t)
    smooth(engine, params, metrics, ...)   -> SmoothResult   marginals p(v_t | m_1:T)
    viterbi(engine, params, metrics, ...)  -> ViterbiResult  argmax_z p(z_1:T | m_1:T)

Shapes: metrics [B, T, M] in the spec's metric column order (a single sequence [T, M] is promoted), NaN =
not observed; lengths [B] (steps t >= lengths[b] are padding and change nothing; default T); labels
[B, T, V] int clamping variables (-1 = free). The engine is static: close over it, or pass it as a static
argument, when jitting.

Exactness: each function first runs the fast linear-space pass; if any step's normaliser fell below float32's
safe range, the same computation runs in log space throughout (log-sum-exp contractions), selected by
`lax.cond`, so there is no host round trip and gradients are those of the pass used. The result says which
(`log_space`). Under `vmap` a `cond` becomes a select and both passes run.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import QSRKError
from ..tracks import MAX_MAGNITUDE
from . import messages
from .engine import Engine
from .precision import precise_jit


class FilterResult(NamedTuple):
    """Filtering output.

    marginals: {variable name: [B, T, n_v]} = p(v_t | m_1:t), or the joint [B, T, K] (joint=True; K in C
    order over the spec's variables); log_likelihood: [B]; log_space: [] bool, the log-space pass was used.
    """

    marginals: dict | jnp.ndarray
    log_likelihood: jnp.ndarray
    log_space: jnp.ndarray


class SmoothResult(NamedTuple):
    """Smoothing output: marginals p(v_t | m_1:T) ({name: [B, T, n_v]} or joint [B, T, K]), log p(m) [B],
    log_space [] bool."""

    marginals: dict | jnp.ndarray
    log_likelihood: jnp.ndarray
    log_space: jnp.ndarray


class ViterbiResult(NamedTuple):
    """The joint MAP path: labels {variable name: [B, T] int32 label indices}, states [B, T] joint indices,
    log_probability [B] = max_z log p(z_1:T, m_1:T)."""

    labels: dict
    states: jnp.ndarray
    log_probability: jnp.ndarray


def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def check_inputs(engine: Engine, metrics, lengths=None, labels=None):
    """Validate shapes always and values when concrete; return (metrics [B, T, M] float32, lengths [B] int32,
    labels [B, T, V] int32 or None). Steps at or after a sequence's length are ignored by every function."""
    if not isinstance(engine, Engine):  # e.g. the spec itself: an AttributeError deep inside otherwise
        raise QSRKError(f"engine: expected an Engine (inference.engine_for(spec)), got {type(engine).__name__}")
    try:  # ragged lists raise here; numbers held as objects cast, text does not
        m = metrics if isinstance(metrics, jax.Array) else np.asarray(metrics)
        m = m.astype(np.float32) if m.dtype == object else m
    except (TypeError, ValueError) as e:
        raise QSRKError(f"metrics: expected real numbers [batch, time, {len(engine.metric_columns)}] (NaN = "
                        f"missing), got {type(metrics).__name__} ({e})") from None
    check_metric_dtype(m.dtype)
    if m.ndim == 2:
        m = m[None]
    cols = list(engine.metric_columns)
    if m.ndim != 3 or m.shape[-1] != len(cols):
        raise QSRKError(f"metrics: expected shape [batch, time, {len(cols)}] for columns {cols}, "
                        f"got {list(np.shape(metrics))}")
    b, t_len = m.shape[:2]
    if b < 1 or t_len < 1:
        raise QSRKError(f"metrics: expected at least one sequence and one step, got shape {list(m.shape)}")
    check_values(engine, m)
    m = jnp.asarray(m, jnp.float32)
    if lengths is None:
        lengths = jnp.full((b,), t_len, jnp.int32)
    else:
        if np.shape(lengths) != (b,):
            raise QSRKError(f"lengths: expected shape [{b}], got {list(np.shape(lengths))}")
        if _concrete(lengths):
            n = np.asarray(lengths)
            if not np.issubdtype(n.dtype, np.integer):  # before min/max: text has neither
                raise QSRKError(f"lengths: expected [{b}] integers in 1..{t_len}, got {n.dtype}")
            if n.min() < 1 or n.max() > t_len:
                raise QSRKError(f"lengths: expected [{b}] integers in 1..{t_len}, got {n.dtype} in "
                                f"{n.min()}..{n.max()}")
        lengths = jnp.asarray(lengths, jnp.int32)
    if labels is not None:
        want = (b, t_len, len(engine.sizes))
        if tuple(np.shape(labels)) != want or not jnp.issubdtype(jnp.result_type(labels), jnp.integer):
            raise QSRKError(f"labels: expected integers of shape {list(want)} (-1 = free), got "
                            f"{jnp.result_type(labels)} {list(np.shape(labels))}")
        check_values(engine, labels=labels)
        labels = jnp.asarray(labels, jnp.int32)
    return m, lengths, labels


def check_metric_dtype(dtype) -> None:
    """One dtype test for numpy and JAX metric arrays, batch and online: real numbers (a complex array would
    cast with a warning, dropping its imaginary part; text and bools are not metrics)."""
    if not (jnp.issubdtype(dtype, jnp.floating) or jnp.issubdtype(dtype, jnp.integer)):
        raise QSRKError(f"metrics: expected real numbers, got {dtype}")


def check_values(engine: Engine, metrics=None, labels=None) -> None:
    """The value checks of concrete arrays (traced ones pass): metrics [..., M] finite or NaN (missing) and
    within +-MAX_MAGNITUDE, the track tables' bound (beyond it float32 squares overflow: a Gaussian's
    log-density was -inf, as if the data were impossible, and at 1e37 the filter's normaliser NaN), labels
    [..., V] within each variable's -1..n_v - 1. Shared by check_inputs and the online step."""
    if metrics is not None and _concrete(metrics):
        m = np.asarray(metrics, np.float32)
        if np.isinf(m).any():
            raise QSRKError("metrics: contains inf; use NaN for a missing metric")
        with np.errstate(invalid="ignore"):
            big = np.abs(m) > MAX_MAGNITUDE
        if big.any():
            raise QSRKError(f"metrics: expected |value| <= {MAX_MAGNITUDE:g}, got {float(m[big][0]):g}; rescale "
                            "(e.g. metres, not nanometres) or mark the value missing (NaN)")
    if labels is not None and _concrete(labels):
        lab, high = np.asarray(labels), np.asarray(engine.sizes)
        bad = (lab < -1) | (lab >= high)
        if bad.any():
            v = int(np.argwhere(bad)[0, -1])
            raise QSRKError(f"labels: variable {engine.variable_names[v]} takes indices -1..{high[v] - 1}, "
                            f"got {int(lab[..., v][bad[..., v]][0])}")


def _time_major(metrics, lengths, labels):
    """[B, T, ...] -> time-major [T, B, ...] with padding steps' metrics set to NaN, and valid [T, B]."""
    valid = jnp.arange(metrics.shape[1])[:, None] < lengths[None, :]
    x = jnp.where(valid[..., None], jnp.swapaxes(metrics, 0, 1), jnp.nan)
    return x, valid, None if labels is None else jnp.swapaxes(labels, 0, 1)


def _variables_bt(engine: Engine, kept) -> dict:
    """Per variable [T, B, n_v] -> {name: [B, T, n_v]}."""
    return {name: jnp.swapaxes(y, 0, 1) for name, y in zip(engine.variable_names, kept, strict=True)}


def _fast_or_log(under, log_pass, fast, joint: bool):
    """lax.cond(under, log_pass, lambda: fast); with joint outputs every array through the cond is 1-D.

    With [B, T, K] results XLA gave the conditional the memory layout of the log branch's transpose and then
    copied the fast branch's result into it and back out: two copies of the whole output (324 MB each at
    B = 1000, T = 120, K = 675) on the common path. A 1-D array has one layout, so the fast result passes
    through as it is and the rare log branch pays for its own transpose: the joint filter 181 -> 149 ms,
    the joint smoother 271 -> 249 ms (B = 1000, T = 120). The per-variable outputs ([B, T, n_v]) are left
    as they are: flattened, they measured 3 % slower."""
    if not joint:
        return jax.lax.cond(under, log_pass, lambda: fast)
    leaves, tree = jax.tree.flatten(fast)
    shapes = [leaf.shape for leaf in leaves]

    def flat(fn):
        return lambda: [leaf.reshape(-1) for leaf in jax.tree.leaves(fn())]

    out = jax.lax.cond(under, flat(log_pass), flat(lambda: fast))
    return jax.tree.unflatten(tree, [leaf.reshape(shape) for leaf, shape in zip(out, shapes, strict=True)])


def _in_batch_blocks(engine: Engine, run, metrics, lengths, labels, max_product: bool = False):
    """run(engine, metrics, lengths, labels) over blocks of sequences (messages.batch_block, or
    messages.viterbi_block with max_product) one after the other (`lax.map`), or in one call where the batch
    is one block. Sequences are independent, so each block's result is what the whole call gives for its
    rows; padding sequences are one missing step. Outputs with a leading batch axis are stacked back; the
    scalar flags (log_space: a block ran the log-space pass) are any over the blocks. The engine passed is engine.for_batch(block), whose layout suits the block's size;
    Viterbi (max_product) keeps the engine itself: its messages are batch-last whatever the layout
    (messages.viterbi_log), so the batch-last sibling only adds its transposes there (RCC-8 x QTC x QDC at
    B = 100: 216 -> 237 ms)."""
    b = metrics.shape[0]
    if max_product:
        block, run = messages.viterbi_block(b, engine.forward_plan), functools.partial(run, engine)
    else:
        block = messages.batch_block(b, engine.num_states)
        run = functools.partial(run, engine.for_batch(block))
    if block >= b:
        return run(metrics, lengths, labels)
    blocks = -(-b // block)
    pad = blocks * block - b

    def split(x, fill):
        if x is None:
            return None
        x = jnp.concatenate([x, jnp.full((pad,) + x.shape[1:], fill, x.dtype)]) if pad else x
        return x.reshape((blocks, block) + x.shape[1:])

    outs = jax.lax.map(lambda xs: run(*xs), (split(metrics, jnp.nan), split(lengths, 1), split(labels, -1)))
    return jax.tree.map(lambda y: jnp.any(y) if y.ndim == 1 else y.reshape((-1,) + y.shape[2:])[:b], outs)


# ---- the jitted implementations (engine and output form static) -----------------------------------------
@functools.partial(precise_jit, static_argnames=("engine",))
def _log_likelihood(engine: Engine, params, metrics, lengths, labels):
    return _in_batch_blocks(engine, functools.partial(_log_likelihood_block, params=params), metrics, lengths,
                            labels)


def _log_likelihood_block(engine: Engine, metrics, lengths, labels, params):
    tables = engine.tables(params)
    x, valid, lab = _time_major(metrics, lengths, labels)
    _, logc, under, _ = messages.forward_linear(engine, tables, x, valid, lab, "none")
    fast = jnp.sum(logc, axis=0)
    exact = jax.lax.cond(under, lambda: jnp.sum(messages.forward_log(engine, tables, x, valid, lab, "none")[1],
                                                 axis=0), lambda: fast)
    return exact, under


@functools.partial(precise_jit, static_argnames=("engine", "joint"))
def _filter(engine: Engine, params, metrics, lengths, labels, joint: bool):
    return _in_batch_blocks(engine, functools.partial(_filter_block, params=params, joint=joint), metrics,
                            lengths, labels)


def _filter_block(engine: Engine, metrics, lengths, labels, params, joint: bool):
    tables = engine.tables(params)
    x, valid, lab = _time_major(metrics, lengths, labels)
    keep = "joint" if joint else "variables"

    def finish_linear(kept):
        return engine.carry_to_joint(kept) if joint else _variables_bt(engine, kept)

    def log_pass():
        kept, logc, _ = messages.forward_log(engine, tables, x, valid, lab, keep)
        marg = jnp.exp(kept).reshape(kept.shape[:2] + (-1,)).swapaxes(0, 1) if joint else _variables_bt(engine, kept)
        return marg, jnp.sum(logc, axis=0)

    kept, logc, under, _ = messages.forward_linear(engine, tables, x, valid, lab, keep)
    fast = (finish_linear(kept), jnp.sum(logc, axis=0))
    marg, ll = _fast_or_log(under, log_pass, fast, joint)
    return FilterResult(marg, ll, under)


@functools.partial(precise_jit, static_argnames=("engine", "joint", "chunk"))
def _smooth(engine: Engine, params, metrics, lengths, labels, joint: bool, chunk: int | None = None):
    """chunk: steps per checkpoint chunk (messages.smooth_pass); None: messages.smooth_chunk_length."""
    return _in_batch_blocks(engine, functools.partial(_smooth_block, params=params, joint=joint, chunk=chunk),
                            metrics, lengths, labels)


def _smooth_block(engine: Engine, metrics, lengths, labels, params, joint: bool, chunk: int | None):
    tables = engine.tables(params)
    x, valid, lab = _time_major(metrics, lengths, labels)
    keep = "joint" if joint else "variables"
    t_len, b = x.shape[:2]
    c = chunk or messages.smooth_chunk_length(t_len, b, engine.num_states)

    def log_pass():
        kept, logc, _ = messages.smooth_pass(engine, tables, x, valid, lab, keep, True, c)
        marg = kept.reshape(kept.shape[:2] + (-1,)).swapaxes(0, 1) if joint else _variables_bt(engine, kept)
        return marg, jnp.sum(logc, axis=0)

    kept, logc, under = messages.smooth_pass(engine, tables, x, valid, lab, keep, False, c)
    fast = (engine.carry_to_joint(kept) if joint else _variables_bt(engine, kept), jnp.sum(logc, axis=0))
    marg, ll = _fast_or_log(under, log_pass, fast, joint)
    return SmoothResult(marg, ll, under)


@functools.partial(precise_jit, static_argnames=("engine",))
def _viterbi(engine: Engine, params, metrics, lengths, labels):
    return _in_batch_blocks(engine, functools.partial(_viterbi_block, params=params), metrics, lengths, labels,
                            max_product=True)


def _viterbi_block(engine: Engine, metrics, lengths, labels, params):
    tables = engine.tables(params)
    x, valid, lab = _time_major(metrics, lengths, labels)
    path, logp = messages.viterbi_log(engine, tables, x, valid, lab)
    states = jnp.swapaxes(path, 0, 1)
    per_var = jnp.unravel_index(states, engine.sizes)
    labels_out = {name: idx.astype(jnp.int32) for name, idx in zip(engine.variable_names, per_var, strict=True)}
    return ViterbiResult(labels_out, states, logp)


# ---- public ----------------------------------------------------------------------------------------------
def log_likelihood(engine: Engine, params, metrics, lengths=None, labels=None) -> jnp.ndarray:
    """log p(m_1:T_b) per sequence [B] (with labels: log p(m, clamped labels)). Finite and differentiable
    where the data underflow float32 (the log-space pass is used there); -inf only for impossible data."""
    m, n, lab = check_inputs(engine, metrics, lengths, labels)
    return _log_likelihood(engine, params, m, n, lab)[0]


def filter(engine: Engine, params, metrics, lengths=None, labels=None, joint: bool = False) -> FilterResult:  # noqa: A001
    """Filtered marginals p(v_t | m_1:t) per variable ({name: [B, T, n_v]}, reduced inside the scan), or
    the joint [B, T, K] with joint=True, and log p(m_1:T) [B]."""
    m, n, lab = check_inputs(engine, metrics, lengths, labels)
    return _filter(engine, params, m, n, lab, joint)


def smooth(engine: Engine, params, metrics, lengths=None, labels=None, joint: bool = False) -> SmoothResult:
    """Smoothed marginals p(v_t | m_1:T) per variable ({name: [B, T, n_v]}) or joint [B, T, K].

    Memory: one forward-backward over all T while [T, B, K] float32 fits messages.SMOOTH_BYTES; longer
    recordings are checkpointed every about sqrt(T) steps (messages.smooth_pass: O((T / C + C) B K) besides
    the outputs, for one more forward pass), the same result to float32 rounding."""
    m, n, lab = check_inputs(engine, metrics, lengths, labels)
    return _smooth(engine, params, m, n, lab, joint)


def viterbi(engine: Engine, params, metrics, lengths=None, labels=None) -> ViterbiResult:
    """The joint MAP path: per-variable label indices {name: [B, T]}, joint indices [B, T] and its
    log-probability [B]. In log space throughout (max-product needs no fallback)."""
    m, n, lab = check_inputs(engine, metrics, lengths, labels)
    return _viterbi(engine, params, m, n, lab)
