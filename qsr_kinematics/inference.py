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
from .factored import best_carry, make_plan, make_schedule, max_product, stage_factors, sum_product
from .params import Params, full_covariance, group_config_shape, state_zero_mask
from .spec import ModelSpec

UNDERFLOW = 1e-30


class FilterResult(NamedTuple):
    """Filtering output: marginals (per variable [B, T, n_v], or the joint [B, T, K]) and log p(m) [B]."""

    marginals: tuple | jnp.ndarray  # per variable [B, T, n_v] (filter) or joint [B, T, K] (filter_joint)
    log_likelihood: jnp.ndarray     # [B]


class Engine:
    """The compiled form of a spec: static structure plus jitted pure functions of (params, data).

    Holds no parameters. Build once per spec (`engine_for(spec)` caches) and call with any Params.
    Inside the scans the message lives in a "carry" layout (an order of the batch axis and the variables)
    chosen so that every factored contraction is a plain batched matmul with no transposes.
    """

    def __init__(self, spec: ModelSpec, fuse: bool = True):
        self.spec = spec
        self.sizes = spec.sizes
        self.num_states = spec.num_states
        self.metric_columns = spec.metric_columns
        self.forward_plan = make_plan(spec, "forward", fuse)
        self.backward_plan = make_plan(spec, "backward", fuse)
        tokens = best_carry(self.forward_plan, self.backward_plan, len(self.sizes))
        self.carry_tokens = tokens
        self.forward_schedule = make_schedule(self.forward_plan, tuple(x if x == "a" else f"p{x}" for x in tokens))
        self.backward_schedule = make_schedule(self.backward_plan, tuple(x if x == "a" else f"n{x}" for x in tokens))
        # canonical order of a message is (batch, variable 0, ..., variable V-1)
        self._to_carry = tuple(0 if x == "a" else 1 + x for x in tokens)
        self._from_carry = tuple(int(i) for i in np.argsort(self._to_carry))
        self._batch_axis = tokens.index("a")
        self._state_axes = tuple(i for i in range(len(tokens)) if i != self._batch_axis)
        self.group_metric_index = tuple(
            np.array([self.metric_columns.index(m) for m in g.metrics], dtype=np.int32) for g in spec.observations
        )
        self.group_given_index = tuple(tuple(spec.index(x) for x in g.given) for g in spec.observations)
        mask = state_zero_mask(spec) if spec.state_zeros else None
        self.state_mask = None if mask is None else mask.reshape(-1)
        static = ("patterns", "robust", "output")
        self._log_likelihood = jax.jit(self._log_likelihood_impl, static_argnames=static[:2])
        self._filter = jax.jit(self._filter_impl, static_argnames=static)
        self._smooth = jax.jit(self._smooth_impl, static_argnames=static)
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

    def prepare_labels(self, labels, shape):
        """Validate clamped labels [B, T, V] (int, -1 = free) against the metrics' [B, T]."""
        if labels is None:
            return None
        lab = np.asarray(labels)
        if lab.shape != tuple(shape) + (len(self.sizes),) or not np.issubdtype(lab.dtype, np.integer):
            raise QSRKError(f"labels: expected integers of shape {list(shape) + [len(self.sizes)]} (-1 = free), "
                            f"got {lab.dtype} {list(lab.shape)}")
        high = np.asarray(self.sizes)
        if (lab < -1).any() or (lab >= high).any():
            v = int(np.argwhere((lab < -1) | (lab >= high))[0, -1])
            raise QSRKError(f"labels: variable {self.spec.variables[v].name} takes indices -1..{high[v] - 1}")
        return jnp.asarray(lab, dtype=jnp.int32)

    def _run(self, fn, params, metrics, lengths, labels=None):
        """Fast (linear-space) pass; if any step underflowed, the same computation in log space."""
        m, lengths, patterns = self.prepare(metrics, lengths)
        labels = self.prepare_labels(labels, m.shape[:2])
        out, underflow = fn(params, m, lengths, labels, patterns=patterns, robust=False)
        if bool(underflow):
            out, _ = fn(params, m, lengths, labels, patterns=patterns, robust=True)
        return out

    # ---- public API -------------------------------------------------------------------------------------
    def emission_log_likelihoods(self, params: Params, metrics, lengths=None) -> jnp.ndarray:
        """log p(m_t | z_t = k) for every joint state: [B, T, K]."""
        m, lengths, patterns = self.prepare(metrics, lengths)
        return self._carry_to_bt(self._emissions(params, m, patterns=patterns))

    def log_likelihood(self, params: Params, metrics, lengths=None, labels=None) -> jnp.ndarray:
        """log p(m_1:T_b) per sequence: [B]."""
        return self._run(self._log_likelihood, params, metrics, lengths, labels)

    def filter(self, params: Params, metrics, lengths=None, labels=None) -> FilterResult:
        """Filtered marginals of each variable p(v_t | m_1:t), one [B, T, n_v] per variable, and the
        log-likelihood [B]. Exact: reduced from the joint filter inside the scan."""
        return self._run(functools.partial(self._filter, output="variables"), params, metrics, lengths, labels)

    def filter_joint(self, params: Params, metrics, lengths=None, labels=None) -> FilterResult:
        """Filtered joint marginals p(z_t | m_1:t) [B, T, K] (K in C order over the variables) and [B]."""
        return self._run(functools.partial(self._filter, output="joint"), params, metrics, lengths, labels)

    def smooth(self, params: Params, metrics, lengths=None, labels=None) -> tuple:
        """Smoothed marginals of each variable p(v_t | m_1:T), one [B, T, n_v] per variable."""
        return self._run(functools.partial(self._smooth, output="variables"), params, metrics, lengths, labels)

    def smooth_joint(self, params: Params, metrics, lengths=None, labels=None) -> jnp.ndarray:
        """Smoothed joint marginals p(z_t | m_1:T) [B, T, K]."""
        return self._run(functools.partial(self._smooth, output="joint"), params, metrics, lengths, labels)

    def viterbi(self, params: Params, metrics, lengths=None, labels=None) -> jnp.ndarray:
        """The joint MAP path argmax_z p(z_1:T | m_1:T) as joint state indices [B, T]."""
        m, lengths, patterns = self.prepare(metrics, lengths)
        return self._viterbi(params, m, lengths, self.prepare_labels(labels, m.shape[:2]), patterns=patterns)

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

    def to_carry(self, x, lead: int = 0):
        """[*lead, B, n_1..n_V] (canonical) -> [*lead, *carry layout]."""
        return jnp.transpose(x, tuple(range(lead)) + tuple(lead + i for i in self._to_carry))

    def from_carry(self, x, lead: int = 0):
        return jnp.transpose(x, tuple(range(lead)) + tuple(lead + i for i in self._from_carry))

    def _states_in_carry(self, flat_states):
        """[K] -> carry-shaped [.., 1 (batch), ..] broadcastable array."""
        return self.to_carry(flat_states.reshape((1,) + self.sizes))

    def _sum_states(self, x):
        return jnp.sum(x, axis=self._state_axes)

    def _per_sequence(self, v):
        """[B] -> broadcastable against a carry-laid message."""
        shape = [1] * (len(self._state_axes) + 1)
        shape[self._batch_axis] = v.shape[0]
        return v.reshape(shape)

    def _emissions_impl(self, params: Params, metrics_bt, patterns):
        """metrics [B, T, M] -> log-likelihoods [T, *carry layout] (time-major for the scans).

        Each group's configurations are ordered as the carry orders its variables, so the result lands in
        the carry layout without a transpose when the batch axis is minor.
        """
        m = jnp.swapaxes(metrics_bt, 0, 1)
        t, b = m.shape[:2]
        tokens = self.carry_tokens
        total = 0.0
        for g, group in enumerate(self.spec.observations):
            gp = params.observations[g]
            cfg = group_config_shape(self.spec, g)
            d = len(group.metrics)
            given = self.group_given_index[g]
            # configurations re-ordered to the carry's order of the group's variables
            in_carry = [x for x in tokens if x == "a" or x in given]
            order = [given.index(x) for x in in_carry if x != "a"]
            mean = jnp.transpose(gp.mean, order + [len(cfg)]).reshape(-1, d)
            cov = full_covariance(group.covariance, gp.cov, cfg, d)
            cov = (jnp.transpose(cov, order + [len(cfg), len(cfg) + 1]) if cov.ndim > 2 else cov).reshape(-1, d, d)
            batch_last = in_carry[-1] == "a"
            ll = emissions.group_loglik(m[..., self.group_metric_index[g]], mean, cov, patterns[g], batch_last)
            vars_sorted = [x for x in in_carry if x != "a"]
            if batch_last:
                ll = ll.reshape((t,) + tuple(self.sizes[v] for v in vars_sorted) + (b,))
                laid = vars_sorted + ["a"]
            else:
                ll = ll.reshape((t, b) + tuple(self.sizes[v] for v in vars_sorted))
                laid = ["a"] + vars_sorted
            ll = jnp.transpose(ll, (0,) + tuple(1 + laid.index(x) for x in in_carry))
            shape = [b if x == "a" else (self.sizes[x] if x in given else 1) for x in tokens]
            total = total + ll.reshape((t,) + tuple(shape))
        full = tuple(b if x == "a" else self.sizes[x] for x in tokens)
        return jnp.broadcast_to(total, (t,) + full)

    def _scan_emissions(self, params, metrics, patterns, labels=None):
        """Emissions [T, *carry] plus, where labels clamp a variable, log 1[z_v = label] (evidence)."""
        # The barrier keeps XLA from re-laying-out or fusing the emission product into the scan's
        # consumers, which measured 10-20% slower on CPU.
        le = jax.lax.optimization_barrier(self._emissions_impl(params, metrics, patterns))
        return le if labels is None else le + self._clamp_potentials(labels)

    def _clamp_potentials(self, labels):
        """labels [B, T, V] (-1 = free) -> [T, *carry] with 0 where allowed and -inf elsewhere."""
        lab = jnp.swapaxes(labels, 0, 1)
        t, b = lab.shape[:2]
        total = 0.0
        for v, n in enumerate(self.sizes):
            lv = lab[..., v][..., None]
            pot = jnp.where((lv < 0) | (lv == jnp.arange(n)), 0.0, -jnp.inf)  # [T, B, n]
            if self.carry_tokens.index(v) < self._batch_axis:
                pot = jnp.swapaxes(pot, 1, 2)
            shape = [t] + [b if x == "a" else (n if x == v else 1) for x in self.carry_tokens]
            total = total + pot.reshape(shape)
        return total

    def _evidence(self, le_carry, robust: bool):
        """Per-step evidence for the scans: (le, shift = max_z le) in the fast path, (le,) in log space.

        The exponential is taken inside the scan, fused with the product, so no exp(le) array is stored.
        """
        if robust:
            return (le_carry,)
        return le_carry, jnp.max(le_carry, axis=tuple(1 + i for i in self._state_axes))

    def _normalise(self, weights, evidence):
        """u = weights * p(m_t | z), normalised: returns (u / sum u, log sum u, underflowed [B]).

        weights >= 0 in carry layout; evidence is one step of `_evidence` (fast or log space).
        """
        if len(evidence) == 2:
            le, shift = evidence
            u = weights * jnp.exp(le - self._per_sequence(shift))
            s = self._sum_states(u)
            return u / self._per_sequence(s), jnp.log(s) + shift, s < UNDERFLOW
        (le,) = evidence
        lu = jnp.log(weights) + le
        mx = jnp.max(lu, axis=self._state_axes)
        mx = jnp.where(jnp.isfinite(mx), mx, 0.0)
        u = jnp.exp(lu - self._per_sequence(mx))
        s = self._sum_states(u)
        return u / self._per_sequence(s), jnp.log(s) + mx, jnp.zeros_like(s, dtype=bool)

    def _predict(self, factors, alpha):
        """alpha in carry layout -> sum_z alpha(z) p(z' | z), in carry layout."""
        pred = sum_product(self.forward_plan, self.forward_schedule, factors, alpha)
        return pred if self.state_mask is None else pred * self._mask_carry

    @property
    def _mask_carry(self):
        return self._states_in_carry(jnp.asarray(self.state_mask))

    def _variables_in_carry(self, x):
        """A carry-laid joint -> per variable, its marginal with axes (variable, batch) in carry order."""
        return tuple(jnp.sum(x, axis=tuple(i for i in self._state_axes if self.carry_tokens[i] != v))
                     for v in range(len(self.sizes)))

    def _variables_to_bt(self, ys):
        """Per variable [T, (n_v, B) in carry order] -> [B, T, n_v]."""
        out = []
        for v, y in enumerate(ys):
            v_first = self.carry_tokens.index(v) < self._batch_axis
            out.append(jnp.transpose(y, (2, 0, 1)) if v_first else jnp.swapaxes(y, 0, 1))
        return tuple(out)

    def _forward(self, params, le, lengths, keep: str, robust: bool):
        """Scan over time. le [T, *carry]. keep: "none", "joint" or "variables".

        Returns (kept [T, *carry] or per-variable [T, ...] or None, log c [T, B], underflow).
        """
        t_len = le.shape[0]
        evidence = self._evidence(le, robust)
        factors = stage_factors(self.forward_plan, self.spec, params.transitions, schedule=self.forward_schedule)
        valid = jnp.arange(t_len)[:, None] < lengths[None, :]
        init = jnp.broadcast_to(self._states_in_carry(self.initial_joint(params)), le.shape[1:])
        alpha0, logc0, under0 = self._normalise(init, tuple(x[0] for x in evidence))

        def step(carry, xs):
            alpha, under = carry
            *ev, valid_t = xs
            new, logc, u = self._normalise(self._predict(factors, alpha), tuple(ev))
            alpha = jnp.where(self._per_sequence(valid_t), new, alpha)
            logc = jnp.where(valid_t, logc, 0.0)
            return (alpha, under | jnp.any(u & valid_t)), (self._kept(alpha, keep), logc)

        xs = tuple(x[1:] for x in evidence) + (valid[1:],)
        (_, under), (kept, logcs) = jax.lax.scan(step, (alpha0, jnp.any(under0)), xs)
        logcs = jnp.concatenate([logc0[None], logcs], axis=0)
        if keep != "none":
            kept = jax.tree.map(lambda first, rest: jnp.concatenate([first[None], rest], axis=0),
                                self._kept(alpha0, keep), kept)
        return kept, logcs, under

    def _kept(self, x, keep: str):
        return {"none": None, "joint": x, "variables": self._variables_in_carry(x)}[keep]

    def _carry_to_bt(self, x):
        """[T, *carry] -> [B, T, K]."""
        x = self.from_carry(x, lead=1)
        return jnp.swapaxes(x, 0, 1).reshape(x.shape[1], x.shape[0], self.num_states)

    def _log_likelihood_impl(self, params, metrics, lengths, labels, patterns, robust):
        le = self._scan_emissions(params, metrics, patterns, labels)
        _, logcs, under = self._forward(params, le, lengths, keep="none", robust=robust)
        return jnp.sum(logcs, axis=0), under

    def _filter_impl(self, params, metrics, lengths, labels, patterns, robust, output):
        le = self._scan_emissions(params, metrics, patterns, labels)
        kept, logcs, under = self._forward(params, le, lengths, keep=output, robust=robust)
        marg = self._carry_to_bt(kept) if output == "joint" else self._variables_to_bt(kept)
        return FilterResult(marg, jnp.sum(logcs, axis=0)), under

    def _smooth_impl(self, params, metrics, lengths, labels, patterns, robust, output):
        le = self._scan_emissions(params, metrics, patterns, labels)
        alphas, _, under = self._forward(params, le, lengths, keep="joint", robust=robust)
        t_len = le.shape[0]
        evidence = self._evidence(le, robust)
        factors = stage_factors(self.backward_plan, self.spec, params.transitions, schedule=self.backward_schedule)
        valid = jnp.arange(t_len)[:, None] < lengths[None, :]
        mask = 1.0 if self.state_mask is None else self._mask_carry
        uniform = jnp.full(le.shape[1:], 1.0 / self.num_states, le.dtype)

        def step(carry, xs):
            # beta_next = p(m_{t+2:T} | z_{t+1}) up to a constant; evidence is at t+1, alpha at t.
            beta_next, under = carry
            *ev, valid_n, alpha_t = xs
            v, _, u = self._normalise(beta_next * mask, tuple(ev))
            beta = sum_product(self.backward_plan, self.backward_schedule, factors, v)
            beta = beta / self._per_sequence(self._sum_states(beta))
            beta = jnp.where(self._per_sequence(valid_n), beta, uniform)
            gamma = alpha_t * beta
            gamma = gamma / self._per_sequence(self._sum_states(gamma))
            return (beta, under | jnp.any(u & valid_n)), self._kept(gamma, output)

        xs = tuple(x[1:] for x in evidence) + (valid[1:], alphas[:-1])
        (_, under_b), gammas = jax.lax.scan(step, (uniform, under), xs, reverse=True)
        gammas = jax.tree.map(lambda rest, last: jnp.concatenate([rest, last[None]], axis=0), gammas,
                              self._kept(alphas[-1], output))
        return (self._carry_to_bt(gammas) if output == "joint" else self._variables_to_bt(gammas)), under_b

    def _viterbi_impl(self, params, metrics, lengths, labels, patterns):
        le = self.from_carry(self._scan_emissions(params, metrics, patterns, labels), lead=1)
        t_len, b = le.shape[:2]
        k = self.num_states
        le = le.reshape(t_len, b, k)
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
