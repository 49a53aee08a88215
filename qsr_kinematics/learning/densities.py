"""Fitting the observation groups that have no conjugate update (Student-t, mixture, noisy threshold).

One estimator serves supervised fitting and EM's generalised M-step: given rows x [N, d] (NaN = missing) and
per-row configuration weights w [N, S] (one-hot labels, or EM's posterior marginals), maximise
    L(theta) = (sum_n sum_s w_ns log p(x_n,observed | s; theta) + log p(theta)) / sum w
(log p(theta): priors.group_log_prior, the Gamma prior of fitted Student-t dof and a mixture's Dirichlet
weights and Gaussian components; none for thresholds) with optax's L-BFGS (at most 100 steps, fewer once
the gradient's norm is below GRADIENT_TOL) over unconstrained parameters (`to_unconstrained` / `to_group`,
shared with gradient fitting), starting from the current parameters; the result is kept only if it does not
lower L (so EM stays monotone). Where the configurations share no parameter (Student-t, mixtures unless tied)
each one is solved on its own, in its start's frame (`separable`, `_from_whitened`): one run over all of them
stalled short of the optimum. Floors keep the fit away from degenerate optima: variances >= floor x the
metric's variance, sigma >= 1e-5 x its standard deviation (noise-free metrics drive sigma to that floor: the
thresholds' limit, which a larger floor would blur at every crossing of a boundary), tails >= the same, dof in
[0.5, 1000], mixture weights >= 1e-6; thresholds have no prior beyond these floors.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import optax.tree_utils as otu

from ..inference import kinds
from ..inference.precision import precise_jit
from ..params import Gaussian, Mixture, StudentT, Threshold, component_shape, group_config_shape
from .priors import GroupHyper, PriorOptions, group_hyper_from_moments, group_log_prior, row_moments

RELATIVE_FLOOR = 1e-4   # variance floor, relative to the metric's variance
THRESHOLD_FLOOR = 1e-5  # sigma and tails floor, relative to the metric's standard deviation
OUTLIER_FLOOR = 1e-4   # a threshold's outlier share stays in [floor, 1 - floor]
GRADIENT_TOL = 1e-5     # L-BFGS stops early once the objective's gradient norm is below this


class Floors(NamedTuple):
    """Per metric of a group, the smallest variance [d] and standard deviation [d] a fit may reach."""

    variance: np.ndarray
    std: np.ndarray


def floors_for(x: np.ndarray, relative: float = RELATIVE_FLOOR) -> Floors:
    """Floors relative to the spread of the observed values x [N, d] (1 where a metric has no spread)."""
    var = np.nanvar(np.asarray(x, np.float64), axis=0)
    var = np.where(np.isfinite(var) & (var > 0), var, 1.0)
    return Floors(relative * var, THRESHOLD_FLOOR * np.sqrt(var))


def _inv_softplus(y):
    y = jnp.maximum(y, 1e-30)
    return y + jnp.log(-jnp.expm1(-y))


def _cov_to_u(kind: str, cov, floor):
    if kind in ("full", "tied"):
        excess = cov - jnp.diag(floor)
        # the excess is L L^T (_u_to_cov), but float32 can leave it slightly indefinite where a configuration
        # sits at the floor (a configuration of one row: eigenvalue -1.6e-12), and its Cholesky factor is then
        # NaN: every later fit from these parameters (EM's next M-step) kept them. Such an excess gets its
        # eigenvalues clipped to 1e-6 x the smallest floor; any other passes unchanged.
        eigval, eigvec = jnp.linalg.eigh(excess)
        least = 1e-6 * jnp.min(floor)
        clipped = (eigvec * jnp.maximum(eigval, least)[..., None, :]) @ jnp.swapaxes(eigvec, -1, -2)
        excess = jnp.where((eigval.min(-1) < least)[..., None, None], clipped, excess)
        chol = jnp.linalg.cholesky(excess)
        return {"off": jnp.tril(chol, -1), "log_diag": jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1))}
    f = floor if kind == "diag" else jnp.mean(floor)
    return jnp.log(jnp.maximum(cov - f, 1e-30))


def _u_to_cov(kind: str, u, floor):
    if kind in ("full", "tied"):
        chol = jnp.tril(u["off"], -1) + jnp.exp(u["log_diag"])[..., None] * jnp.eye(u["off"].shape[-1])
        return chol @ jnp.swapaxes(chol, -1, -2) + jnp.diag(floor)
    return jnp.exp(u) + (floor if kind == "diag" else jnp.mean(floor))


def to_unconstrained(group, gp, floors: Floors) -> dict:
    """A group's parameters (any kind) as an unconstrained pytree (inverse of `to_group`)."""
    if group.kind == "threshold":
        b = jnp.asarray(gp.boundaries)
        u = {"log_sigma": jnp.log(jnp.maximum(jnp.asarray(gp.sigma) - floors.std[0], 1e-30)),
             "log_tails": jnp.log(jnp.maximum(jnp.asarray(gp.tails) - floors.std[0], 1e-30))}
        if group.fit_boundaries:
            u["first"] = b[:1]
            u["gaps"] = _inv_softplus(jnp.diff(b))
        if group.outliers:  # the share in (OUTLIER_FLOOR, 1 - OUTLIER_FLOOR), the scale >= 1
            w = jnp.clip(jnp.asarray(gp.outlier_weight), 2 * OUTLIER_FLOOR, 1 - 2 * OUTLIER_FLOOR)
            u["outlier_logit"] = jnp.log(w) - jnp.log1p(-w)
            u["outlier_log_excess"] = jnp.log(jnp.maximum(jnp.asarray(gp.outlier_scale) - 1.0, 1e-6))
        return u
    u = {"mean": jnp.asarray(gp.mean), "cov": _cov_to_u(group.covariance, jnp.asarray(gp.cov),
                                                         jnp.asarray(floors.variance))}
    if group.kind == "student_t" and group.dof is None:
        u["dof"] = _inv_softplus(jnp.clip(jnp.asarray(gp.dof), 0.5 + 1e-4, 1000.0) - 0.5)
    if group.kind == "mixture":
        u["logits"] = jnp.log(jnp.asarray(gp.weights))
    return u


def to_group(group, u: dict, floors: Floors, fixed):
    """The constrained parameters of `to_unconstrained`'s pytree; `fixed`: the current parameters, for what
    the spec holds fixed (threshold boundaries, Student-t dof); None: the spec's own values of those."""
    if fixed is None:
        fixed = _spec_fixed(group)
    if group.kind == "threshold":
        floor = floors.std[0]
        if group.fit_boundaries:
            b = jnp.concatenate([u["first"], u["first"] + jnp.cumsum(jax.nn.softplus(u["gaps"]))])
        else:
            b = jnp.asarray(fixed.boundaries)
        if group.outliers:
            w = OUTLIER_FLOOR + (1 - 2 * OUTLIER_FLOOR) * jax.nn.sigmoid(u["outlier_logit"])
            r = 1.0 + jnp.exp(u["outlier_log_excess"])
        else:
            w, r = jnp.asarray(fixed.outlier_weight), jnp.asarray(fixed.outlier_scale)
        return Threshold(b, jnp.exp(u["log_sigma"]) + floor, jnp.exp(u["log_tails"]) + floor, w, r)
    cov = _u_to_cov(group.covariance, u["cov"], jnp.asarray(floors.variance))
    if group.kind == "gaussian":
        return Gaussian(u["mean"], cov)
    if group.kind == "student_t":
        dof = jnp.broadcast_to(jnp.asarray(fixed.dof), u["mean"].shape[:-1]) if group.dof is not None else \
            jnp.minimum(0.5 + jax.nn.softplus(u["dof"]), 1000.0)
        return StudentT(u["mean"], cov, dof)
    w = jax.nn.softmax(u["logits"], axis=-1)
    w = (w + 1e-6) / (1.0 + 1e-6 * w.shape[-1])
    return Mixture(w, u["mean"], cov)


def _spec_fixed(group):
    """What the spec fixes of a group, as a stand-in for its `fixed` parameters."""
    if group.kind == "threshold":
        return Threshold(jnp.asarray(group.rule.boundaries, jnp.float32), None, None)  # no outliers: 0 and 1
    return StudentT(None, None, None if group.dof is None else jnp.float32(group.dof))


def group_log_density(spec, g: int, gp, x, config_shape=None):
    """log p(x_n,observed | s) [N, S] for rows x [N, d], configurations in the spec's order (config_shape: the
    configuration axes gp has, the spec's by default; () for one configuration's parameters: S = 1)."""
    cfg = group_config_shape(spec, g) if config_shape is None else tuple(config_shape)
    table = kinds.group_table(spec, g, gp, list(range(len(cfg))), config_shape=cfg)
    return kinds.group_loglik(spec, g, table, x[:, None, :], kinds.label_intervals(spec, g))[:, 0, :]


def separable(group) -> bool:
    """Whether the group's objective is one term per configuration over parameters of its own (Student-t, and
    mixtures unless their covariance is tied): `fit_group` then solves each configuration on its own."""
    return group.kind in ("student_t", "mixture") and group.covariance != "tied"


def _start_scale(group, cov0):
    """The start's spread per configuration: the Cholesky factor of each covariance (full) or the standard
    deviations (diag; spherical with a trailing axis of 1), for the means' whitening in _from_whitened."""
    if group.covariance == "full":
        return jnp.linalg.cholesky(cov0)
    return jnp.sqrt(cov0) if group.covariance == "diag" else jnp.sqrt(cov0)[..., None]


def _whitened_start(group, u0):
    """The solver's variable at the start (see _from_whitened): 0 for the means' offsets and, for full
    covariances, the identity for the factor relative to the start's."""
    v = dict(u0, mean=jnp.zeros_like(u0["mean"]))
    if group.covariance == "full":
        v["cov"] = jax.tree.map(jnp.zeros_like, u0["cov"])
    return v


def _from_whitened(group, v, u0, scale0):
    """The unconstrained parameters (to_group's) of the solver's variable v, in the start u0's frame:
    mean = mean0 + A0 v_mean with A0 = scale0 (_start_scale), and for full covariances L = L0 L' where
    Sigma - floor = L L^T, L0 the start's factor and L' = tril(v_off, -1) + diag(exp(v_log_diag)). The same
    model, parametrised so that each configuration's directions have curvatures of one order: in the metrics'
    frame a tight configuration's mean has a curvature of 1 / variance beside its dof's, which is flat, and
    L-BFGS's line search stalled there short of the optimum (dof 5.1 against 7.7 at its optimum, and rounding
    deciding where it stalled)."""
    u = dict(v)
    if group.covariance == "full":
        u["mean"] = u0["mean"] + jnp.einsum("...ij,...j->...i", scale0, v["mean"])
        d = v["mean"].shape[-1]
        eye = jnp.eye(d, dtype=v["mean"].dtype)
        l0 = jnp.tril(u0["cov"]["off"], -1) + jnp.exp(u0["cov"]["log_diag"])[..., None] * eye
        rel = jnp.tril(v["cov"]["off"], -1) + jnp.exp(v["cov"]["log_diag"])[..., None] * eye
        # the diagonal of a product of lower-triangular factors is the product of their diagonals
        u["cov"] = {"off": jnp.tril(l0 @ rel, -1), "log_diag": u0["cov"]["log_diag"] + v["cov"]["log_diag"]}
    else:  # log-variances are scale-free already
        u["mean"] = u0["mean"] + scale0 * v["mean"]
    return u


_SOLVERS: dict = {}  # by objective: its jitted L-BFGS run and the row shapes compiled for it (see fit_group)
SOLVER_SHAPES = 4   # row buckets (_pad_rows) compiled per run at a time (the 3 QTC symbols share one run)


def _lbfgs(fun, u0, steps: int):
    """At most `steps` L-BFGS steps minimising fun from u0, fewer once the gradient of the (per-row mean)
    objective is at float32's noise level: EM's later M-steps start near the optimum and stop after a few."""
    opt = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(fun)

    def step(carry):
        u, state = carry
        value, grad = value_and_grad(u, state=state)
        updates, state = opt.update(grad, state, u, value=value, grad=grad, value_fn=fun)
        return optax.apply_updates(u, updates), state

    def going(carry):
        _, state = carry
        count = otu.tree_get(state, "count")
        return (count == 0) | ((count < steps) & (otu.tree_norm(otu.tree_get(state, "grad")) >= GRADIENT_TOL))

    return jax.lax.while_loop(going, step, (u0, opt.init(u0)))[0]


def _map_objective(group, log_density, gp, x, w, prior: PriorOptions, hyper: GroupHyper):
    """-(sum_n sum_s w_ns log p(x_n | s) + log p(theta)) / max(sum w, 1e-6) for log_density(gp, x) [N, S] and
    weights w [N, S]; log p(theta) the group's prior (priors.group_log_prior: fitted Student-t dof, mixtures;
    0 for thresholds). Per row, so that GRADIENT_TOL means the same for any N."""
    ll = log_density(gp, x)
    value = -jnp.sum(w * jnp.where(w > 0, ll, 0.0)) - group_log_prior(group, gp, hyper, prior)
    return value / jnp.maximum(jnp.sum(w), 1e-6)


def _solver(key, group, log_density):
    """The jitted L-BFGS run for key = (the objective's name, steps, prior): log_density(params, x) [N, S']
    of group's parameters (to_group) at rows x [N, d], weights w [N, S]; for separable groups, of one
    configuration's parameters (S' = 1), and the run takes u0, fixed, x [S, N', d] and w [S, N'] with the
    configurations flattened to a leading axis (_rows_per_config). Both take the prior's hyper (GroupHyper)."""
    if key in _SOLVERS:
        return _SOLVERS[key][0]
    _, steps, prior = key

    @precise_jit
    def run(u0, fixed, floors, x, w, hyper):
        def fun(u):
            return _map_objective(group, log_density, to_group(group, u, floors, fixed), x, w, prior, hyper)

        u = _lbfgs(fun, u0, steps)
        return u, fun(u0), fun(u)

    @precise_jit
    def run_separable(u0, fixed, floors, x, w, hyper):  # x [S, N', d], w [S, N']: each configuration's rows
        # each configuration s minimises its own term, -(sum_n w_ns log p(x_n | s) + log p(theta_s)) / W_s (the
        # same optimum as the sum's: the terms share no parameter), with its own L-BFGS state and line search, in
        # the start's frame (_from_whitened); a configuration keeps its start unless its term improved, so
        # the sum cannot fall. One joint L-BFGS run stalled: a configuration of one row, whose likelihood
        # grows without bound as its covariance shrinks to the floor, took every step's line search.
        def one(u0_s, fixed_s, x_s, w_s):  # x_s [N', d], w_s [N']
            scale0 = _start_scale(group, to_group(group, u0_s, floors, fixed_s).cov)

            def fun(v):
                u = _from_whitened(group, v, u0_s, scale0)
                return _map_objective(group, log_density, to_group(group, u, floors, fixed_s), x_s, w_s[:, None],
                                      prior, hyper)

            v0 = _whitened_start(group, u0_s)
            v = _lbfgs(fun, v0, steps)
            u = _from_whitened(group, v, u0_s, scale0)
            before, after = fun(v0), fun(v)
            finite = functools.reduce(jnp.logical_and, [jnp.all(jnp.isfinite(a)) for a in jax.tree.leaves(u)])
            better = finite & (after <= before)
            u = jax.tree.map(lambda a, b: jnp.where(better, a, b), u, u0_s)
            scale = jnp.maximum(jnp.sum(w_s), 1e-6)  # back to the term's sum (_map_objective divides by it)
            return u, scale * before, scale * jnp.where(better, after, before)

        # one configuration after the other (lax.map), not vmapped: under vmap every lax.cond of L-BFGS and
        # its line search runs both branches, and each configuration runs as many steps as the slowest
        u, before, after = jax.lax.map(lambda args: one(*args), (u0, fixed, x, w))
        total = jnp.maximum(jnp.sum(w), 1e-6)
        return u, jnp.sum(before) / total, jnp.sum(after) / total

    if len(_SOLVERS) >= 16:
        _SOLVERS.clear()
    solver = run_separable if separable(group) else run
    _SOLVERS[key] = (solver, [])
    return solver


def _compiled_for(key, shape: tuple) -> None:
    """Before the run of `key` (_solver's) meets rows of `shape`: a new shape beyond SOLVER_SHAPES drops the ones
    compiled so far (clear_cache frees their executables and memory maps); a shape compiled already is kept."""
    run, shapes = _SOLVERS[key]
    if shape in shapes:
        return
    if len(shapes) >= SOLVER_SHAPES:
        run.clear_cache()
        shapes.clear()
    shapes.append(shape)


def _rows_per_config(x: np.ndarray, weights: np.ndarray, min_rows: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Each configuration's rows with weight > 0: x [S, N', d] and w [S, N'] from x [N, d] and weights [N, S],
    N' the largest such count (padded with weight-0 rows, which add nothing to a term). A separable solve
    then reads N' rows per configuration instead of N: with one-hot labels N' is the largest configuration's
    count (the perceived contact group: 75 configurations, N = 8,808); N' is padded to _row_bucket's size, as
    _pad_rows pads N, and to N's own bucket once it is over half of N: EM's soft weights put most rows in
    some configuration, and there N' moved from bucket to bucket as responsibilities underflowed to 0, each
    new shape a new compilation of the solver (2.4-7.3 s each, most of a 10-iteration EM fit of 4,000 rows);
    N's bucket stays the same all fit long, for at most twice the rows. min_rows > 0: padded to the bucket of
    max(N, min_rows) whatever the weights (fit_group)."""
    has = weights.T > 0
    most = max(int(has.sum(1).max()), 1)
    n = _row_bucket(max(len(x), min_rows) if min_rows or 2 * most > len(x) else most)
    idx = np.zeros((len(has), n), np.int64)
    w = np.zeros((len(has), n), weights.dtype)
    for s, rows in enumerate(has):
        sel = np.flatnonzero(rows)
        idx[s, : len(sel)] = sel
        w[s, : len(sel)] = weights[sel, s]
    return np.where(w[..., None] > 0, x[idx], 0.0).astype(x.dtype), w


def rows_hyper(x: np.ndarray) -> GroupHyper:
    """The priors' mu0 and var0 (priors.GroupHyper) from the observed values of rows x [N, d], as EM's from
    the whole data (priors.metric_moments)."""
    return group_hyper_from_moments(*row_moments(x))


def _row_bucket(n: int) -> int:
    """The row count n rounded up to the next multiple of 2^(floor(log2 n) - 3) (at most 12.5 % more)."""
    step = 1 << max(0, n.bit_length() - 4)
    return -(-n // step) * step


def _pad_rows(x: np.ndarray, weights: np.ndarray, min_rows: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Rows x [N, d] and weights [N, S] padded with zero rows of weight 0 to a bucket of N (the next multiple
    of 2^(floor(log2 N) - 3): at most 12.5 % more rows). The objective is unchanged (weight-0 rows add 0),
    and the solver compiles once per bucket, not once per N: each compiled run holds memory maps, and a
    process fitting a new N every time (cross-validation folds) ran out of them after about 18 fits of
    qsrnet-calculi-visibility (vm.max_map_count 65,530: LLVM "Cannot allocate memory"). min_rows: padded to
    the bucket of max(N, min_rows) (fit_group)."""
    n = len(x)
    padded = _row_bucket(max(n, min_rows))
    if padded == n:
        return x, weights
    return (np.concatenate([x, np.zeros((padded - n,) + x.shape[1:], x.dtype)]),
            np.concatenate([weights, np.zeros((padded - n,) + weights.shape[1:], weights.dtype)]))


def fit_group(spec, g: int, current, x: np.ndarray, weights: np.ndarray, floors: Floors, steps: int = 100,
              prior: PriorOptions | None = None, hyper: GroupHyper | None = None, min_rows: int = 0):
    """The maximiser of the weighted log-posterior (module docstring) for group g from `current`:
    x [N, d], weights [N, S] (configurations in the spec's order); prior: the priors' strengths (defaults:
    PriorOptions()); hyper: their mu0 and var0 (EM's, from all the data; by default from the rows x).
    min_rows: the solver's rows padded as for at least this many (an EM start on a subset of the rows EM's
    M-steps will see, so that both use one compiled solver; the objective is the same). Returns (params,
    gained: bool)."""
    group = spec.observations[g]
    prior = PriorOptions() if prior is None else prior
    hyper = rows_hyper(x) if hyper is None else hyper
    hyper = GroupHyper(*(jnp.asarray(a, jnp.float32) for a in hyper))
    keep = (weights.sum(-1) > 0) & ~np.all(np.isnan(x), axis=-1)
    x, weights = np.asarray(x[keep], np.float32), np.asarray(weights[keep], np.float32)
    if len(x) == 0:
        return current, False
    if group.kind == "threshold":
        # a label's density depends only on its interval: the weights summed per interval give the same
        # objective over n_b + 1 columns instead of S, and one compiled run serves every threshold group with
        # as many intervals (the three QTC symbols)
        interval = kinds.label_intervals(spec, g)
        weights = weights @ np.eye(len(current.boundaries) + 1, dtype=np.float32)[interval]
        key = ("threshold", len(current.boundaries), group.fit_boundaries, group.outliers)

        def log_density(gp, rows):
            return kinds.interval_loglik(rows[:, 0], *gp, outliers=group.outliers)
    else:
        key = (spec.to_json(indent=None), g)
        one = () if separable(group) else None  # separable: the solver scores one configuration at a time

        def log_density(gp, rows):
            return group_log_density(spec, g, gp, rows, config_shape=one)
    floors = Floors(*(jnp.asarray(a, jnp.float32) for a in floors))
    current = type(current)(*(jnp.asarray(a, jnp.float32) for a in current))
    u0 = to_unconstrained(group, current, floors)
    key = (key, steps, prior)
    run = _solver(key, group, log_density)
    if separable(group):  # the solver takes the configurations flattened to one leading axis [S, ...]
        x, weights = _rows_per_config(x, weights, min_rows)
        _compiled_for(key, (x.shape, weights.shape))  # executables hold memory maps: a few buckets
        cfg = group_config_shape(spec, g)
        flat = functools.partial(jax.tree.map, lambda a: a.reshape((-1,) + a.shape[len(cfg):]))
        u, before, after = run(flat(u0), flat(current), floors, jnp.asarray(x), jnp.asarray(weights), hyper)
        u = jax.tree.map(lambda a: a.reshape(cfg + a.shape[1:]), u)
    else:
        x, weights = _pad_rows(x, weights, min_rows)
        _compiled_for(key, (x.shape, weights.shape))
        u, before, after = run(u0, current, floors, jnp.asarray(x), jnp.asarray(weights), hyper)
    fitted = to_group(group, u, floors, current)
    finite = all(bool(jnp.all(jnp.isfinite(a))) for a in fitted)
    if not finite or not float(after) <= float(before):
        return current, False
    return type(current)(*(np.asarray(a, np.float32) for a in fitted)), True


# ---- starting points from one Gaussian per configuration ----------------------------------------------------
def initial_group(spec, g: int, gaussian: Gaussian, x: np.ndarray, weights: np.ndarray, floors: Floors, seed=0):
    """A kind's starting point: Student-t from the Gaussian (dof 5 or the spec's); a mixture with components
    spread along each configuration's largest principal axis; thresholds from the rule with sigma the RMS
    distance of rows outside their label's interval (the floor if none) and tails the mean excess of the
    rows on the open intervals."""
    group = spec.observations[g]
    f32 = np.float32
    if group.kind == "threshold":
        b = np.asarray(group.rule.boundaries, np.float64)
        interval = kinds.label_intervals(spec, g)
        m = np.asarray(x[:, 0], np.float64)
        ok = ~np.isnan(m)
        lab = weights.argmax(-1)
        iv = interval[lab]
        edges = np.concatenate([[-np.inf], b, [np.inf]])
        lo, hi = edges[iv], edges[iv + 1]
        outside = np.where(m < lo, lo - m, np.where(m >= hi, m - hi, 0.0))
        floor = float(floors.std[0])
        sigma = np.sqrt(np.mean(outside[ok] ** 2)) if ok.any() else floor
        width = float(np.mean(np.diff(b))) if len(b) > 1 else max(abs(float(b[0])), 1.0)
        tails = []
        for side, excess in ((0, b[0] - m), (len(b), m - b[-1])):
            sel = ok & (iv == side) & (excess > 0)
            tails.append(float(np.mean(excess[sel])) if sel.any() else width)
        sigma = max(sigma, 2 * floor)
        if not group.outliers:
            return Threshold(b.astype(f32), f32(sigma), np.maximum(np.array(tails), 2 * floor).astype(f32))
        # outliers: the RMS above is mostly theirs; start from a core a third as wide and a tenth of the rows
        # with noise ten times the core's
        return Threshold(b.astype(f32), f32(max(sigma / 3, 2 * floor)),
                         np.maximum(np.array(tails), 2 * floor).astype(f32), f32(0.1), f32(10.0))
    mean = np.asarray(gaussian.mean, np.float64)
    cov = np.asarray(gaussian.cov, np.float64)
    cfg = group_config_shape(spec, g)
    if group.kind == "student_t":
        dof = np.full(cfg, group.dof if group.dof is not None else 5.0)
        return StudentT(mean.astype(f32), cov.astype(f32), dof.astype(f32))
    k, d = group.components, mean.shape[-1]
    from ..params import full_covariance

    full = np.asarray(full_covariance(group.covariance, cov, cfg, d))
    w_eig, v_eig = np.linalg.eigh(full)
    axis = v_eig[..., :, -1] * np.sqrt(np.maximum(w_eig[..., -1:], 0.0))  # [*cfg, d]
    offsets = np.linspace(-1.0, 1.0, k) if k > 1 else np.zeros(1)
    means = mean[..., None, :] + offsets[:, None] * axis[..., None, :]
    shape = component_shape(spec, g)
    if group.covariance == "tied":
        comp_cov = cov * 0.5
    else:
        comp_cov = np.broadcast_to(np.expand_dims(cov, len(cfg)), shape + cov.shape[len(cfg):]) * 0.5
    floor = {"full": np.diag(floors.variance), "tied": np.diag(floors.variance), "diag": floors.variance,
             "spherical": np.mean(floors.variance)}[group.covariance]
    comp_cov = comp_cov + floor
    return Mixture(np.full(cfg + (k,), 1.0 / k, f32), means.astype(f32), np.ascontiguousarray(comp_cov).astype(f32))


def non_conjugate(group) -> bool:
    """Groups this module fits (every kind but the Gaussian, whose update is conjugate)."""
    return group.kind != "gaussian"
