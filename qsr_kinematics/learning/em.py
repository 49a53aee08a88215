"""Batched EM (MAP) for any spec: exact E-step from the engine's filter and a backward pass, conjugate M-step.

E-step (expected_counts.py). With L = sum_b w_b log p(m_b): the engine's forward filter, then one backward scan
whose per-step vjp of the factored predict yields, summed over batch and time,
    E[N_v(pa, v')] = T_v[pa, v'] dL/dT_v[pa, v']     (expected transition counts of each factor family)
and gamma_t = alpha_t beta_t (smoothed joint marginals, never a K x K array) for the initial counts and, per
group and missingness pattern, the sums N, sum x, sum x x^T. Nothing K x K is formed.
Missing metrics: the exact conditional-expectation M-step (E[x_mis | x_obs, s] and its covariance under the
current parameters), so EM is exact and monotone also with the NaN rates at a track's first step.
Labels [B, T, V] (-1 = free) clamp variables as evidence: full labels reduce EM to counting, none to plain EM.
M-step: the conjugate MAP of priors.py. The log-posterior log p(m | theta) + log p(theta) never decreases.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from ..errors import QSRKError
from ..inference import Engine, check_inputs, emissions, engine_for
from ..inference.devices import batch_mesh, batch_sharding, gather, pad_batch, place
from ..inference.precision import precise_jit
from ..params import Params, full_covariance, group_config_shape
from ..spec import ModelSpec
from .densities import fit_group, floors_for
from .expected_counts import chunk_statistics
from .priors import (
    GroupHyper,
    PriorOptions,
    as_params,
    check_moments,
    hyper_for,
    log_prior,
    map_gaussian,
    map_initial,
    map_transitions,
    metric_moments,
)

# What to do when a fit's numbers break down (non-finite objective, covariances not positive definite).
RESCALE_ADVICE = ("rescale the metrics to comparable units (e.g. metres and metres per second, not pixels next "
                  "to fractions), drop a metric that is a combination of others, or declare the group's "
                  "covariance 'diag' in the spec")


class Chunk(NamedTuple):
    """A batch of sequences: metrics [B, T, M] (NaN missing), lengths [B], labels [B, T, V] or None."""

    metrics: np.ndarray
    lengths: np.ndarray
    labels: np.ndarray | None = None


class Stats(NamedTuple):
    """Expected sufficient statistics summed over sequences (float64, host).

    initial: per initial table, expected counts; transitions: per variable [*parents, n_v];
    groups: per group, {pattern: (N [S], S1 [S, d], S2 [S, d, d])} of centred, zero-filled metrics;
    log_likelihood: sum_b log p(m_b); sequences, steps: how much data;
    rows: per group, for the non-conjugate kinds (densities.py) the observed rows x [N, d] and their
    configurations' posterior weights [N, S]; None for Gaussian groups.
    """

    initial: tuple
    transitions: tuple
    groups: tuple
    log_likelihood: float
    sequences: int
    steps: int
    rows: tuple = ()


@dataclass(frozen=True)
class EMOptions:
    """max_iters: M-steps at most; tol: stop when the log-posterior gains less than tol per observed step;
    batch_size: sequences per E-step call (memory ~ batch_size x T x K floats); shard: split each call's
    batch over all JAX devices; progress: tqdm bar showing the log-posterior."""

    max_iters: int = 100
    tol: float = 1e-5
    batch_size: int = 256
    prior: PriorOptions = field(default_factory=PriorOptions)
    shard: bool = True
    progress: bool = True

    def __post_init__(self):
        if self.max_iters < 0:
            raise QSRKError(f"max_iters: expected >= 0, got {self.max_iters}")
        if not self.tol >= 0:
            raise QSRKError(f"tol: expected >= 0, got {self.tol}")
        if self.batch_size < 1:
            raise QSRKError(f"batch_size: expected >= 1, got {self.batch_size}")


# ---- data sources -----------------------------------------------------------------------------------------
def array_source(metrics, lengths=None, labels=None, batch_size: int = 256) -> Callable[[], Iterable[Chunk]]:
    """An in-memory data set as a re-iterable source of chunks of at most batch_size sequences."""
    metrics = np.asarray(metrics, dtype=np.float32)
    if metrics.ndim != 3:
        raise QSRKError(f"metrics: expected [batch, time, metrics], got shape {list(metrics.shape)}")
    b, t_len = metrics.shape[:2]
    lengths = np.full(b, t_len, np.int32) if lengths is None else np.asarray(lengths, np.int32)
    if labels is not None:
        labels = np.asarray(labels, np.int32)

    def chunks():
        for i in range(0, b, batch_size):
            sl = slice(i, i + batch_size)
            t_max = int(lengths[sl].max())
            yield Chunk(metrics[sl, :t_max], lengths[sl], None if labels is None else labels[sl, :t_max])

    return chunks


# ---- the E-step -------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=16)
def _estep_jit(engine: Engine):
    return precise_jit(functools.partial(chunk_statistics, engine), static_argnames=("patterns", "robust"))


def _as_host(tree):
    return jax.tree.map(lambda a: np.asarray(gather(a), dtype=np.float64), tree)


def estep(spec: ModelSpec, params: Params, source: Callable[[], Iterable[Chunk]], centres, shard: bool = True,
          engine: Engine | None = None) -> Stats:
    """Expected sufficient statistics summed over all chunks of `source` (memory: one chunk at a time)."""
    engine = engine or engine_for(spec)
    fn = _estep_jit(engine)
    mesh = batch_mesh(shard)
    ndev = 1 if mesh is None else mesh.size
    total = None
    ll_total, seqs, steps = 0.0, 0, 0
    centres = tuple(jnp.asarray(c, jnp.float32) for c in centres)
    seen = [set() for _ in spec.observations]  # patterns met so far: a new chunk recompiles only for new ones
    rows = [[] for _ in spec.observations]
    for chunk in source():
        n_real = len(chunk.lengths)
        *padded, weights = pad_batch(chunk.metrics, chunk.lengths, chunk.labels, ndev)
        chunk = Chunk(*padded)
        m, lengths, labels = check_inputs(engine, chunk.metrics, chunk.lengths, chunk.labels)
        host = np.asarray(m).copy()
        host_lengths = np.asarray(lengths)  # host copies: sharded over several processes, m and lengths are not
        host[np.arange(host.shape[1])[None, :] >= host_lengths[:, None]] = np.nan  # padding has no pattern
        for g, idx in enumerate(engine.group_metric_index):
            seen[g].update(emissions.present_patterns(host[..., idx]))
        # non-conjugate groups keep rows and weights instead of pattern sums (no patterns: no features)
        patterns = tuple(tuple(sorted(s)) if group.kind == "gaussian" else ()
                         for s, group in zip(seen, spec.observations, strict=True))
        if labels is not None and not (np.asarray(chunk.labels) >= 0).any():
            labels = None  # nothing clamped: skip the clamping potentials
        w = jnp.asarray(weights)
        if mesh is not None:
            m, lengths, labels, w = (place(a, batch_sharding(mesh)) for a in (m, lengths, labels, w))
        out = fn(params, m, lengths, labels, w, centres, patterns=patterns, robust=False)
        if bool(out[-1]):
            out = fn(params, m, lengths, labels, w, centres, patterns=patterns, robust=True)
        init_c, trans_c, groups, ll, posteriors = _as_host(out[:-1])
        valid = (np.arange(host.shape[1])[None, :] < host_lengths[:, None])[:n_real]
        chunk_rows = iter(posteriors)
        for g, group in enumerate(spec.observations):
            if group.kind != "gaussian":
                w = np.swapaxes(next(chunk_rows), 0, 1)[:n_real][valid]  # [N, S]
                rows[g].append((host[:n_real, :, engine.group_metric_index[g]][valid], w))
        if not np.isfinite(ll):
            raise QSRKError("E-step: the log-likelihood of a chunk is not finite (data impossible under the "
                            "model: e.g. labels that contradict structural zeros)")
        if total is None:
            total = (init_c, trans_c, [dict(gr) for gr in groups])
        else:
            total = (jax.tree.map(np.add, total[0], init_c), jax.tree.map(np.add, total[1], trans_c),
                     [_merge(a, b) for a, b in zip(total[2], groups, strict=True)])
        ll_total += float(ll)
        seqs += n_real
        steps += int(np.asarray(chunk.lengths[:n_real]).sum())
    if total is None:
        raise QSRKError("E-step: the data source yielded no sequences")
    stacked = tuple((np.concatenate([x for x, _ in r]), np.concatenate([w for _, w in r])) if r else None
                    for r in rows)
    return Stats(total[0], total[1], tuple(total[2]), ll_total, seqs, steps, stacked)


def _merge(acc: dict, new: dict) -> dict:
    out = dict(acc)
    for p, v in new.items():
        out[p] = v if p not in out else tuple(a + b for a, b in zip(out[p], v, strict=True))
    return out


# ---- the M-step -------------------------------------------------------------------------------------------
def expected_moments(kind: str, mean_c: np.ndarray, cov_full: np.ndarray, per_pattern: dict, d: int):
    """Per-pattern sums -> (N [S], E-sum x [S, d], E-sum x x^T [S, d, d]) with missing entries filled by their
    conditional expectation under the current Gaussians: mean_c [S, d] centred, cov_full [S, d, d]."""
    s = mean_c.shape[0]
    n_tot = np.zeros(s)
    ex = np.zeros((s, d))
    exx = np.zeros((s, d, d))
    for p, (n, s1, s2) in per_pattern.items():
        o = np.array(emissions.pattern_members(p, d))
        mis = np.array([i for i in range(d) if i not in o], dtype=int)
        n_tot += n
        if len(mis) == 0:
            ex += s1
            exx += s2
            continue
        s_oo = cov_full[:, o[:, None], o[None, :]]
        s_mo = cov_full[:, mis[:, None], o[None, :]]
        k = np.linalg.solve(s_oo, np.swapaxes(s_mo, -1, -2)).swapaxes(-1, -2)  # [S, |m|, |o|]
        a = np.zeros((s, d, d))
        a[:, o, o] = 1.0
        a[:, mis[:, None], o[None, :]] = k
        b = np.zeros((s, d))
        b[:, mis] = mean_c[:, mis] - np.einsum("smo,so->sm", k, mean_c[:, o])
        c = np.zeros((s, d, d))
        c[:, mis[:, None], mis[None, :]] = (cov_full[:, mis[:, None], mis[None, :]]
                                             - np.einsum("smo,sno->smn", k, s_mo))
        as1 = np.einsum("sij,sj->si", a, s1)
        ex += as1 + b * n[:, None]
        exx += (np.einsum("sij,sjk,slk->sil", a, s2, a) + as1[:, :, None] * b[:, None, :]
                + b[:, :, None] * as1[:, None, :] + n[:, None, None] * (b[:, :, None] * b[:, None, :] + c))
    return n_tot, ex, exx


def mstep(spec: ModelSpec, params: Params, stats: Stats, hyper: tuple[GroupHyper, ...], centres,
          prior: PriorOptions) -> Params:
    """The MAP parameters given expected statistics (the current params give the missing-data expectations)."""
    initial = map_initial(spec, stats.initial, prior)
    transitions = map_transitions(spec, stats.transitions, prior)
    observations = []
    for g, group in enumerate(spec.observations):
        d = len(group.metrics)
        cfg = group_config_shape(spec, g)
        gp = params.observations[g]
        if group.kind != "gaussian":  # the generalised M-step: weighted MAP from the current parameters
            x, w = stats.rows[g]
            observations.append(fit_group(spec, g, gp, x, w, floors_for(x), prior=prior, hyper=hyper[g])[0])
            continue
        mean_c = np.asarray(gp.mean, np.float64).reshape(-1, d) - centres[g]
        cov_full = np.asarray(full_covariance(group.covariance, jnp.asarray(gp.cov), cfg, d),
                              np.float64).reshape(-1, d, d)
        n, ex, exx = expected_moments(group.covariance, mean_c, cov_full, stats.groups[g], d)
        mean, cov = map_gaussian(group.covariance, n, ex, exx, hyper[g], prior, np.asarray(centres[g]))
        shape = {"full": cfg + (d, d), "diag": cfg + (d,), "tied": (d, d), "spherical": cfg}[group.covariance]
        observations.append((mean, cov.reshape(shape)))
    return as_params(spec, initial, transitions, observations)


# ---- the loop ---------------------------------------------------------------------------------------------
class Prepared(NamedTuple):
    """Fixed per data set: prior hyperparameters and the centres of the statistics."""

    hyper: tuple
    centres: tuple


def prepare_source(spec: ModelSpec, source: Callable[[], Iterable[Chunk]], source_name: str = "metrics",
                   need_transitions: bool = True) -> Prepared:
    """One pass over the data: per-group metric moments (hyperparameters, centres) and input checks."""
    moments = None
    longest = 0
    for chunk in source():
        m = metric_moments(spec, chunk.metrics)
        moments = m if moments is None else jax.tree.map(np.add, moments, m)
        longest = max(longest, int(np.max(chunk.lengths)))
    if moments is None:
        raise QSRKError(f"{source_name}: no sequences")
    check_moments(spec, moments, source_name)
    if need_transitions and longest < 2:
        raise QSRKError(f"{source_name}: every sequence has fewer than 2 steps; learning transitions needs "
                        "sequences of at least 2 steps")
    hyper = hyper_for(spec, moments)
    return Prepared(hyper, tuple(h.mu0.astype(np.float32) for h in hyper))


def log_posterior_parts(spec: ModelSpec, params: Params, stats: Stats, prepared: Prepared, prior: PriorOptions):
    lp = float(log_prior(spec, params, prepared.hyper, prior))
    return stats.log_likelihood + lp, stats.log_likelihood, lp


def fit_em(spec: ModelSpec, source: Callable[[], Iterable[Chunk]], init: Params, options: EMOptions | None = None,
           prepared: Prepared | None = None, desc: str = "EM"):
    """MAP-EM from `init`. Returns (params, history) with history = {"log_posterior": [...] (one entry per
    evaluated parameter set, the last for the returned params), "log_likelihood", "log_prior", "iterations",
    "converged", "seconds", "sequences", "steps"}, and "decreased_at": the iteration whose M-step lowered the
    log-posterior, if one did (the parameters before it are returned)."""
    opt = options or EMOptions()
    engine = engine_for(spec)
    prepared = prepared or prepare_source(spec, source)
    hist = {"log_posterior": [], "log_likelihood": [], "log_prior": [], "iterations": 0, "converged": False}
    t0 = time.perf_counter()
    params = jax.tree.map(lambda a: np.asarray(a, np.float32), init)
    # disable=None: tqdm draws the bar on a terminal only (logs and captured stderr stay clean)
    previous = None  # (params, log-posterior) of the last evaluated step, to return if a step loses ground
    with tqdm(total=opt.max_iters, desc=desc, leave=False, disable=None if opt.progress else True) as bar:
        for it in range(opt.max_iters + 1):
            stats = estep(spec, params, source, prepared.centres, opt.shard, engine)
            lpost, ll, lp = log_posterior_parts(spec, params, stats, prepared, opt.prior)
            if not np.isfinite(lpost):  # -inf - x <= tol would read as convergence
                raise QSRKError(f"EM: the log-posterior is {lpost} at iteration {it} (log-likelihood {ll:.6g}, "
                                f"log-prior {lp:.6g}); {RESCALE_ADVICE}")
            if previous is not None and lpost < previous[1] - 1e-6 * max(abs(previous[1]), 1.0):
                # EM cannot lower the log-posterior in exact arithmetic; when float32 statistics or a generalised
                # M-step that fell short do, keep the better parameters and stop (not "converged")
                params = previous[0]
                hist["decreased_at"] = it
                hist["iterations"] = it - 1
                break
            hist["log_posterior"].append(lpost)
            hist["log_likelihood"].append(ll)
            hist["log_prior"].append(lp)
            hist["sequences"], hist["steps"] = stats.sequences, stats.steps
            bar.set_postfix(log_posterior=f"{lpost:.6g}")
            if it > 0 and (lpost - hist["log_posterior"][-2]) <= opt.tol * max(stats.steps, 1):
                hist["converged"] = True
                break
            if it == opt.max_iters:
                break
            previous = (params, lpost)
            params = mstep(spec, params, stats, prepared.hyper, prepared.centres, opt.prior)
            hist["iterations"] = it + 1
            bar.update(1)
    hist["seconds"] = time.perf_counter() - t0
    return params, hist
