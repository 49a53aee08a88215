"""An independent brute-force reference: the dense joint HMM of a spec, in numpy float64.

Built by enumerating every joint state and every transition; emissions from scipy's multivariate normal on
the observed metrics. Only for small specs (K up to a few hundred).
"""

import itertools

import numpy as np
from scipy import integrate
from scipy.special import logsumexp
from scipy.stats import multivariate_normal, multivariate_t, norm


def dense_model(spec, params):
    sizes = spec.sizes
    states = list(itertools.product(*[range(n) for n in sizes]))
    k = len(states)
    parents = [[spec.index(p) for p in var.parents] for var in spec.variables]
    trans = np.ones((k, k))
    for i, z in enumerate(states):
        for j, z2 in enumerate(states):
            for v in range(len(sizes)):
                trans[i, j] *= float(np.asarray(params.transitions[v])[tuple(z[u] for u in parents[v]) + (z2[v],)])
    if spec.initial == "joint":
        init = np.asarray(params.initial[0], dtype=float).reshape(-1)
    else:
        init = np.array([np.prod([float(params.initial[v][z[v]]) for v in range(len(sizes))]) for z in states])
    allowed = np.ones(k)
    for zero in spec.state_zeros:
        for i, z in enumerate(states):
            if all(spec.variables[spec.index(n)].labels[z[spec.index(n)]] == lab for n, lab in zero.state.items()):
                allowed[i] = 0.0
    # the model renormalises over allowed states: p(z_1) and every row p(z' | z) (what `sample` draws)
    init = init * allowed
    trans = trans * allowed[None, :]
    rows = trans.sum(axis=1, keepdims=True)
    return states, init / init.sum(), trans / np.where(rows > 0, rows, 1.0)


def full_cov(kind, cov, d):
    cov = np.asarray(cov, dtype=float)
    if kind == "full":
        return cov
    if kind == "diag":
        return np.eye(d) * cov[..., None, :]
    if kind == "tied":
        return cov
    return np.eye(d) * cov[..., None, None]


def outlier_noise(group, gp) -> tuple[float, float]:
    """A threshold group's (outlier share, outlier scale); (0, 1) without outliers."""
    return (float(gp.outlier_weight), float(gp.outlier_scale)) if group.outliers else (0.0, 1.0)


def threshold_logpdf(m, boundaries, sigma, tails, interval, outlier_weight=0.0, outlier_scale=1.0):
    """log int_I p(u | I) N(m; u, sigma^2) du by numerical quadrature (scipy.integrate.quad, float64), the
    integrand scaled by its value near its peak u* so that points far from the interval stay in range. With
    an outlier share w: log((1 - w) that + w the same with sigma x outlier_scale), each by its own quadrature."""
    if outlier_weight > 0:
        core = threshold_logpdf(m, boundaries, sigma, tails, interval)
        wide = threshold_logpdf(m, boundaries, sigma * outlier_scale, tails, interval)
        return np.logaddexp(np.log1p(-outlier_weight) + core, np.log(outlier_weight) + wide)
    b = np.asarray(boundaries, float)
    sigma = float(sigma)
    if interval == 0:
        s = float(tails[0])
        lo, hi = b[0] - 80 * s - 80 * sigma, b[0]
        log_dens = lambda u: -(b[0] - u) / s - np.log(s)  # noqa: E731
        peak = m + sigma**2 / s
    elif interval == len(b):
        s = float(tails[1])
        lo, hi = b[-1], b[-1] + 80 * s + 80 * sigma
        log_dens = lambda u: -(u - b[-1]) / s - np.log(s)  # noqa: E731
        peak = m - sigma**2 / s
    else:
        lo, hi = b[interval - 1], b[interval]
        log_dens = lambda u: -np.log(hi - lo)  # noqa: E731
        peak = m
    peak = min(max(peak, lo), hi)

    def log_f(u):
        return log_dens(u) + norm.logpdf(m, u, sigma)

    top = log_f(peak)
    a, c = max(lo, peak - 40 * sigma), min(hi, peak + 40 * sigma)
    val, _ = integrate.quad(lambda u: np.exp(log_f(u) - top), a, c, points=[peak] if a < peak < c else None,
                            limit=400, epsabs=0, epsrel=1e-10)
    return top + np.log(val)


def _group_logpdf(group, gp, cfg, xo, o):
    """One configuration's log-density of the observed columns o of rows xo [N, |o|] (scipy)."""
    d = len(group.metrics)
    if group.kind == "threshold":
        raise AssertionError("threshold groups are scored elementwise")
    mean = np.asarray(gp.mean, dtype=float)
    if group.kind == "mixture":
        cov = full_cov(group.covariance, gp.cov, d)
        w = np.asarray(gp.weights, float)[cfg]
        parts = []
        for k in range(group.components):
            c = cov if group.covariance == "tied" else cov[cfg + (k,)]
            parts.append(np.log(w[k]) + np.atleast_1d(multivariate_normal.logpdf(xo, mean[cfg + (k,)][o],
                                                                                  c[np.ix_(o, o)])))
        return logsumexp(np.stack(parts), axis=0)
    cov = full_cov(group.covariance, gp.cov, d)
    c = cov if group.covariance == "tied" else cov[cfg]
    if group.kind == "student_t":
        nu = float(np.asarray(gp.dof, float)[cfg])
        return np.atleast_1d(multivariate_t.logpdf(xo, mean[cfg][o], c[np.ix_(o, o)], df=nu))
    return np.atleast_1d(multivariate_normal.logpdf(xo, mean[cfg][o], c[np.ix_(o, o)]))


def emission_loglik(spec, params, states, x):
    """x [T, M] (NaN missing) -> [T, K]: scipy's log-density of each group's observed metrics, per state
    (threshold groups: numerical integration, threshold_logpdf).

    Rows are grouped by missingness pattern, so long fully observed sequences stay cheap.
    """
    cols = spec.metric_columns
    out = np.zeros((x.shape[0], len(states)))
    for g, group in enumerate(spec.observations):
        idx = [cols.index(m) for m in group.metrics]
        given = [spec.index(n) for n in group.given]
        gp = params.observations[g]
        xg = x[:, idx]
        if group.kind == "threshold":
            interval = group.rule.interval_of_labels(spec.variable(group.given[0]).labels)
            table = {}
            for t in np.flatnonzero(~np.isnan(xg[:, 0])):
                for lab in range(len(interval)):
                    table[t, lab] = threshold_logpdf(float(xg[t, 0]), gp.boundaries, gp.sigma, gp.tails,
                                                     int(interval[lab]), *outlier_noise(group, gp))
            for (t, lab), v in table.items():
                for i, z in enumerate(states):
                    if z[given[0]] == lab:
                        out[t, i] += v
            continue
        observed = ~np.isnan(xg)
        for pattern in {tuple(row) for row in observed}:
            o = np.array(pattern)
            rows = np.flatnonzero((observed == o).all(axis=1))
            if not o.any():
                continue
            cache = {}
            for i, z in enumerate(states):
                cfg = tuple(z[u] for u in given)
                if cfg not in cache:
                    cache[cfg] = _group_logpdf(group, gp, cfg, xg[np.ix_(rows, o)], o)
                out[rows, i] += cache[cfg]
    return out


def clamp_log_evidence(states, labels):
    """labels [T, V] (-1 = free) -> [T, K]: log 1[state k agrees with every clamped label] (0 or -inf)."""
    allowed = np.array([[all(row[v] < 0 or row[v] == z[v] for v in range(len(z))) for z in states]
                        for row in labels])
    with np.errstate(divide="ignore"):
        return np.log(allowed)


def scaled_messages(init, trans, ll):
    """Scaled forward-backward messages in float64: (alpha [T, K], beta [T, K], c [T], e [T, K], shift [T]).

    e = exp(ll - shift) with shift = max_k ll; alpha_t = p(z_t | m_1:t); c_t the normaliser of step t;
    beta scaled so that alpha * beta = p(z_t | m_1:T); xi_t = alpha_t (x) (e_t+1 beta_t+1) * trans / c_t+1.
    """
    t_len, k = ll.shape
    shift = ll.max(axis=1)
    e = np.exp(ll - shift[:, None])
    alpha = np.zeros((t_len, k))
    c = np.zeros(t_len)
    a = init * e[0]
    c[0] = a.sum()
    alpha[0] = a / c[0]
    for t in range(1, t_len):
        a = (alpha[t - 1] @ trans) * e[t]
        c[t] = a.sum()
        alpha[t] = a / c[t]
    beta = np.ones((t_len, k))
    for t in range(t_len - 2, -1, -1):
        beta[t] = trans @ (e[t + 1] * beta[t + 1]) / c[t + 1]
    return alpha, beta, c, e, shift


def forward_backward(init, trans, ll):
    """Returns (loglik, filtered [T, K], smoothed [T, K]) with scaled messages in float64."""
    alpha, beta, c, _, shift = scaled_messages(init, trans, ll)
    gamma = alpha * beta
    gamma /= gamma.sum(axis=1, keepdims=True)
    return float(np.sum(np.log(c) + shift)), alpha, gamma


def viterbi(init, trans, ll):
    """Returns (path [T], its log joint probability)."""
    with np.errstate(divide="ignore"):
        lt, li = np.log(trans), np.log(init)
    t_len, k = ll.shape
    delta = li + ll[0]
    ptr = np.zeros((t_len, k), dtype=int)
    for t in range(1, t_len):
        s = delta[:, None] + lt
        ptr[t] = s.argmax(axis=0)
        delta = s.max(axis=0) + ll[t]
    path = np.zeros(t_len, dtype=int)
    path[-1] = delta.argmax()
    for t in range(t_len - 1, 0, -1):
        path[t - 1] = ptr[t, path[t]]
    return path, float(delta.max())


def path_log_prob(init, trans, ll, path):
    with np.errstate(divide="ignore"):
        lp = np.log(init[path[0]]) + ll[0, path[0]]
        for t in range(1, len(path)):
            lp += np.log(trans[path[t - 1], path[t]]) + ll[t, path[t]]
    return float(lp)



def log_forward_backward(init, trans, ll):
    """The same in log space (float64 logsumexp): exact where scaled messages under- or overflow.

    Returns (loglik, filtered [T, K], smoothed [T, K])."""
    from scipy.special import logsumexp

    with np.errstate(divide="ignore"):
        lt, li = np.log(trans), np.log(init)
    t_len, k = ll.shape
    la = np.zeros((t_len, k))
    a = li + ll[0]
    for t in range(t_len):
        if t:
            a = logsumexp(la[t - 1][:, None] + lt, axis=0) + ll[t]
        la[t] = a - logsumexp(a)
        if t == 0:
            total = logsumexp(a)
        else:
            total += logsumexp(logsumexp(la[t - 1][:, None] + lt, axis=0) + ll[t])
    lb = np.zeros((t_len, k))
    for t in range(t_len - 2, -1, -1):
        lb[t] = logsumexp(lt + (ll[t + 1] + lb[t + 1])[None, :], axis=1)
        lb[t] -= np.max(lb[t])
    lg = la + lb
    lg -= logsumexp(lg, axis=1, keepdims=True)
    return float(total), np.exp(la), np.exp(lg)
