"""Gaussian observation log-likelihoods for every configuration at once, with exact missing-data marginals.

For one group over d metrics and an observed subset o (a missingness pattern), the marginal over x_o is
N(mu_o, S_oo). Its log-density is quadratic in x, so for all S configurations at once
    log N(x_o | mu_o[s], S_oo[s]) = phi(x) @ W_o[:, s],   phi(x) = [1, x_i, x_i x_j (i <= j)]
with x centred (for float32 accuracy) and unobserved entries set to 0. The coefficients of all 2^d patterns
of a pattern known only at run time come from one masked Cholesky (`coefficients`); scoring does one matrix
product per pattern present (`loglik_any_pattern`), so missingness is data, never a compile-time constant. A fully missing group
contributes 0.
"""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np

LOG_2PI = math.log(2 * math.pi)


def num_features(d: int) -> int:
    return 1 + d + d * (d + 1) // 2


def _pairs(d: int) -> tuple[np.ndarray, np.ndarray]:
    ij = np.array(list(itertools.combinations_with_replacement(range(d), 2)), dtype=np.int32).reshape(-1, 2)
    return ij[:, 0], ij[:, 1]


def pattern_index(observed: np.ndarray | jnp.ndarray) -> jnp.ndarray:
    """observed [..., d] bool -> pattern id [...] = sum_i observed_i 2^i."""
    d = observed.shape[-1]
    return jnp.sum(observed.astype(jnp.int32) * (2 ** jnp.arange(d, dtype=jnp.int32)), axis=-1)


def pattern_members(pattern: int, d: int) -> tuple[int, ...]:
    return tuple(i for i in range(d) if (pattern >> i) & 1)


def features(x: jnp.ndarray, centre: jnp.ndarray) -> jnp.ndarray:
    """x [..., d] with NaN = missing -> phi [..., 1 + d + d(d+1)/2] of the centred, zero-filled x."""
    d = x.shape[-1]
    xc = jnp.where(jnp.isnan(x), 0.0, x - centre)
    i, j = _pairs(d)
    return jnp.concatenate([jnp.ones(x.shape[:-1] + (1,), x.dtype), xc, xc[..., i] * xc[..., j]], axis=-1)


def group_centre(mean: jnp.ndarray) -> jnp.ndarray:
    """A fixed point to centre features on (mean of the means; no gradient flows through it)."""
    return jax.lax.stop_gradient(jnp.mean(mean, axis=0))


def _observed_bits(pattern, d: int, dtype):
    """pattern id (int or traced) -> observed [d] as 0/1 of `dtype`."""
    return ((jnp.asarray(pattern)[..., None] >> jnp.arange(d)) & 1).astype(dtype)


def coefficients(mean: jnp.ndarray, cov: jnp.ndarray, centre: jnp.ndarray, pattern, normalised: bool = True,
                 with_logdet: bool = False):
    """W [..., F, S] with phi(x) @ W = log N(x_o | mean_o, cov_oo) for the observed set o of `pattern` (an int,
    a traced int, or an array of them for [..., F, S]); pattern 0 gives W = 0.

    The masked covariance  C = D S D + (I - D)  (D = diag(o)) is block diagonal with S_oo and an identity, so
    one Cholesky gives log det S_oo and inv(S_oo) embedded, for a pattern known only at run time.
    normalised=False: without -0.5 log det S_oo - 0.5 |o| log 2 pi, i.e. phi @ W = -0.5 (Mahalanobis distance)^2;
    with_logdet: also return log det S_oo [..., S]. mean [S, d], cov [S, d, d], centre [d].
    """
    s, d = mean.shape
    observed = _observed_bits(pattern, d, mean.dtype)[..., None, :]  # [..., 1, d]
    outer = observed[..., :, None] * observed[..., None, :]
    eye = jnp.eye(d, dtype=mean.dtype)
    masked = cov * outer + eye * (1.0 - observed)[..., None, :]  # [..., S, d, d]
    chol = jnp.linalg.cholesky(masked)
    prec = jax.scipy.linalg.cho_solve((chol, True), jnp.broadcast_to(eye, masked.shape)) * outer
    mu = mean - centre
    p_mu = jnp.einsum("...sij,sj->...si", prec, mu)
    logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)
    const = -0.5 * jnp.sum(mu * p_mu, axis=-1)
    if normalised:
        const = const - 0.5 * logdet - 0.5 * jnp.sum(observed, -1) * LOG_2PI
    i, j = _pairs(d)
    quad = jnp.where(i == j, -0.5, -1.0) * prec[..., i, j]
    w = jnp.concatenate([const[..., None], p_mu, quad], axis=-1)  # [..., S, F]
    w = w * (jnp.asarray(pattern) > 0).astype(w.dtype)[..., None, None]  # a fully missing group scores 0
    w = jnp.swapaxes(w, -1, -2)
    return (w, logdet) if with_logdet else w


def pattern_table(mean: jnp.ndarray, cov: jnp.ndarray, centre: jnp.ndarray) -> jnp.ndarray:
    """W [2^d, F, S]: the coefficients of every missingness pattern at once (for gathering per row)."""
    return coefficients(mean, cov, centre, jnp.arange(2 ** mean.shape[-1]))


def any_pattern(x: jnp.ndarray, centre: jnp.ndarray, weights_for, finish=None, batch_last: bool = False):
    """The per-pattern driver of every quadratic-form density: for x [T, B, d] (NaN = missing), each pattern p
    present (a `lax.cond` skips the absent ones) gets (W [F, S'], aux) = weights_for(p), the quadratic form
    q = phi(x) @ W [T, B, S'] ([T, S', B] with batch_last) and the density finish(q, aux, p) [T, B, S] on its
    rows (finish None: q itself). Rows with nothing observed score 0. Patterns are data: a new occlusion
    pattern never recompiles."""
    t, b, d = x.shape
    phi = features(x, centre)  # [T, B, F]
    pat = pattern_index(~jnp.isnan(x))  # [T, B]

    def product(phi_p, w):  # phi_p [T, B, F], w [F, S']
        if not batch_last:
            return phi_p @ w
        if b < w.shape[0]:
            # the batched product below materialises w broadcast over T ([T, S', F]: F / B times the output,
            # 2.9 GB at B = 1 for a chunk of 50 000 steps of qsrnet); at B < F the transpose of phi @ w is less
            return jnp.swapaxes(phi_p @ w, 1, 2)
        return jax.lax.dot_general(jnp.broadcast_to(w.T, (t,) + w.T.shape), phi_p, (((2,), (2,)), ((0,), (0,))))

    sel = pat[:, None, :] if batch_last else pat[..., None]
    full = 2**d - 1

    def only(p):
        # a quadratic form needs no select over [T, B, S]: rows of other patterns get zero features, so their
        # product is exactly 0 (finite weights) and o + 0 = o; one pass over the output less
        return phi * (pat == p)[..., None].astype(phi.dtype)

    def score(p, o):
        w, aux = weights_for(p)
        if finish is None:
            return o + product(only(p), w)
        return jnp.where(sel == p, finish(product(phi, w), aux, p), o)

    def add_pattern(p, out):
        return jax.lax.cond(jnp.any(pat == p), lambda o: score(p, o), lambda o: o, out)

    # the fully observed pattern is the common case: scored for every row first, the others patched in
    w_full, aux_full = weights_for(full)
    if finish is None:
        out = product(only(full), w_full)
    else:
        out = jnp.where(sel == full, finish(product(phi, w_full), aux_full, full), 0.0)
    return jax.lax.fori_loop(1, full, add_pattern, out)


def loglik_any_pattern(x: jnp.ndarray, centre: jnp.ndarray, mean: jnp.ndarray, cov: jnp.ndarray,
                       table: jnp.ndarray | None = None, batch_last: bool = False):
    """log N(x_observed | mean_s, cov_s) for x [T, B, d] with any missingness: [T, B, S], or [T, S, B] with
    batch_last (`any_pattern`: one matrix product per pattern present). With a precomputed `table`
    ([2^d, F, S], `pattern_table`) small inputs (online steps) gather each row's coefficients instead: work
    N x F x S whatever the patterns.
    """
    t, b, d = x.shape
    if table is not None and t * b <= 64:
        phi = features(x, centre)
        ll = jnp.einsum("tbf,tbfs->tbs", phi, table[pattern_index(~jnp.isnan(x))])
        return jnp.swapaxes(ll, 1, 2) if batch_last else ll

    def weights_for(p):
        return (table[p] if table is not None else coefficients(mean, cov, centre, p)), None

    return any_pattern(x, centre, weights_for, batch_last=batch_last)


def present_patterns(x: np.ndarray) -> tuple[int, ...]:
    """The missingness patterns of x [..., d] (host-side, concrete data), sorted."""
    x = np.asarray(x)
    d = x.shape[-1]
    pat = (~np.isnan(x.reshape(-1, d))).astype(np.int64) @ (2 ** np.arange(d))
    return tuple(int(p) for p in np.unique(pat))
