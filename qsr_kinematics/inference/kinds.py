"""Observation-group kinds: per-call tables and log-densities log p(m_g,observed | configuration s).

Every kind scores x [T, B, d] (NaN = missing) for all S configurations at once, exactly marginalising the
missing metrics, and gives 0 where the group has nothing observed:

gaussian    N(x_o | mu_o, S_oo)                                                   (emissions.py)
student_t   t_nu(x_o | mu_o, S_oo) = Gamma((nu+d_o)/2) / (Gamma(nu/2) (nu pi)^(d_o/2) |S_oo|^(1/2))
            * (1 + delta^2 / nu)^(-(nu+d_o)/2),   delta^2 the Mahalanobis distance (marginals of a t are t's)
mixture     sum_k w_k N(x_o | mu_ko, S_k,oo)                                      (marginals of a mixture)
threshold   p(m | label) = int_{I(label)} p(u | I) N(m; u, sigma^2) du, one metric m, I(label) the label's
            interval of the rule; p(u | I) uniform on a bounded [a, b):
                (Phi((b - m)/sigma) - Phi((a - m)/sigma)) / (b - a),
            exponential with mean excess s on an open one ([a, inf): u - a ~ Exp(1/s); mirrored below):
                (1/s) exp((a - m)/s + sigma^2 / (2 s^2)) Phi((m - a)/sigma - sigma/s).
            Normalised in m; as sigma -> 0 it is the rule itself (inside the interval, 0 outside).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import gammaln, log_ndtr

from ..params import full_covariance, group_config_shape
from . import emissions

LOG_PI = math.log(math.pi)
HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


# ---- tables: a group's parameters with configurations flattened in the carry's order -----------------------
def _flatten_configs(a, order, n_cfg: int):
    """a [*cfg, ...] -> [S, ...] with the configuration axes permuted by `order` first."""
    a = jnp.asarray(a)
    a = jnp.transpose(a, list(order) + list(range(n_cfg, a.ndim)))
    return a.reshape((-1,) + a.shape[n_cfg:])


def group_table(spec, g: int, gp, order, pattern_tables: bool = False, config_shape=None) -> tuple:
    """The per-call table of group g (a tuple of arrays, by kind), configurations in carry order `order`.

    gaussian: (centre [d], mean [S, d], cov [S, d, d], all patterns' W [2^d, F, S] or None)
    student_t: (centre, mean [S, d], cov [S, d, d], dof [S]);  mixture: (centre, log weights [S, K],
    mean [S K, d], cov [S K, d, d]);  threshold: (boundaries [n_b], sigma [], tails [2], outlier_weight [],
    outlier_scale []).
    config_shape: the configuration axes gp has (the spec's by default; () for one configuration's
    parameters, which gives S = 1).
    """
    group = spec.observations[g]
    cfg = group_config_shape(spec, g) if config_shape is None else tuple(config_shape)
    d, n = len(group.metrics), len(cfg)
    if group.kind == "threshold":
        return tuple(jnp.asarray(a) for a in gp)
    comp = cfg + ((group.components,) if group.kind == "mixture" else ())
    mean = _flatten_configs(gp.mean, order, n).reshape(-1, d)
    cov = _flatten_configs(full_covariance(group.covariance, jnp.asarray(gp.cov), comp, d), order, n).reshape(-1, d, d)
    centre = emissions.group_centre(mean)
    if group.kind == "gaussian":
        return centre, mean, cov, emissions.pattern_table(mean, cov, centre) if pattern_tables else None
    if group.kind == "student_t":
        return centre, mean, cov, _flatten_configs(gp.dof, order, n)
    return centre, jnp.log(_flatten_configs(gp.weights, order, n)), mean, cov


# ---- log-densities ----------------------------------------------------------------------------------------
def group_loglik(spec, g: int, table: tuple, x, label_interval=None, batch_last: bool = False):
    """log p(x_observed | s) for x [T, B, d]: [T, B, S] ([T, S, B] with batch_last), 0 where nothing of the
    group is observed. label_interval: threshold groups' interval per configuration [S] (static)."""
    kind = spec.observations[g].kind
    if kind == "gaussian":
        return emissions.loglik_any_pattern(x, *table, batch_last=batch_last)
    if kind == "threshold":
        ll = interval_loglik(x[..., 0], *table, outliers=spec.observations[g].outliers)  # [T, B, intervals]
        # labels from intervals by a product with the one-hot [S, intervals] (exact: one nonzero term per
        # label), not a gather: XLA fuses the normal CDFs into a gather and evaluates them once per label (9
        # times over for a QTC symbol's 27 labels), a product's operand once at the intervals' size
        onehot = jnp.asarray(np.eye(ll.shape[-1])[label_interval], ll.dtype)  # [S, intervals]
        return jnp.einsum("tbi,si->tsb" if batch_last else "tbi,si->tbs", ll, onehot,
                          precision=jax.lax.Precision.HIGHEST)  # full float32 (no TF32 on GPUs)
    if kind == "student_t":
        centre, mean, cov, dof = table
        nu = dof[:, None] if batch_last else dof

        def weights_for(p):
            return emissions.coefficients(mean, cov, centre, p, normalised=False, with_logdet=True)

        def finish(q, logdet, p):
            d_o = jnp.sum((jnp.asarray(p) >> jnp.arange(x.shape[-1])) & 1).astype(q.dtype)
            ld = logdet[:, None] if batch_last else logdet
            return (gammaln(0.5 * (nu + d_o)) - gammaln(0.5 * nu) - 0.5 * d_o * (jnp.log(nu) + LOG_PI)
                    - 0.5 * ld - 0.5 * (nu + d_o) * jnp.log1p(-2.0 * q / nu))

        return emissions.any_pattern(x, centre, weights_for, finish, batch_last)
    centre, log_w, mean, cov = table  # mixture
    s, k = log_w.shape

    def weights_for(p):
        return emissions.coefficients(mean, cov, centre, p), None

    def finish(q, aux, p):
        if batch_last:  # q [T, S K, B]
            return jax.nn.logsumexp(q.reshape(q.shape[0], s, k, -1) + log_w[..., None], axis=2)
        return jax.nn.logsumexp(q.reshape(q.shape[:2] + (s, k)) + log_w, axis=-1)

    return emissions.any_pattern(x, centre, weights_for, finish, batch_last)


def _log1mexp(a):
    """log(1 - exp(a)) for a < 0, accurate near 0 and far below it (each branch fed values it is finite on,
    so that gradients stay finite)."""
    near = a > -0.6931472
    return jnp.where(near, jnp.log(-jnp.expm1(jnp.where(near, a, -1.0))),
                     jnp.log1p(-jnp.exp(jnp.where(near, -1.0, a))))


def _log_ndtr_difference(hi, lo):
    """log(Phi(hi) - Phi(lo)) for hi > lo, without cancellation: on the upper tail Phi(-lo) - Phi(-hi); for a
    narrow interval (hi - lo < 1e-3, where float32 Phis are too close) the midpoint rule phi(mid) (hi - lo)."""
    upper = lo > 0
    a = jnp.where(upper, -lo, hi)
    b = jnp.where(upper, -hi, lo)
    la, lb = log_ndtr(a), log_ndtr(b)
    width = hi - lo
    narrow = width < 1e-3
    wide = la + _log1mexp(jnp.where(narrow, -1.0, jnp.minimum(lb - la, -1e-30)))
    mid = 0.5 * (hi + lo)
    return jnp.where(narrow, -0.5 * mid * mid - HALF_LOG_2PI + jnp.log(jnp.maximum(width, 1e-30)), wide)


def _log_mills(y):
    """y^2/2 + log Phi(-y) (the log of sqrt(2 pi) times the Mills ratio) for y >= 0: direct below 10, the
    asymptotic series above (where log Phi(-y) ~ -y^2/2 would cancel in float32)."""
    ys = jnp.maximum(y, 10.0)
    inv2 = 1.0 / (ys * ys)
    series = -jnp.log(ys) - HALF_LOG_2PI + jnp.log1p(inv2 * (-1.0 + inv2 * (3.0 - 15.0 * inv2)))
    yd = jnp.minimum(y, 10.0)
    return jnp.where(y < 10.0, 0.5 * yd * yd + log_ndtr(-yd), series)


def _log_exponential_tail(w, r, log_rate):
    """log of the density of u + noise, with u - a ~ Exp(rate) and noise ~ N(0, sigma^2), at w = (m - a)/sigma,
    r = rate sigma: log rate - r w + r^2/2 + log Phi(w - r), written without cancellation on both sides."""
    y = r - w
    direct = r * (0.5 * r - w) + log_ndtr(-y)            # m above the boundary: exp(-rate (m - a)) decay
    gaussian = -0.5 * w * w + _log_mills(jnp.maximum(y, 0.0))  # m below it: the Gaussian's own decay
    return log_rate + jnp.where(y <= 0, direct, gaussian)


def threshold_loglik(m, boundaries, sigma, tails):
    """log p(m | interval i) for m [...] (NaN = missing -> 0) and every interval: [..., n_b + 1].

    boundaries [n_b] increasing, sigma [] > 0 (or one per row, [..., 1]), tails [2] the mean excess on the lower
    and upper open intervals.
    """
    observed = ~jnp.isnan(m)
    m = jnp.where(observed, m, boundaries[0])[..., None]
    lower = _log_exponential_tail((boundaries[0] - m) / sigma, sigma / tails[0], -jnp.log(tails[0]))
    upper = _log_exponential_tail((m - boundaries[-1]) / sigma, sigma / tails[1], -jnp.log(tails[1]))
    parts = [lower]
    # one bounded interval at a time ([..., 1] each), not all of them as one [..., n_b - 1] array: XLA on CPU
    # compiled the latter into a loop about 6x slower (QDC's three bounded intervals, 47 x 1000 rows: 7.1 ms
    # against 1.1 ms; the same values to 2e-6)
    for k in range(boundaries.shape[0] - 1):
        a, b = boundaries[k], boundaries[k + 1]
        parts.append(_log_ndtr_difference((b - m) / sigma, (a - m) / sigma) - jnp.log(b - a))
    parts.append(upper)
    ll = jnp.concatenate(parts, axis=-1)
    return jnp.where(observed[..., None], ll, 0.0)


def interval_loglik(m, boundaries, sigma, tails, outlier_weight, outlier_scale, outliers: bool):
    """log p(m | interval) [..., n_b + 1] of a Threshold's fields: threshold_loglik, or with outliers (static)
    the two-scale mixture (1 - w) p_sigma + w p_(r sigma); clamped finite (only |m - b| / sigma > 1e19
    reaches -inf), so that weighting it by labels (a product with their one-hot intervals, or fitting
    weights) stays exact."""
    if not outliers:
        ll = threshold_loglik(m, boundaries, sigma, tails)
    else:
        # both scales in one call, over the rows stacked twice with their sigma each: two calls combined
        # were fused by XLA on CPU into one loop that ran 3-5x slower than the two densities computed apart
        # (docs/performance.md); missing rows score 0 in both terms, and log((1 - w) + w) = 0 there too
        n = m.shape[0]
        scales = jnp.concatenate([jnp.broadcast_to(sigma, m.shape),
                                  jnp.broadcast_to(sigma * outlier_scale, m.shape)])[..., None]
        both = threshold_loglik(jnp.concatenate([m, m]), boundaries, scales, tails)
        ll = jnp.logaddexp(jnp.log1p(-outlier_weight) + both[:n], jnp.log(outlier_weight) + both[n:])
    return jnp.maximum(ll, jnp.finfo(ll.dtype).min)


def label_intervals(spec, g: int) -> np.ndarray | None:
    """A threshold group's interval per label of its variable [n_v] (None for the other kinds)."""
    group = spec.observations[g]
    if group.kind != "threshold":
        return None
    return group.rule.interval_of_labels(spec.variable(group.given[0]).labels)
