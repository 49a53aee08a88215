"""The compiled form of a spec: static structure, message layouts and the per-parameter tables.

An `Engine` holds no parameters and no data. It fixes, once per spec, the factored contraction plans, the
"carry" layout of messages inside the scans (an order of the batch axis and the variables chosen so that
every factored contraction is a plain batched matmul), and how observation groups land in that layout. The
inference itself lives in pure functions (`functional.py`) that take an engine, a `Params` pytree and arrays;
the methods here are thin conveniences over them.

The model (what every inference function computes):
    p(z_1)        = pi(z_1) a(z_1) / sum_z pi(z) a(z)
    p(z' | z)     = prod_v T_v(z'_v | z_pa(v)) a(z') / N(z),   N(z) = sum_z' prod_v T_v(z'_v | z_pa(v)) a(z')
    p(m_t | z_t)  = prod_g N(m_t,g observed | mu_g(z), S_g(z))
with a(z) = 0 on the spec's state zeros and 1 elsewhere: the chain renormalised over allowed states, exactly
what `sample` draws. Without state zeros a = 1 and N = 1.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..params import Params, check_param_shapes, state_zero_mask
from ..spec import ModelSpec
from . import kinds
from .factored import best_carry, make_plan, make_schedule, safe_log, stage_factors, sum_product


class Tables(NamedTuple):
    """Everything inference needs from the parameters, computed once per call outside the scans (a pytree).

    factors / back_factors: per stage of the forward / backward plan (linear, arranged for the schedule);
    log_factors / log_back_factors: the same in log space for the canonical-layout log-space passes;
    emission: per group its kind's table (kinds.group_table), the configurations in carry order;
    initial: p(z_1) in carry layout [1 on the batch axis]; inv_norm: 1 / N(z) in carry layout (or None);
    support_factors: the forward factors of the indicators T > 0 (which states can follow which);
    has_zeros: [] bool, some CPT entry is an exact zero (then reachability must be tracked, see messages).
    """

    factors: tuple
    back_factors: tuple
    log_factors: tuple
    log_back_factors: tuple
    emission: tuple
    initial: jnp.ndarray
    inv_norm: jnp.ndarray | None
    support_factors: tuple
    has_zeros: jnp.ndarray


BATCH_LAST_FROM = 16  # sequences from which a layout with the batch axis last is used (Engine.for_batch)
SHORT_MINOR = 16      # ... where the searched layout's axes after the batch axis hold fewer values than this


class Engine:
    """Static structure of a spec for the inference functions. Build with `engine_for(spec)` (cached)."""

    def __init__(self, spec: ModelSpec, fuse: bool = True, batch_last: bool = False):
        self.spec = spec
        self.fuse = fuse
        self.sizes = spec.sizes
        self.num_states = spec.num_states
        self.metric_columns = spec.metric_columns
        self.variable_names = spec.variable_names
        self.forward_plan = make_plan(spec, "forward", fuse)
        self.backward_plan = make_plan(spec, "backward", fuse)
        tokens = best_carry(self.forward_plan, self.backward_plan, len(self.sizes), batch_last)
        self.carry_tokens = tokens
        self._batch_last_sibling = None
        self.forward_schedule = make_schedule(self.forward_plan, tuple(x if x == "a" else f"p{x}" for x in tokens))
        self.backward_schedule = make_schedule(self.backward_plan, tuple(x if x == "a" else f"n{x}" for x in tokens))
        # canonical order of a message is (batch, variable 0, ..., variable V-1)
        self._to_carry = tuple(0 if x == "a" else 1 + x for x in tokens)
        self._from_carry = tuple(int(i) for i in np.argsort(self._to_carry))
        self.batch_axis = tokens.index("a")
        self.state_axes = tuple(i for i in range(len(tokens)) if i != self.batch_axis)
        self.group_metric_index = tuple(
            np.array([self.metric_columns.index(m) for m in g.metrics], dtype=np.int32) for g in spec.observations
        )
        self.group_given_index = tuple(tuple(spec.index(x) for x in g.given) for g in spec.observations)
        self.label_intervals = tuple(kinds.label_intervals(spec, g) for g in range(len(spec.observations)))
        self.state_mask = state_zero_mask(spec).reshape(-1) if spec.state_zeros else None

    def __repr__(self) -> str:
        return f"Engine({self.spec.name!r}, {self.num_states} joint states)"

    def for_batch(self, batch: int) -> Engine:
        """The engine to run `batch` sequences with: this one, or where its layout has the batch axis inside
        with fewer than SHORT_MINOR values after it (the fewest-transposes layout of some specs, e.g. [Q, R,
        batch, D] for RCC-8 x QTC x QDC) and batch >= BATCH_LAST_FROM, a sibling of the same spec whose layout
        has it last. A minor batch axis lets every element-wise pass and per-sequence reduction run along
        contiguous sequences instead of along D's 5 values, which outweighs its two transposes per step from B
        of about 10 on (RCC-8 x QTC x QDC at B = 100: filter 139 -> 102 ms, smoother 288 -> 238 ms); for one
        sequence the layout without transposes is faster (2.8 against 7.0 ms), and so it is where 27 values
        follow the batch axis (the independent-HMM spec's [R, D, batch, Q] at B = 1000: filter 222 against
        294 ms batch-last). Both give the same numbers to float32 rounding."""
        after = self.carry_tokens[self.batch_axis + 1:]
        if batch < BATCH_LAST_FROM or not after or int(np.prod([self.sizes[v] for v in after])) >= SHORT_MINOR:
            return self
        if self._batch_last_sibling is None:
            self._batch_last_sibling = Engine(self.spec, self.fuse, batch_last=True)
        return self._batch_last_sibling

    # ---- layouts ----------------------------------------------------------------------------------------
    def to_carry(self, x, lead: int = 0):
        """[*lead, B, n_1..n_V] (canonical) -> [*lead, *carry layout]."""
        return jnp.transpose(x, tuple(range(lead)) + tuple(lead + i for i in self._to_carry))

    def from_carry(self, x, lead: int = 0):
        """[*lead, *carry layout] -> [*lead, B, n_1..n_V]."""
        return jnp.transpose(x, tuple(range(lead)) + tuple(lead + i for i in self._from_carry))

    def states_in_carry(self, flat_states):
        """[K] -> a carry-shaped array with batch size 1, broadcastable against messages."""
        return self.to_carry(jnp.reshape(flat_states, (1,) + self.sizes))

    def sum_states(self, x):
        """A carry-laid message -> its sum over states, [B]."""
        return jnp.sum(x, axis=self.state_axes)

    def per_sequence(self, v):
        """[B] -> broadcastable against a carry-laid message."""
        shape = [1] * (len(self.state_axes) + 1)
        shape[self.batch_axis] = v.shape[0]
        return jnp.reshape(v, shape)

    def carry_to_joint(self, x, lead: int = 1):
        """[*lead, *carry] -> [B, *lead, K] (batch first)."""
        x = self.from_carry(x, lead=lead)
        x = jnp.moveaxis(x, lead, 0)
        return x.reshape(x.shape[: 1 + lead] + (self.num_states,))

    def carry_to_variables(self, x, lead: int = 1) -> dict:
        """[*lead, *carry] (a joint distribution) -> {name: [B, *lead, n_v]} marginals."""
        joint = self.from_carry(x, lead=lead)
        nd = len(self.sizes)
        out = {}
        for v, name in enumerate(self.variable_names):
            m = jnp.sum(joint, axis=tuple(lead + 1 + u for u in range(nd) if u != v))
            out[name] = jnp.moveaxis(m, lead, 0)
        return out

    def variable_marginals(self, joint) -> tuple:
        """Joint marginals [..., K] -> per-variable marginals, one [..., n_v] per variable (spec order)."""
        x = jnp.reshape(joint, jnp.shape(joint)[:-1] + self.sizes)
        nd = len(self.sizes)
        lead = x.ndim - nd
        return tuple(jnp.sum(x, axis=tuple(lead + u for u in range(nd) if u != v)) for v in range(nd))

    def unravel(self, joint_index):
        """Joint state indices [...] -> per-variable label indices [..., V]."""
        return jnp.stack(jnp.unravel_index(jnp.asarray(joint_index), self.sizes), axis=-1)

    # ---- parameter tables -------------------------------------------------------------------------------
    def initial_joint(self, params: Params):
        """p(z_1) as [K]: the initial tables times the state-zero mask, renormalised over allowed states."""
        if self.spec.initial == "joint":
            p = jnp.reshape(params.initial[0], (-1,))
        else:
            p = jnp.asarray(params.initial[0])
            for q in params.initial[1:]:
                p = (p[:, None] * q[None, :]).reshape(-1)
        if self.state_mask is None:
            return p
        p = p * self.state_mask
        return p / jnp.sum(p)

    def tables(self, params: Params, pattern_tables: bool = False) -> Tables:
        """The per-call tables of `params` (differentiable). pattern_tables: also the coefficients of every
        missingness pattern (for many small calls, e.g. an online filter, that gather them per row)."""
        spec = self.spec
        # every inference call builds its tables here: a Params of another spec fails naming the array
        # (shapes are static, so this costs nothing under jit and runs once per trace)
        check_param_shapes(spec, params)
        trans = tuple(jnp.asarray(t) for t in params.transitions)
        factors = stage_factors(self.forward_plan, spec, trans, schedule=self.forward_schedule)
        back = stage_factors(self.backward_plan, spec, trans, schedule=self.backward_schedule)
        log_f = stage_factors(self.forward_plan, spec, trans, log=True)
        log_b = stage_factors(self.backward_plan, spec, trans, log=True)
        inv_norm = None
        if self.state_mask is not None:
            mask = self.states_in_carry(jnp.asarray(self.state_mask))
            norm = sum_product(self.backward_plan, self.backward_schedule, back, mask)
            inv_norm = jnp.where(norm > 0, 1.0 / jnp.where(norm > 0, norm, 1.0), 0.0)
        indicators = tuple((t > 0).astype(t.dtype) for t in trans)
        support = stage_factors(self.forward_plan, spec, indicators, schedule=self.forward_schedule)
        has_zeros = jnp.any(jnp.stack([jnp.any(t == 0) for t in trans]))
        return Tables(factors, back, log_f, log_b, self.emission_tables(params, pattern_tables),
                      self.states_in_carry(self.initial_joint(params)), inv_norm, support, has_zeros)

    def emission_tables(self, params: Params, pattern_tables: bool = False) -> tuple:
        """Per group its kind's table (kinds.group_table), the configurations in the carry's order of the
        group's variables (pattern_tables: a Gaussian group's coefficients of every missingness pattern)."""
        return tuple(kinds.group_table(self.spec, g, params.observations[g], self._group_order(g), pattern_tables)
                     for g in range(len(self.spec.observations)))

    def _group_order(self, g: int) -> list[int]:
        """Positions (within the group's given variables) in the carry's order of those variables."""
        given = self.group_given_index[g]
        return [given.index(x) for x in self.carry_tokens if x != "a" and x in given]

    # ---- emissions and evidence in carry layout ---------------------------------------------------------
    def emissions(self, tables: Tables, metrics_tb):
        """metrics [T, B, M] (NaN = missing) -> log p(m_t | z_t) [T, *carry layout], any missingness."""
        t, b = metrics_tb.shape[:2]
        tokens = self.carry_tokens
        total = 0.0
        for g in range(len(self.spec.observations)):
            given = self.group_given_index[g]
            in_carry = [x for x in tokens if x == "a" or x in given]
            vars_sorted = [x for x in in_carry if x != "a"]
            batch_last = in_carry[-1] == "a"
            ll = kinds.group_loglik(self.spec, g, tables.emission[g], metrics_tb[..., self.group_metric_index[g]],
                                    self.label_intervals[g], batch_last)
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

    def clamp_potentials(self, labels_tb):
        """labels [T, B, V] (-1 = free) -> [T, *carry] with 0 where allowed and -inf elsewhere."""
        t, b = labels_tb.shape[:2]
        total = 0.0
        for v, n in enumerate(self.sizes):
            lv = labels_tb[..., v][..., None]
            pot = jnp.where((lv < 0) | (lv == jnp.arange(n)), 0.0, -jnp.inf)  # [T, B, n]
            if self.carry_tokens.index(v) < self.batch_axis:
                pot = jnp.swapaxes(pot, 1, 2)
            shape = [t] + [b if x == "a" else (n if x == v else 1) for x in self.carry_tokens]
            total = total + pot.reshape(shape)
        return total

    def evidence(self, tables: Tables, metrics_tb, labels_tb=None):
        """Emissions plus, where labels clamp a variable, log 1[z_v = label]: [T, *carry]."""
        le = self.emissions(tables, metrics_tb)
        return le if labels_tb is None else le + self.clamp_potentials(labels_tb)

    # ---- one predict step -------------------------------------------------------------------------------
    def predict(self, tables: Tables, alpha):
        """alpha [*carry] -> sum_z alpha(z) p(z' | z) [*carry] (linear space)."""
        if tables.inv_norm is not None:
            alpha = alpha * tables.inv_norm
        pred = sum_product(self.forward_plan, self.forward_schedule, tables.factors, alpha)
        return pred if self.state_mask is None else pred * self.states_in_carry(self.state_mask)

    def reachable(self, tables: Tables, support):
        """support [*carry] in {0, 1} (states with exact mass) -> {0, 1}: the states one step can reach."""
        r = sum_product(self.forward_plan, self.forward_schedule, tables.support_factors, support) > 0
        r = r.astype(support.dtype)
        return r if self.state_mask is None else r * self.states_in_carry(self.state_mask)

    def back_predict(self, tables: Tables, v):
        """v(z') [*carry] -> sum_z' p(z' | z) v(z') [*carry] (linear space; v already includes the mask)."""
        beta = sum_product(self.backward_plan, self.backward_schedule, tables.back_factors, v)
        return beta if tables.inv_norm is None else beta * tables.inv_norm

    def log_mask(self):
        """log a(z) in canonical layout [1, *sizes] (0 without state zeros)."""
        if self.state_mask is None:
            return 0.0
        return safe_log(jnp.asarray(self.state_mask)).reshape((1,) + self.sizes)

    def log_inv_norm(self, tables: Tables):
        """-log N(z) in canonical layout [1, *sizes] (0 without state zeros)."""
        if tables.inv_norm is None:
            return 0.0
        return safe_log(self.from_carry(tables.inv_norm))

    # ---- thin conveniences over the pure functions (functional.py) --------------------------------------
    def log_likelihood(self, params, metrics, lengths=None, labels=None):
        """log p(m_1:T_b) per sequence: [B]."""
        from .functional import log_likelihood

        return log_likelihood(self, params, metrics, lengths, labels)

    def filter(self, params, metrics, lengths=None, labels=None):
        """FilterResult with per-variable marginals {name: [B, T, n_v]} and log p(m) [B]."""
        from .functional import filter as filter_

        return filter_(self, params, metrics, lengths, labels)

    def filter_joint(self, params, metrics, lengths=None, labels=None):
        """FilterResult with joint marginals [B, T, K]."""
        from .functional import filter as filter_

        return filter_(self, params, metrics, lengths, labels, joint=True)

    def smooth(self, params, metrics, lengths=None, labels=None):
        """SmoothResult with per-variable marginals {name: [B, T, n_v]}."""
        from .functional import smooth

        return smooth(self, params, metrics, lengths, labels)

    def smooth_joint(self, params, metrics, lengths=None, labels=None):
        """SmoothResult with joint marginals [B, T, K]."""
        from .functional import smooth

        return smooth(self, params, metrics, lengths, labels, joint=True)

    def viterbi(self, params, metrics, lengths=None, labels=None):
        """ViterbiResult: per-variable label indices {name: [B, T]}, joint indices [B, T], log-probability."""
        from .functional import viterbi

        return viterbi(self, params, metrics, lengths, labels)

    def emission_log_likelihoods(self, params, metrics, lengths=None):
        """log p(m_t | z_t = k) for every joint state: [B, T, K] (no scan; for inspection and tests); 0 at
        the steps at or after a sequence's length, which every inference call ignores (as an unobserved step)."""
        from .functional import check_inputs

        m, n, _ = check_inputs(self, metrics, lengths, None)
        le = self.carry_to_joint(self.emissions(self.tables(params), jnp.swapaxes(m, 0, 1)))
        return jnp.where((jnp.arange(m.shape[1])[None, :] < n[:, None])[..., None], le, 0.0)


@functools.lru_cache(maxsize=32)
def _engine_cached(spec_json: str, fuse: bool) -> Engine:
    return Engine(ModelSpec.from_json(spec_json), fuse)


def engine_for(spec: ModelSpec, fuse: bool = True) -> Engine:
    """The (cached) engine of a spec."""
    return _engine_cached(spec.to_json(indent=None), fuse)
