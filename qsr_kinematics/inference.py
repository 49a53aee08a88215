"""Exact inference for a spec, compiled with JAX: likelihood, filtering, smoothing, Viterbi.

Sequences are batched with padding: metrics [B, T, M] (NaN = not observed) and lengths [B]; steps t >=
lengths[b] change nothing. Messages are normalised every step (log-normaliser accumulated), with a log-space
fallback for a step at which every reachable state's scaled likelihood underflows, so T = 100000 is fine.

    alpha_t(z)  = p(z_t | m_1:t)                  (filter_marginals)
    gamma_t(z)  = p(z_t | m_1:T) = alpha_t beta_t  (smoothed_marginals)
    log p(m_1:T) = sum_t log c_t                   (log_likelihood)
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import emissions
from .errors import QSRKError
from .factored import make_plan, max_product, stage_factors, sum_product
from .params import Params, full_covariance, group_config_shape, state_zero_mask
from .spec import ModelSpec

UNDERFLOW = 1e-30


class FilterResult(NamedTuple):
    marginals: jnp.ndarray       # [B, T, K] p(z_t | m_1:t)
    log_likelihood: jnp.ndarray  # [B]


class Engine:
    """The compiled form of a spec: static structure plus jitted pure functions of (params, data).

    Holds no parameters. Build once per spec (`engine_for(spec)` caches) and call with any Params.
    """

    def __init__(self, spec: ModelSpec, fuse: bool = True):
        self.spec = spec
        self.sizes = spec.sizes
        self.num_states = spec.num_states
        self.metric_columns = spec.metric_columns
        self.forward_plan = make_plan(spec, "forward", fuse)
        self.backward_plan = make_plan(spec, "backward", fuse)
        self.group_metric_index = tuple(
            np.array([self.metric_columns.index(m) for m in g.metrics], dtype=np.int32) for g in spec.observations
        )
        self.group_given_index = tuple(tuple(spec.index(x) for x in g.given) for g in spec.observations)
        mask = state_zero_mask(spec) if spec.state_zeros else None
        self.state_mask = None if mask is None else mask.reshape(-1)
        self._log_likelihood = jax.jit(self._log_likelihood_impl, static_argnames="patterns")
        self._filter = jax.jit(self._filter_impl, static_argnames="patterns")
        self._smooth = jax.jit(self._smooth_impl, static_argnames="patterns")
        self._viterbi = jax.jit(self._viterbi_impl, static_argnames="patterns")
        self._emissions = jax.jit(self._emissions_impl, static_argnames="patterns")

    # ---- edges: check and convert user arrays -----------------------------------------------------------
    def prepare(self, metrics, lengths=None):
        """Validate metrics [B, T, M] and lengths [B]; return (metrics, lengths, patterns per group)."""
        m = np.asarray(metrics, dtype=np.float32)
        if m.ndim == 2:
            m = m[None]
        if m.ndim != 3 or m.shape[-1] != len(self.metric_columns):
            raise QSRKError(f"metrics: expected shape [batch, time, {len(self.metric_columns)}] for columns "
                            f"{list(self.metric_columns)}, got {list(np.shape(metrics))}")
        if m.shape[0] < 1 or m.shape[1] < 1:
            raise QSRKError(f"metrics: expected at least one sequence and one step, got shape {list(m.shape)}")
        if np.isinf(m).any():
            raise QSRKError("metrics: contains inf; use NaN for a missing metric")
        if lengths is None:
            lengths = np.full(m.shape[0], m.shape[1], dtype=np.int32)
        lengths = np.asarray(lengths, dtype=np.int32)
        if lengths.shape != (m.shape[0],) or lengths.min() < 1 or lengths.max() > m.shape[1]:
            raise QSRKError(f"lengths: expected [{m.shape[0]}] integers in 1..{m.shape[1]}, got "
                            f"shape {list(lengths.shape)} range {lengths.min()}..{lengths.max()}")
        valid = np.arange(m.shape[1])[None, :] < lengths[:, None]
        m = np.where(valid[..., None], m, np.nan).astype(np.float32)
        patterns = tuple(emissions.present_patterns(m[..., idx]) for idx in self.group_metric_index)
        return jnp.asarray(m), jnp.asarray(lengths), patterns

    # ---- public API -------------------------------------------------------------------------------------
    def emission_log_likelihoods(self, params: Params, metrics, lengths=None) -> jnp.ndarray:
        """log p(m_t | z_t = k) for every joint state: [B, T, K]."""
        m, lengths, patterns = self.prepare(metrics, lengths)
        return jnp.swapaxes(self._emissions(params, m, patterns=patterns), 0, 1)

    def log_likelihood(self, params: Params, metrics, lengths=None) -> jnp.ndarray:
        """log p(m_1:T_b) per sequence: [B]."""
        m, lengths, patterns = self.prepare(metrics, lengths)
        return self._log_likelihood(params, m, lengths, patterns=patterns)

    def filter(self, params: Params, metrics, lengths=None) -> FilterResult:
        """Filtered joint marginals p(z_t | m_1:t) [B, T, K] and the log-likelihood [B]."""
        m, lengths, patterns = self.prepare(metrics, lengths)
        return self._filter(params, m, lengths, patterns=patterns)

    def smooth(self, params: Params, metrics, lengths=None) -> jnp.ndarray:
        """Smoothed joint marginals p(z_t | m_1:T) [B, T, K]."""
        m, lengths, patterns = self.prepare(metrics, lengths)
        return self._smooth(params, m, lengths, patterns=patterns)

    def viterbi(self, params: Params, metrics, lengths=None) -> jnp.ndarray:
        """The joint MAP path argmax_z p(z_1:T | m_1:T) as joint state indices [B, T]."""
        m, lengths, patterns = self.prepare(metrics, lengths)
        return self._viterbi(params, m, lengths, patterns=patterns)

    def variable_marginals(self, joint: jnp.ndarray) -> tuple[jnp.ndarray, ...]:
        """Joint marginals [..., K] -> per-variable marginals, one [..., n_v] per variable."""
        x = joint.reshape(joint.shape[:-1] + self.sizes)
        nd = len(self.sizes)
        lead = x.ndim - nd
        return tuple(jnp.sum(x, axis=tuple(lead + u for u in range(nd) if u != v)) for v in range(nd))

    def unravel(self, joint_index) -> jnp.ndarray:
        """Joint state indices [...] -> per-variable label indices [..., V]."""
        return jnp.stack(jnp.unravel_index(jnp.asarray(joint_index), self.sizes), axis=-1)

    # ---- building blocks (pure; time-major inside) ------------------------------------------------------
    def initial_joint(self, params: Params) -> jnp.ndarray:
        """p(z_1) as [K] (times the structural-zero mask)."""
        if self.spec.initial == "joint":
            p = params.initial[0].reshape(-1)
        else:
            p = params.initial[0]
            for q in params.initial[1:]:
                p = (p[:, None] * q[None, :]).reshape(-1)
        return p if self.state_mask is None else p * self.state_mask

    def _emissions_impl(self, params: Params, metrics_bt, patterns):
        """metrics [B, T, M] -> log-likelihoods [T, B, K] (time-major for the scans)."""
        m = jnp.swapaxes(metrics_bt, 0, 1)
        t, b = m.shape[:2]
        nvar = len(self.sizes)
        total = jnp.zeros((t, b) + (1,) * nvar, m.dtype)
        for g, group in enumerate(self.spec.observations):
            gp = params.observations[g]
            cfg = group_config_shape(self.spec, g)
            d = len(group.metrics)
            mean = gp.mean.reshape(-1, d)
            cov = full_covariance(group.covariance, gp.cov, cfg, d).reshape(-1, d, d)
            x = m[..., self.group_metric_index[g]].reshape(t * b, d)
            ll = emissions.group_loglik(x, mean, cov, patterns[g]).reshape((t, b) + cfg)
            given = self.group_given_index[g]
            order = sorted(range(len(given)), key=lambda i: given[i])
            ll = jnp.transpose(ll, (0, 1) + tuple(2 + i for i in order))
            shape = [self.sizes[v] if v in given else 1 for v in range(nvar)]
            total = total + ll.reshape((t, b) + tuple(shape))
        return jnp.broadcast_to(total, (t, b) + self.sizes).reshape(t, b, self.num_states)

    def _normalise(self, weights, loglik, shift):
        """u = weights * exp(loglik - shift), normalised: returns (u / sum u, log sum(weights * exp(loglik))).

        weights [B, K] >= 0, loglik [B, K], shift [B] = max_k loglik. If some row underflows (every state
        with weight has a tiny scaled likelihood), the whole step is redone in log space.
        """
        u = weights * jnp.exp(loglik - shift[:, None])
        s = jnp.sum(u, axis=-1)

        def linear(_):
            return u / s[:, None], jnp.log(s) + shift

        def log_space(_):
            lu = jnp.log(weights) + loglik
            mx = jnp.max(lu, axis=-1)
            mx = jnp.where(jnp.isfinite(mx), mx, 0.0)
            u2 = jnp.exp(lu - mx[:, None])
            s2 = jnp.sum(u2, axis=-1)
            return u2 / s2[:, None], jnp.log(s2) + mx

        return jax.lax.cond(jnp.any(s < UNDERFLOW), log_space, linear, None)

    def _predict(self, factors, alpha):
        b = alpha.shape[0]
        pred = sum_product(self.forward_plan, factors, alpha.reshape((b,) + self.sizes)).reshape(b, -1)
        return pred if self.state_mask is None else pred * self.state_mask

    def _forward(self, params, le, lengths, keep: bool):
        """Scan over time. le [T, B, K]. Returns (alphas [T, B, K] or None, log c [T, B])."""
        t_len, b, k = le.shape
        factors = stage_factors(self.forward_plan, self.spec, params.transitions)
        shift = jnp.max(le, axis=-1)
        valid = jnp.arange(t_len)[:, None] < lengths[None, :]
        init = jnp.broadcast_to(self.initial_joint(params), (b, k))
        alpha0, logc0 = self._normalise(init, le[0], shift[0])

        def step(alpha, xs):
            le_t, shift_t, valid_t = xs
            new, logc = self._normalise(self._predict(factors, alpha), le_t, shift_t)
            alpha = jnp.where(valid_t[:, None], new, alpha)
            logc = jnp.where(valid_t, logc, 0.0)
            return alpha, ((alpha if keep else None), logc)

        _, (alphas, logcs) = jax.lax.scan(step, alpha0, (le[1:], shift[1:], valid[1:]))
        logcs = jnp.concatenate([logc0[None], logcs], axis=0)
        if keep:
            alphas = jnp.concatenate([alpha0[None], alphas], axis=0)
        return alphas, logcs

    def _log_likelihood_impl(self, params, metrics, lengths, patterns):
        le = self._emissions_impl(params, metrics, patterns)
        _, logcs = self._forward(params, le, lengths, keep=False)
        return jnp.sum(logcs, axis=0)

    def _filter_impl(self, params, metrics, lengths, patterns):
        le = self._emissions_impl(params, metrics, patterns)
        alphas, logcs = self._forward(params, le, lengths, keep=True)
        return FilterResult(jnp.swapaxes(alphas, 0, 1), jnp.sum(logcs, axis=0))

    def _smooth_impl(self, params, metrics, lengths, patterns):
        le = self._emissions_impl(params, metrics, patterns)
        alphas, _ = self._forward(params, le, lengths, keep=True)
        t_len, b, k = le.shape
        factors = stage_factors(self.backward_plan, self.spec, params.transitions)
        shift = jnp.max(le, axis=-1)
        valid = jnp.arange(t_len)[:, None] < lengths[None, :]
        mask = 1.0 if self.state_mask is None else self.state_mask
        uniform = jnp.full((b, k), 1.0 / k, le.dtype)

        def step(beta_next, xs):
            # beta_next = p(m_{t+2:T} | z_{t+1}) up to a constant; xs are the quantities at t+1 and at t.
            le_n, shift_n, valid_n, alpha_t = xs
            v, _ = self._normalise(beta_next * mask, le_n, shift_n)
            beta = sum_product(self.backward_plan, factors, v.reshape((b,) + self.sizes)).reshape(b, k)
            beta = beta / jnp.sum(beta, axis=-1, keepdims=True)
            beta = jnp.where(valid_n[:, None], beta, uniform)
            gamma = alpha_t * beta
            return beta, gamma / jnp.sum(gamma, axis=-1, keepdims=True)

        xs = (le[1:], shift[1:], valid[1:], alphas[:-1])
        _, gammas = jax.lax.scan(step, uniform, xs, reverse=True)
        gammas = jnp.concatenate([gammas, alphas[-1:]], axis=0)
        return jnp.swapaxes(gammas, 0, 1)

    def _viterbi_impl(self, params, metrics, lengths, patterns):
        le = self._emissions_impl(params, metrics, patterns)
        t_len, b, k = le.shape
        log_factors = stage_factors(self.forward_plan, self.spec, params.transitions, log=True)
        log_mask = 0.0 if self.state_mask is None else jnp.log(self.state_mask)
        valid = jnp.arange(t_len)[:, None] < lengths[None, :]
        identity = jnp.broadcast_to(jnp.arange(k, dtype=jnp.int32), (b, k))
        delta0 = jnp.log(self.initial_joint(params))[None] + le[0]
        delta0 = delta0 - jnp.max(delta0, axis=-1, keepdims=True)

        def step(delta, xs):
            le_t, valid_t = xs
            best, pointer = max_product(self.forward_plan, log_factors, delta.reshape((b,) + self.sizes))
            new = best.reshape(b, k) + log_mask + le_t
            new = new - jnp.max(new, axis=-1, keepdims=True)  # keeps float32 precision over long sequences
            delta = jnp.where(valid_t[:, None], new, delta)
            pointer = jnp.where(valid_t[:, None], pointer.reshape(b, k), identity)
            return delta, pointer

        delta, pointers = jax.lax.scan(step, delta0, (le[1:], valid[1:]))
        last = jnp.argmax(delta, axis=-1).astype(jnp.int32)

        def back(z, pointer):
            prev = jnp.take_along_axis(pointer, z[:, None], axis=1)[:, 0]
            return prev, prev

        _, path = jax.lax.scan(back, last, pointers, reverse=True)
        path = jnp.concatenate([path, last[None]], axis=0)
        return jnp.swapaxes(path, 0, 1)


@functools.lru_cache(maxsize=32)
def _engine_cached(spec_json: str, fuse: bool) -> Engine:
    return Engine(ModelSpec.from_json(spec_json), fuse)


def engine_for(spec: ModelSpec, fuse: bool = True) -> Engine:
    """The (cached) engine of a spec."""
    return _engine_cached(spec.to_json(indent=None), fuse)
