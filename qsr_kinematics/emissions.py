"""Gaussian observation log-likelihoods for every configuration at once, with exact missing-data marginals.

For one group over d metrics and an observed subset o (a missingness pattern), the marginal over x_o is
N(mu_o, S_oo). Its log-density is quadratic in x, so for all S configurations at once
    log N(x_o | mu_o[s], S_oo[s]) = phi(x) @ W_o[:, s],   phi(x) = [1, x_i, x_i x_j (i <= j)]
with x centred (for float32 accuracy) and unobserved entries set to 0. One matrix product per pattern
present in the data; a fully missing group contributes 0.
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


def pattern_coefficients(mean: jnp.ndarray, cov: jnp.ndarray, pattern: int, centre: jnp.ndarray) -> jnp.ndarray:
    """W [F, S] such that phi(x) @ W = log N(x_o | mean_o, cov_oo) for the observed set o of `pattern`.

    mean [S, d], cov [S, d, d] (full matrices), centre [d].
    """
    s, d = mean.shape
    o = np.array(pattern_members(pattern, d), dtype=np.int32)
    cov_oo = cov[:, o[:, None], o[None, :]]
    chol = jnp.linalg.cholesky(cov_oo)
    eye = jnp.broadcast_to(jnp.eye(len(o), dtype=mean.dtype), cov_oo.shape)
    prec_oo = jax.scipy.linalg.cho_solve((chol, True), eye)
    prec = jnp.zeros((s, d, d), mean.dtype).at[:, o[:, None], o[None, :]].set(prec_oo)
    mu = mean - centre
    p_mu = jnp.einsum("sij,sj->si", prec, mu)
    logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)
    const = -0.5 * jnp.sum(mu * p_mu, axis=-1) - 0.5 * logdet - 0.5 * len(o) * LOG_2PI
    i, j = _pairs(d)
    quad = jnp.where(i == j, -0.5, -1.0) * prec[:, i, j]
    return jnp.concatenate([const[:, None], p_mu, quad], axis=-1).T


def group_centre(mean: jnp.ndarray) -> jnp.ndarray:
    """A fixed point to centre features on (mean of the means; no gradient flows through it)."""
    return jax.lax.stop_gradient(jnp.mean(mean, axis=0))


def group_coefficients(mean: jnp.ndarray, cov: jnp.ndarray, patterns: tuple[int, ...]):
    """(centre [d], W [len(patterns), F, S]) for the listed missingness patterns (pattern 0 gives W = 0)."""
    centre = group_centre(mean)
    f, s = num_features(mean.shape[-1]), mean.shape[0]
    ws = [jnp.zeros((f, s), mean.dtype) if p == 0 else pattern_coefficients(mean, cov, p, centre)
          for p in patterns]
    return centre, jnp.stack(ws)


def loglik_selected(x: jnp.ndarray, centre: jnp.ndarray, coefs: jnp.ndarray, patterns: tuple[int, ...],
                    batch_last: bool = False):
    """log p(x_observed | s) for x [T, B, d]: [T, B, S], or [T, S, B] with batch_last.

    One matrix product per listed pattern (suits large inputs with few patterns present); rows whose
    pattern is not listed are scored 0. batch_last produces the layout directly from a batched (over T)
    matrix product, with no transpose.
    """
    phi = features(x, centre)  # [T, B, F]
    t = x.shape[0]

    def product(w):  # w [F, S]
        if not batch_last:
            return phi @ w
        wb = jnp.broadcast_to(w.T, (t,) + w.T.shape)  # [T, S, F]
        return jax.lax.dot_general(wb, phi, (((2,), (2,)), ((0,), (0,))))

    if len(patterns) == 1:  # a single pattern covers every row: no selection needed
        return product(coefs[0])
    pat = pattern_index(~jnp.isnan(x))  # [T, B]
    pat = pat[:, None, :] if batch_last else pat[..., None]
    out = None
    for i, p in enumerate(patterns):
        if p != 0:
            ll = product(coefs[i])
            out = jnp.where(pat == p, ll, 0.0 if out is None else out)
    return jnp.zeros_like(product(coefs[0])) if out is None else out


def loglik_gathered(x: jnp.ndarray, centre: jnp.ndarray, coefs_all: jnp.ndarray) -> jnp.ndarray:
    """log p(x_observed | s) [N, S] with each row's own pattern coefficients gathered from all 2^d.

    Suits small N (online filtering): work is N x F x S whatever the patterns.
    """
    phi = features(x, centre)
    w = coefs_all[pattern_index(~jnp.isnan(x))]
    return jnp.einsum("nf,nfs->ns", phi, w)


def group_loglik(x: jnp.ndarray, mean: jnp.ndarray, cov: jnp.ndarray, patterns: tuple[int, ...],
                 batch_last: bool = False) -> jnp.ndarray:
    """log p(x_observed | s) for every configuration s: x [T, B, d] (NaN = missing) -> [T, B, S] ([T, S, B]).

    mean [S, d], cov [S, d, d]; patterns: the missingness patterns present in x (see `present_patterns`).
    """
    centre, coefs = group_coefficients(mean, cov, patterns)
    return loglik_selected(x, centre, coefs, patterns, batch_last)


def present_patterns(x: np.ndarray) -> tuple[int, ...]:
    """The missingness patterns of x [..., d] (host-side, concrete data), sorted."""
    x = np.asarray(x)
    d = x.shape[-1]
    pat = (~np.isnan(x.reshape(-1, d))).astype(np.int64) @ (2 ** np.arange(d))
    return tuple(int(p) for p in np.unique(pat))


def all_patterns(d: int) -> tuple[int, ...]:
    return tuple(range(2**d))
