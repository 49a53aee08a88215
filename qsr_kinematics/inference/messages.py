"""The scans over time: forward (filter), backward (smoother) and max-product (Viterbi) messages.

Two exact forms of each pass share one chunked driver:
- linear space, in the carry layout: messages normalised every step (log-normaliser accumulated); fast;
- log space, in the canonical layout [B, *sizes]: log-sum-exp contractions with a shift per output entry
  (`log_sum_product`), so a state whose probability is far below float32's range keeps its exact log.
The linear pass reports whether any step lost precision (a per-step normaliser, or the smoother's alpha.beta,
below UNDERFLOW); the caller then uses the log-space pass (`functional.py`, inside `lax.cond`).

Emissions are computed per chunk of time inside the outer scan, so memory of the filter and the likelihood
does not grow with T x K. The smoother (`smooth_pass`) keeps the forward messages of one chunk of time at a
time and only the filter's carry at each chunk boundary: O((T / C + C) B K), recomputing the alphas once.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from .engine import Engine, Tables
from .factored import finite_max, log_sum_product, max_product, previous_state, safe_log, safe_logsumexp

UNDERFLOW = 1e-30          # a normaliser below this may have dropped float32-denormal mass: redo in log space
CHUNK_BYTES = 128 * 2**20  # emissions of one chunk of time, [C, B, K] float32, kept below this


def chunk_length(t_len: int, batch: int, num_states: int) -> int:
    """Steps per chunk: as many as CHUNK_BYTES allows, then evened out so that padding is < one per chunk."""
    return _evened(t_len, CHUNK_BYTES // (4 * batch * num_states))


BATCH_BLOCK_BYTES = 4 * 2**20     # one message [B, K] float32 of a batch block, kept below this
VITERBI_BLOCK_BYTES = 8 * 2**20   # Viterbi: its largest max-product operand of a block, kept below this


def batch_block(batch: int, num_states: int) -> int:
    """Sequences per batch block of the sum-product passes: all of them while one [B, K] float32 message fits
    BATCH_BLOCK_BYTES, else as many as fit (`_evened`). A step's working set is a few such messages; past the
    last-level cache each step streams them from memory (measured: qsrnet at B = 10 000, T = 120, the
    filter 4.9 s in one block against 1.4 s in blocks of 1000; RCC-8 x QTC_C-81 x QDC-5 at B = 1000, 3.6
    against 2.9 s in blocks of 250)."""
    return _evened(batch, BATCH_BLOCK_BYTES // (4 * num_states))


def viterbi_block(batch: int, plan) -> int:
    """Sequences per batch block of Viterbi: its max-product materialises each stage's broadcast operand,
    [*kept, *eliminated] per sequence (18 225 values for qsrnet's second stage), so that operand of a block is
    kept within VITERBI_BLOCK_BYTES (`_evened`; qsrnet at B = 1000: blocks of 112; measured in one process,
    blocks of 125 against one block 2.24 against 3.54 s)."""
    return _evened(batch, VITERBI_BLOCK_BYTES // (4 * max(plan.operand_sizes())))


def _evened(n: int, most: int) -> int:
    """Items per piece when n items (steps or sequences) are cut into the fewest pieces of at most `most`
    (>= 1), evened out so that padding is < one item per piece: n itself where it fits one piece."""
    pieces = -(-n // max(1, most))
    return -(-n // pieces)


def _chunked(x, c: int, fill):
    """[T, ...] -> [T_pad / c, c, ...], padded at the end with `fill`."""
    t_len = x.shape[0]
    pad = (-t_len) % c
    if pad:
        x = jnp.concatenate([x, jnp.full((pad,) + x.shape[1:], fill, x.dtype)], axis=0)
    return x.reshape((-1, c) + x.shape[1:])


def _unchunk(tree, t_len: int):
    return jax.tree.map(lambda y: y.reshape((-1,) + y.shape[2:])[:t_len], tree)


def scan_chunks(engine: Engine, tables: Tables, step, carry, metrics_tb, valid_tb, labels_tb, log_space: bool,
                keep_evidence: bool = False):
    """Run `step(carry, (evidence_t, shift_t, valid_t)) -> (carry, out_t)` over all T steps.

    metrics [T, B, M], valid [T, B], labels [T, B, V] or None. Evidence is [*carry] per step, or canonical
    [B, *sizes] with log_space; shift [B] is its maximum over states (computed vectorised over the chunk, off
    the sequential path; unused in log space). It is computed per chunk of time inside an outer scan, unless keep_evidence
    (the smoother's forward pass, which stores [T, ...] messages anyway): then once for all T, outside the
    scan, and returned as well. Returns (carry, outs [T, ...]) or (carry, (outs, evidence [T, ...])).
    """
    if keep_evidence:
        le, shift = _evidence(engine, tables, metrics_tb, labels_tb, log_space)
        carry, outs = jax.lax.scan(step, carry, (le, shift, valid_tb))
        return carry, (outs, le)
    t_len, b = metrics_tb.shape[:2]
    c = chunk_length(t_len, b, engine.num_states)
    xs = (_chunked(metrics_tb, c, jnp.nan), _chunked(valid_tb, c, False),
          None if labels_tb is None else _chunked(labels_tb, c, -1))

    def chunk(carry, xs_c):
        m, v, lab = xs_c
        le = engine.evidence(tables, m, lab)
        if log_space:
            le = engine.from_carry(le, lead=1)
        return jax.lax.scan(step, carry, (le, _shifts(engine, le, log_space), v))

    carry, outs = jax.lax.scan(chunk, carry, xs)
    return carry, _unchunk(outs, t_len)


# ---- kept outputs ----------------------------------------------------------------------------------------
def variables_in_carry(engine: Engine, x) -> tuple:
    """A carry-laid joint [*carry] -> per variable [B, n_v] (reduced before any transpose)."""
    out = []
    for v in range(len(engine.sizes)):
        y = jnp.sum(x, axis=tuple(i for i in engine.state_axes if engine.carry_tokens[i] != v))
        out.append(y.T if engine.carry_tokens.index(v) < engine.batch_axis else y)
    return tuple(out)


def variables_from_log(engine: Engine, la) -> tuple:
    """Canonical log joint [B, *sizes] -> per variable [B, n_v] probabilities."""
    nd = len(engine.sizes)
    out = []
    for v in range(nd):
        axes = tuple(1 + u for u in range(nd) if u != v)
        y = la
        for a in sorted(axes, reverse=True):
            y = safe_logsumexp(y, axis=a)
        out.append(jnp.exp(y))
    return tuple(out)


def _shifts(engine: Engine, le, log_space: bool):
    """Per step the evidence's maximum over states [T, B] (0 where every state is -inf), taken out of e_t by
    both passes: the linear one to exponentiate, the log one (canonical layout [T, B, *sizes]) because a
    float32 sum log prior + e_t with |e_t| ~ 1e9 (an outlier metric) keeps nothing of the prior's differences."""
    return _max_states(engine, le, lead=1) if not log_space else finite_max(le, tuple(range(2, le.ndim)))


def _max_states(engine: Engine, le, lead: int = 0):
    """max over states of carry-laid evidence [*lead, *carry] -> [*lead, B] (0 where every state is -inf)."""
    return finite_max(le, tuple(lead + a for a in engine.state_axes))


def _positive(s):
    """s where it is safe to divide by (>= UNDERFLOW; smaller sums mark their step as lost anyway), else 1."""
    return jnp.where(s >= UNDERFLOW, s, 1.0)


def _divide(x, s):
    """x / s written as x * exp(-log s): its gradient is -(x / s) / s, never x / s**2 (s**2 underflows
    float32 for s < 1e-19, and 0 * inf would poison gradients even on the unused fast pass)."""
    return x * jnp.exp(-jnp.log(s))


def where_per_sequence(engine: Engine, on, x, scale, other):
    """Per sequence b (on, scale [B]): x_b * scale_b where on_b, else `other` (an array like x, or a scalar),
    as x * (scale or 0) + other * (0 or 1): exact for finite x and other, and no select over [*carry] (one
    with a broadcast bool operand ran about 3x slower per step than this fused multiply-add)."""
    per_seq = engine.per_sequence
    return x * per_seq(jnp.where(on, scale, 0.0)) + other * per_seq((~on).astype(x.dtype))


def lost_mass(engine: Engine, s, pred, support=None, scale=None):
    """[B] bool: a step's normaliser s [B], or the prediction pred [*carry] of a state the chain can reach,
    fell below UNDERFLOW (pred / scale, scale [B], where the prediction is unnormalised: the batch filter's).
    support [*carry] in {0, 1}: the reachable states; None: every allowed state (no CPT entry is an exact
    zero). Shared by the batch passes and the online step."""
    floor = UNDERFLOW if scale is None else UNDERFLOW * scale  # [B]: compared after the reduction
    if support is None:
        low = pred if engine.state_mask is None else jnp.where(engine.states_in_carry(engine.state_mask) > 0,
                                                                pred, jnp.inf)
        return (s < UNDERFLOW) | (jnp.min(low, axis=engine.state_axes) < floor)
    floor_per_state = floor if scale is None else engine.per_sequence(floor)  # broadcast against [*carry]
    return (s < UNDERFLOW) | (jnp.max(jnp.where(pred < floor_per_state, support, 0.0), axis=engine.state_axes) > 0)


# ---- the steps of each pass (one definition each, shared by the filters and the smoother) ---------------
# The linear filter's messages are carried at this scale (see _linear_step): a power of two, so exact
SCALE = 2.0 ** 100


def _linear_start(engine: Engine, tables: Tables, b: int, track_support: bool):
    """The linear filter's carry before step 0: (prior, scale [B], u_prev, support), each [*carry] but the
    scale (support [] when not tracked): prior = p(z_1) at scale SCALE, and u_prev = SCALE p(z_1), what a step
    without data keeps."""
    init = jnp.broadcast_to(tables.initial, tables.initial.shape[:engine.batch_axis] + (b,)
                            + tables.initial.shape[engine.batch_axis + 1:])
    scale = jnp.full(b, SCALE, init.dtype)
    u_prev = init * SCALE
    if not track_support:
        return init, scale, u_prev, jnp.zeros((), init.dtype)
    allowed = jnp.ones_like(init) if engine.state_mask is None else \
        jnp.broadcast_to(engine.states_in_carry(engine.state_mask), init.shape).astype(init.dtype)
    return init, scale, u_prev, jnp.where(init > 0, allowed, 0.0)


def _linear_step(engine: Engine, tables: Tables, keep: str, track_support: bool):
    """One filter step in linear space: (carry, (e_t, shift_t, valid_t)) -> (carry, (kept, log c_t [B], lost [])).

    alpha_t = prior_t exp(e_t - shift_t) / s_t, log c_t = log s_t + shift_t, prior_t+1 = predict(alpha_t). The
    predict is linear, so it runs on u_t = SCALE s_t alpha_t = SCALE prior_t exp(e_t - shift_t) and the
    division by s_t fuses into the next step's product and the kept outputs instead of costing a pass over
    [*carry] (measured 4 % of the filter, 10 % of the smoother). SCALE = 2^100 keeps every product of the
    predict at least as far from float32's flush-to-zero as alpha_t's were: SCALE s_t >= 1.27 whenever s_t >=
    UNDERFLOW (below, the step is marked lost anyway), and u_t <= SCALE keeps sums far below float32's
    maximum. The lost-mass test is on pred / (SCALE s_t), the normalised prediction, as before. Padding steps
    (valid false) keep the previous u and s, so alpha too, and add 0 to log c.
    """
    per_seq = engine.per_sequence

    def step(carry, xs):
        prior, scale, u_prev, support = carry  # prior * scale = SCALE p(z_t | m_1:t-1)
        le, shift, valid = xs
        u = where_per_sequence(engine, valid, prior * per_seq(scale) * jnp.exp(le - per_seq(shift)), 1.0, u_prev)
        u_sum = engine.sum_states(u)
        s = u_sum * (1.0 / SCALE)
        inv_s = _divide(1.0, _positive(s))
        logc = jnp.where(valid, jnp.log(_positive(s)) + shift, 0.0)
        pred = engine.predict(tables, u)  # SCALE s_t p(z_t+1 | m_1:t)
        if track_support:
            support = engine.reachable(tables, support * (le > -jnp.inf).astype(u.dtype))
        lost = lost_mass(engine, s, pred, support if track_support else None, scale=u_sum)
        to_alpha = inv_s * (1.0 / SCALE)
        if keep == "variables":
            kept = tuple(y * to_alpha[:, None] for y in variables_in_carry(engine, u))
        else:
            kept = u * per_seq(to_alpha) if keep == "joint" else None
        return (pred, inv_s, u, support), (kept, logc, jnp.any(lost & valid))

    return step


def _log_start(engine: Engine, tables: Tables, b: int):
    """The log-space filter's carry before step 0: (log prior, log alpha_prev), canonical [B, *sizes]."""
    init = jnp.broadcast_to(engine.from_carry(safe_log(tables.initial)), (b,) + engine.sizes)
    return init, init


def _log_step(engine: Engine, tables: Tables, b: int, keep: str):
    """One filter step in log space: (carry, (e_t, _, valid_t)) -> (carry, (kept, log c_t [B], False)).

    log alpha_t = log prior_t + e_t - log c_t with log c_t = logsumexp(log prior_t + e_t), both with e_t's
    maximum shift_t taken out (`_shifts`); a step no state can explain (log c_t = -inf) keeps the previous
    belief.
    """
    log_mask, log_inv_norm = engine.log_mask(), engine.log_inv_norm(tables)
    ones = (b,) + (1,) * len(engine.sizes)

    def step(carry, xs):
        lprior, la_prev = carry
        le, shift, valid = xs
        lu = lprior + (le - shift.reshape(ones))
        logc = safe_logsumexp(lu.reshape(b, -1), axis=-1)
        ok = jnp.isfinite(logc) & valid
        la = jnp.where(ok.reshape(ones), lu - jnp.where(ok, logc, 0.0).reshape(ones), la_prev)
        logc = jnp.where(valid, logc + shift, 0.0)
        kept = {"none": None, "variables": variables_from_log(engine, la), "joint": la}[keep]
        lprior = log_sum_product(engine.forward_plan, tables.log_factors, la + log_inv_norm) + log_mask
        return (lprior, la), (kept, logc, jnp.zeros((), bool))

    return step


def _linear_back_step(engine: Engine, tables: Tables, keep: str, shape: tuple, dtype=jnp.float32):
    """One smoother step in linear space: (beta_t+1, (alpha_t, e_t+1, shift_t+1, valid_t+1, valid_t)) ->
    (beta_t, (kept gamma_t, underflowed [])). shape: the carry's [*carry]; dtype: the messages' (the filter
    carry's, so that float64 parameters under jax_enable_x64 run in float64 throughout).

    beta_t = back_predict(v) / s_v with v = beta_t+1 exp(e_t+1 - shift_t+1) and s_v = sum_z' v (so beta_t
    <= 1 and its scale is reset every step), uniform after a sequence's last step; gamma_t = alpha_t beta_t
    / z. beta travels as (w, scale [B], offset [B]) = w scale + offset, so that neither the normalisation
    nor the choice of uniform costs a pass over [*carry]: both fuse into the next reads. The test for lost
    precision is on the sums that matter: s_v and z = sum_z alpha_t beta_t (gamma's normaliser).
    """
    per_seq = engine.per_sequence
    mask = 1.0 if engine.state_mask is None else engine.states_in_carry(engine.state_mask)
    b = shape[engine.batch_axis]
    start = (jnp.zeros(shape, dtype), jnp.zeros(b, dtype), jnp.full(b, 1.0 / engine.num_states, dtype))

    def step(carry, xs):
        w_next, scale_next, offset_next = carry
        alpha_t, le_n, shift_n, valid_n, valid_t = xs
        beta_next = w_next * per_seq(scale_next) + per_seq(offset_next)
        v = beta_next * jnp.exp(le_n - per_seq(shift_n)) * mask
        s_v = engine.sum_states(v)
        w = engine.back_predict(tables, v)
        # beta_t = w / s_v, or uniform after the sequence's end
        scale = jnp.where(valid_n, _divide(1.0, _positive(s_v)), 0.0)
        offset = jnp.where(valid_n, 0.0, 1.0 / engine.num_states).astype(dtype)
        g = alpha_t * (w * per_seq(scale) + per_seq(offset))
        if keep == "variables":  # z from one marginal, normalised after the reduction: [B, n_v], not [*carry]
            marginals = variables_in_carry(engine, g)
            z = jnp.sum(marginals[0], axis=1)
        else:
            z = engine.sum_states(g)
        under = jnp.any(((s_v < UNDERFLOW) & valid_n) | ((z < UNDERFLOW) & valid_t))
        inv_z = _divide(1.0, _positive(z))
        if keep == "variables":
            kept = tuple(y * inv_z[:, None] for y in marginals)
        else:
            kept = g * per_seq(inv_z)
        return (w, scale, offset), (kept, under)

    return step, start


def _log_back_step(engine: Engine, tables: Tables, keep: str, b: int):
    """One smoother step in log space: (log beta_t+1, (log alpha_t, e_t+1, _, valid_t+1, _)) -> (log beta_t,
    (kept, False)); kept: per variable [B, n_v] or the joint probabilities [B, *sizes] of gamma_t."""
    log_mask, log_inv_norm = engine.log_mask(), engine.log_inv_norm(tables)
    log_uniform = jnp.full((b,) + engine.sizes, -math.log(engine.num_states), tables.initial.dtype)
    ones = (b,) + (1,) * len(engine.sizes)

    def normalised(x):
        z = safe_logsumexp(x.reshape(b, -1), axis=-1)
        return x - jnp.where(jnp.isfinite(z), z, 0.0).reshape(ones)

    def step(lb_next, xs):
        la_t, le_n, shift_n, valid_n, _ = xs
        # e_t+1's maximum taken out (`_shifts`): a constant per sequence, which the normalisation drops anyway
        lb = log_sum_product(engine.backward_plan, tables.log_back_factors,
                             lb_next + (le_n - shift_n.reshape(ones)) + log_mask)
        lb = jnp.where(valid_n.reshape(ones), normalised(lb + log_inv_norm), log_uniform)
        lg = normalised(la_t + lb)
        kept = variables_from_log(engine, lg) if keep == "variables" else jnp.exp(lg)
        return lb, (kept, jnp.zeros((), bool))

    return step, log_uniform


def _evidence(engine: Engine, tables: Tables, metrics_tb, labels_tb, log_space: bool):
    """Evidence of a stretch of time [T, *carry] (canonical [T, B, *sizes] with log_space) and its shifts [T, B],
    in one product (the smoother and the joint passes keep [T, ...] messages as large anyway; computing it in
    pieces of time cost the joint filter 30 % and the smoother a zeroed [T, ...] buffer and a copy)."""
    le = engine.evidence(tables, metrics_tb, labels_tb)
    # the barrier keeps XLA from fusing the emission product into the scan's consumers (10-20% slower)
    le = jax.lax.optimization_barrier(engine.from_carry(le, lead=1) if log_space else le)
    return le, _shifts(engine, le, log_space)


# ---- forward -------------------------------------------------------------------------------------------
def forward_linear(engine: Engine, tables: Tables, metrics_tb, valid_tb, labels_tb, keep: str):
    """Filter in linear space. keep: "none", "variables" or "joint" (the alphas [T, *carry]).

    Returns (kept, log c [T, B], lost [], evidence [T, *carry] if keep == "joint" else None). `lost`: some
    step may have dropped mass that matters, i.e. its normaliser fell below UNDERFLOW, or a state the chain
    can reach got a predicted probability below UNDERFLOW (flushed to 0 in float32, it would stay lost
    even if later data favoured it: renormalising every step hides such a loss from the normalisers).
    Reachable = allowed by the state zeros when no CPT entry is an exact zero; otherwise the exact support
    is propagated with the indicator factors (a second, cheap predict, only then).
    """
    b = metrics_tb.shape[1]

    def run(track_support: bool):
        return scan_chunks(engine, tables, _linear_step(engine, tables, keep, track_support),
                           _linear_start(engine, tables, b, track_support), metrics_tb, valid_tb, labels_tb,
                           False, keep_evidence=keep == "joint")[1]

    # The exact support is tracked only when some CPT entry is an exact zero: one scan or the other, chosen
    # once per call, so the common case pays for no second predict and no per-step branch.
    outs = jax.lax.cond(tables.has_zeros, lambda: run(True), lambda: run(False))
    (kept, logc, lost), le = outs if keep == "joint" else (outs, None)
    return kept, logc, jnp.any(lost), le


def forward_log(engine: Engine, tables: Tables, metrics_tb, valid_tb, labels_tb, keep: str):
    """Filter in log space. keep: "none", "variables" or "joint" (log alphas [T, B, *sizes]).

    Returns (kept, log c [T, B], evidence [T, B, *sizes] if keep == "joint" else None). A step no state
    can explain has log c = -inf (the log-likelihood is -inf) and keeps the previous belief.
    """
    b = metrics_tb.shape[1]
    _, outs = scan_chunks(engine, tables, _log_step(engine, tables, b, keep), _log_start(engine, tables, b),
                          metrics_tb, valid_tb, labels_tb, True, keep_evidence=keep == "joint")
    (kept, logc, _), le = outs if keep == "joint" else (outs, None)
    return kept, logc, le


# ---- the smoother: forward-backward, checkpointed ------------------------------------------------------
SMOOTH_BYTES = 512 * 2**20  # one checkpoint chunk (nothing recomputed) while [T, B, K] float32 fits in this


def smooth_chunk_length(t_len: int, batch: int, num_states: int) -> int:
    """Steps per checkpoint chunk of `smooth_pass`: a static choice from the shapes.

    T itself while one [T, B, K] float32 array fits SMOOTH_BYTES: one chunk, nothing recomputed, the speed of
    a plain forward-backward (the short-sequence path, e.g. T = 120, B = 1000: 324 MB), its working set about
    five such arrays (evidence, alphas, their transposes and temporaries). Longer: about sqrt(T) steps, where
    the memory (T / C) B K (boundary carries) + C B K (one chunk's evidence and alphas) is least, at most
    CHUNK_BYTES of [C, B, K], evened out as in `chunk_length` (padding < one step per chunk); the price is
    one more forward pass (measured +40 % at T = 1e5, B = 1, against a 2.5x smaller peak).
    """
    if t_len * batch * num_states * 4 <= SMOOTH_BYTES:
        return t_len
    return _evened(t_len, min(math.isqrt(t_len - 1) + 1, CHUNK_BYTES // (4 * batch * num_states)))


def smooth_pass(engine: Engine, tables: Tables, metrics_tb, valid_tb, labels_tb, keep: str, log_space: bool,
                chunk: int):
    """Smoothed marginals p(z_t | m_1:T) by forward-backward with checkpoints every `chunk` steps.

    gamma_t = alpha_t beta_t / z_t with the filter's alpha_t = p(z_t | m_1:t) and beta_t proportional to
    p(m_t+1:T | z_t) (normalised every step). metrics [T, B, M], valid [T, B], labels [T, B, V] or None; keep:
    "variables" (per variable [T, B, n_v]) or "joint" ([T, *carry], or the probabilities [T, B, *sizes] with
    log_space). Returns (kept, log c [T, B], underflowed []: in linear space, some forward or backward step
    lost precision, the caller then redoes it with log_space; False in log space).

    With n = ceil(T / C) chunks: a forward scan over chunks 0..n-2 keeps only each chunk's entering filter
    carry (O(n B K)); a reverse scan over the chunks then recomputes a chunk's evidence and alphas from its
    carry ([C, B, K]: O(C B K)), runs the backward recursion through it, and emits the chunk's marginals and
    log c. The steps are the filter's and a plain forward-backward's (`_linear_step`, `_log_step`,
    `_linear_back_step`, `_log_back_step`), so the result is the same to rounding; the last chunk's forward
    runs once, so with one chunk (C = T) nothing is recomputed. Past step T the chain is padded with invalid
    steps (beta uniform there, as after any sequence's last step).
    """
    if log_space:
        return _smooth_chunks(engine, tables, metrics_tb, valid_tb, labels_tb, keep, True, chunk, False)

    def run(track_support: bool):
        return _smooth_chunks(engine, tables, metrics_tb, valid_tb, labels_tb, keep, False, chunk, track_support)

    # the exact support is tracked only when some CPT entry is an exact zero (as in forward_linear)
    return jax.lax.cond(tables.has_zeros, lambda: run(True), lambda: run(False))


def _smooth_chunks(engine: Engine, tables: Tables, metrics_tb, valid_tb, labels_tb, keep: str, log_space: bool,
                   c: int, track_support: bool):
    """smooth_pass in one space (and one choice of support tracking)."""
    t_len, b = metrics_tb.shape[:2]
    if log_space:
        start, filter_none = _log_start(engine, tables, b), _log_step(engine, tables, b, "none")
        filter_joint = _log_step(engine, tables, b, "joint")
        back, beta_last = _log_back_step(engine, tables, keep, b)
    else:
        start = _linear_start(engine, tables, b, track_support)
        filter_none = _linear_step(engine, tables, "none", track_support)
        filter_joint = _linear_step(engine, tables, "joint", track_support)
        back, beta_last = _linear_back_step(engine, tables, keep, start[0].shape, start[0].dtype)
    xs = (_chunked(metrics_tb, c, jnp.nan), _chunked(valid_tb, c, False),
          None if labels_tb is None else _chunked(labels_tb, c, -1))
    n = xs[1].shape[0]

    def forward(carry, xs_c):
        m, v, lab = xs_c
        le, shift = _evidence(engine, tables, m, lab, log_space)
        end, _ = jax.lax.scan(filter_none, carry, (le, shift, v))
        return end, carry

    if n > 1:
        last, starts = jax.lax.scan(forward, start, jax.tree.map(lambda x: x[:-1], xs))
        starts = jax.tree.map(lambda s, x: jnp.concatenate([s, x[None]], axis=0), starts, last)
    else:
        starts = jax.tree.map(lambda x: x[None], start)

    # Each chunk extended by the next chunk's first step (padding after the last chunk): the backward step at
    # t needs the evidence of t + 1. Its evidence is computed with the chunk's, so no [C, ...] array is
    # copied to shift it by one step; the scans read both by index.
    def extended(x, fill):
        first = jnp.concatenate([x[1:, :1], jnp.full_like(x[:1, :1], fill)], axis=0)
        return jnp.concatenate([x, first], axis=1)

    xs_ext = (extended(xs[0], jnp.nan), extended(xs[1], False), None if xs[2] is None else extended(xs[2], -1))

    def backward(beta_next, xs_c):
        (m, v, lab), carry = xs_c  # m, v, lab: C + 1 steps
        le, shift = _evidence(engine, tables, m, lab, log_space)
        steps = jnp.arange(c)
        _, (alphas, logc, lost) = jax.lax.scan(lambda a, t: filter_joint(a, (le[t], shift[t], v[t])), carry, steps)
        beta, (kept, under) = jax.lax.scan(
            lambda b_, t: back(b_, (alphas[t], le[t + 1], shift[t + 1], v[t + 1], v[t])), beta_next, steps,
            reverse=True)
        return beta, (kept, logc, jnp.any(lost) | jnp.any(under))

    _, (kept, logc, under) = jax.lax.scan(backward, beta_last, (xs_ext, starts), reverse=True)
    kept, logc = _unchunk((kept, logc), t_len)
    return kept, logc, jnp.any(under)


# ---- Viterbi -------------------------------------------------------------------------------------------
def viterbi_log(engine: Engine, tables: Tables, metrics_tb, valid_tb, labels_tb):
    """The joint MAP path: (joint state indices [T, B], max_z log p(z_1:T, m_1:T) [B])."""
    t_len, b = metrics_tb.shape[:2]
    k = engine.num_states
    # messages [K, B] (batch last, as factored.max_product takes them); the evidence comes batch-major
    log_mask = jnp.reshape(engine.log_mask(), (-1, 1)) if engine.state_mask is not None else 0.0
    log_inv_norm = 0.0 if tables.inv_norm is None else jnp.moveaxis(engine.log_inv_norm(tables), 0, -1)
    init = jnp.broadcast_to(safe_log(engine.from_carry(tables.initial)).reshape(k, 1), (k, b))

    def step(carry, xs):
        lprior, delta_prev = carry
        le, shift, valid = xs
        # e_t's maximum taken out first (`_shifts`): with |e_t| ~ 1e9 the float32 sum would drop the prior
        new = lprior + (jnp.moveaxis(le, 0, -1).reshape(k, b) - shift[None, :])
        mx = finite_max(new, 0)  # keeps float32 precision over long sequences
        delta = jnp.where(valid[None, :], new - mx[None, :], delta_prev)
        best, pointers = max_product(engine.forward_plan, tables.log_factors,
                                     (delta.reshape(engine.sizes + (b,)) + log_inv_norm))
        return (best.reshape(k, b) + log_mask, delta), (pointers, jnp.where(valid, mx + shift, 0.0))

    # the per-step maxima are summed after the scan, as the filter's log-normalisers are: added up one step
    # at a time in float32 they drifted by 7e-6 relative (1.9 nats) over T = 1e5 steps
    (_, delta), (pointers, maxima) = scan_chunks(engine, tables, step, (init, init), metrics_tb, valid_tb,
                                                 labels_tb, True)
    logp = jnp.sum(maxima, axis=0)
    last = jnp.argmax(delta, axis=0).astype(jnp.int32)

    # the pointers of step t map a state at t+1 to its best predecessor at t; padding steps hold the state
    def back(z, xs):
        pointers_t, valid_next = xs
        prev = jnp.where(valid_next, previous_state(engine.forward_plan, pointers_t, z[:, None])[:, 0], z)
        return prev, prev

    _, path = jax.lax.scan(back, last, (jax.tree.map(lambda p: p[:-1], pointers), valid_tb[1:]), reverse=True)
    return jnp.concatenate([path, last[None]], axis=0), logp + jnp.max(delta, axis=0)
