"""Expected sufficient statistics of a chunk: the engine's forward filter, then a hand-written backward pass.

Forward (the engine's scan): alpha_t(z) = p(z_t | m_1:t) and log c_t = log p(m_t | m_1:t-1), so that
alpha_t+1 = pred_t * r_t+1 with pred_t = P^T alpha_t (the factored predict) and r_t+1 = exp(le_t+1 - log c_t+1).
Backward, with beta scaled so that alpha_t . beta_t = 1 (the scale comes from the forward's log c_t):
    ct_t(z')    = r_t+1(z') beta_t+1(z')              the cotangent of step t's predict
    xi_t(z, z') = alpha_t(z) P(z' | z) ct_t(z')        the pairwise posterior (never formed)
    beta_t      = P ct_t                               the predict's transpose applied to ct_t
    dL/dF_s    += sum_b (the predict's vjp w.r.t. stage s's factor at ct_t)
All three come from one vjp of the engine's predict per step (`sum_product` over the plan: the same code for
any spec); afterwards E[N_v] = T_v * dL/dT_v by the chain rule through `stage_factors`, once. gamma_t =
alpha_t beta_t gives the initial counts and, per step, each observation group's pattern sums (N, sum x,
sum x x^T of centred, zero-filled metrics) as one [S, B] x [B, patterns * features] product. Nothing K x K
is formed and only alpha [T, B, K] is stored. The backward pass has no exponent of its own to underflow: the
scale is fixed by the forward's log c_t, so the forward's log-space fallback (robust) covers both passes.
"""

from __future__ import annotations

import string

import jax
import jax.numpy as jnp

from ..inference import Engine, emissions, messages
from ..inference.factored import stage_factors
from ..params import Params


def _letter(token) -> str:
    """Einsum letter of a carry token: "a" batch, variables "b", "c", ..."""
    return "a" if token == "a" else string.ascii_lowercase[1 + token]


def group_features(engine: Engine, metrics, centres, patterns) -> tuple:
    """Per group, [T, B, P * F]: for each present pattern p != 0 (P of them), the emission features
    phi = [1, xc, xc_i xc_j (i <= j)] (xc centred, zero-filled) on the rows with pattern p and 0 elsewhere."""
    x_tb = jnp.swapaxes(metrics, 0, 1)
    out = []
    for g in range(len(engine.spec.observations)):
        x = x_tb[..., engine.group_metric_index[g]]
        phi = emissions.features(x, centres[g])
        pat = emissions.pattern_index(~jnp.isnan(x))
        present = [p for p in patterns[g] if p != 0]
        if not present:  # the group is missing throughout the chunk: no statistics
            out.append(jnp.zeros(x.shape[:2] + (0,), x.dtype))
            continue
        onehot = jnp.stack([pat == p for p in present], axis=-1).astype(x.dtype)
        out.append((onehot[..., :, None] * phi[..., None, :]).reshape(x.shape[:2] + (-1,)))
    return tuple(out)


def _group_sums(engine: Engine, gamma, feats):
    """gamma [*carry] (weighted posterior), feats per group [B, P * F] -> per group [*given in carry, P * F]."""
    out = []
    tokens = engine.carry_tokens
    for g, f in enumerate(feats):
        given = engine.group_given_index[g]
        summed = tuple(i for i, x in enumerate(tokens) if x != "a" and x not in given)
        gam = jnp.sum(gamma, axis=summed) if summed else gamma
        kept = "".join(_letter(x) for x in tokens if x == "a" or x in given)
        out.append(jnp.einsum(f"{kept},az->{kept.replace('a', '')}z", gam, f))
    return tuple(out)


def _split_groups(engine: Engine, sums, patterns) -> tuple:
    """Per group [*given in carry order, P * F] -> {pattern: (N [S], S1 [S, d], S2 [S, d, d])}."""
    groups = []
    tokens = engine.carry_tokens
    for g, s in enumerate(sums):
        given = engine.group_given_index[g]
        in_carry = [x for x in tokens if x != "a" and x in given]
        s = jnp.transpose(s, [in_carry.index(v) for v in given] + [len(given)])
        d = len(engine.group_metric_index[g])
        present = [p for p in patterns[g] if p != 0]
        if not present:  # nothing observed, or a non-conjugate group (its rows travel separately)
            groups.append({})
            continue
        s = s.reshape(-1, len(present), emissions.num_features(d))
        i, j = emissions._pairs(d)
        upper = s[:, :, 1 + d:]
        s2 = jnp.zeros(s.shape[:2] + (d, d), s.dtype).at[:, :, i, j].set(upper).at[:, :, j, i].set(upper)
        groups.append({p: (s[:, k, 0], s[:, k, 1:1 + d], s2[:, k]) for k, p in enumerate(present)})
    return tuple(groups)


def _config_marginals(engine: Engine, gamma, groups) -> tuple:
    """gamma [*carry] -> per listed group its configurations' posterior [B, S] (spec order of the given)."""
    tokens = engine.carry_tokens
    out = []
    for g in groups:
        given = engine.group_given_index[g]
        summed = tuple(i for i, x in enumerate(tokens) if x != "a" and x not in given)
        gam = jnp.sum(gamma, axis=summed) if summed else gamma
        kept = [x for x in tokens if x == "a" or x in given]
        gam = jnp.transpose(gam, [kept.index("a")] + [kept.index(v) for v in given])
        out.append(gam.reshape(gam.shape[0], -1))
    return tuple(out)


def _initial_counts(engine: Engine, params: Params, gamma0):
    """gamma_0 [*carry] (weighted) -> expected counts of each initial table."""
    joint = jnp.sum(engine.from_carry(gamma0), axis=0)  # [n_1, ..., n_V]
    if engine.spec.initial == "joint":
        return (joint.reshape(params.initial[0].shape),)
    nvar = len(engine.sizes)
    return tuple(jnp.sum(joint, axis=tuple(u for u in range(nvar) if u != v)) for v in range(nvar))


def chunk_statistics(engine: Engine, params: Params, metrics, lengths, labels, weights, centres, patterns,
                     robust: bool):
    """Weighted expected statistics of one chunk: metrics [B, T, M] (checked), lengths [B], labels [B, T, V]
    or None, weights [B]; patterns: per group, the missingness patterns whose sums are kept. Returns (initial
    counts, transition counts [*parents, n_v] per variable, per group {pattern: (N, S1, S2)},
    sum_b w_b log p(m_b), underflowed, per non-conjugate group the posterior of its configurations [T, B, S]
    (weighted; for the generalised M-step, learning/densities.py)). With robust, the forward pass runs in log
    space."""
    engine = engine.for_batch(metrics.shape[0])  # the layout for the chunk's size (the outputs do not depend on it)
    spec = engine.spec
    tables = engine.tables(params)
    x = jnp.swapaxes(metrics, 0, 1)
    valid = jnp.arange(x.shape[0])[:, None] < lengths[None, :]
    lab = None if labels is None else jnp.swapaxes(labels, 0, 1)
    if robust:
        log_alphas, logcs, le = messages.forward_log(engine, tables, x, valid, lab, "joint")
        alphas, le, under = engine.to_carry(jnp.exp(log_alphas), lead=1), engine.to_carry(le, lead=1), False
    else:
        alphas, logcs, under, le = messages.forward_linear(engine, tables, x, valid, lab, "joint")
    plan, schedule = engine.forward_plan, engine.forward_schedule
    factors, factors_vjp = jax.vjp(lambda tr: stage_factors(plan, spec, tr, schedule=schedule),
                                   tuple(params.transitions))

    def predict(f, alpha):  # N(z) is held fixed: the counts are those of the pairwise posterior
        return engine.predict(tables._replace(factors=f), alpha)

    feats = group_features(engine, metrics, centres, patterns)
    weighted = tuple(g for g, group in enumerate(spec.observations) if group.kind != "gaussian")
    per_seq, sum_states = engine.per_sequence, engine.sum_states
    ones = jnp.ones(le.shape[1:], le.dtype)  # beta after a sequence's last step

    def posterior(alpha, beta, valid_t):
        """w_b p(z_t | m_1:T) on valid steps, 0 elsewhere; and alpha . beta (1 up to rounding, divided out
        so that rounding cannot accumulate over long sequences)."""
        g = alpha * beta
        z = sum_states(g)
        return g * per_seq(jnp.where(valid_t, weights / jnp.where(z > 0, z, 1.0), 0.0)), z

    def step(carry, xs):
        # Pair (t, t + 1): carry holds beta_t+1 and alpha_t+1.
        beta_next, alpha_next, acc_f, acc_g = carry
        alpha_t, le_next, logc_next, valid_next, *feats_next = xs
        gamma_next, z = posterior(alpha_next, beta_next, valid_next)
        acc_g = jax.tree.map(jnp.add, acc_g, _group_sums(engine, gamma_next, feats_next))
        # r = alpha_t+1 / pred_t; 0 where the filter holds no mass (pred = 0: unreachable or masked states)
        r = jnp.where(alpha_next > 0, jnp.exp(le_next - per_seq(logc_next)), 0.0)
        # padding and zero weights chosen per sequence (messages.where_per_sequence), not over [*carry]
        ct = messages.where_per_sequence(engine, valid_next, r * beta_next, weights / jnp.where(z > 0, z, 1.0),
                                         0.0)
        _, vjp = jax.vjp(predict, factors, alpha_t)
        d_f, d_alpha = vjp(ct)  # d_alpha = w_b beta_t, with alpha_t . beta_t = 1
        keep = valid_next & (weights > 0)
        beta_t = messages.where_per_sequence(engine, keep, d_alpha, 1.0 / jnp.where(keep, weights, 1.0), 1.0)
        return (beta_t, alpha_t, jax.tree.map(jnp.add, acc_f, d_f), acc_g), \
            _config_marginals(engine, gamma_next, weighted)

    zeros_f = jax.tree.map(jnp.zeros_like, factors)
    zeros_g = tuple(jnp.zeros(s.shape, s.dtype) for s in
                    jax.eval_shape(lambda: _group_sums(engine, ones, tuple(f[0] for f in feats))))
    # pair (t, t + 1) read by index: slicing alphas[:-1] and le[1:] would copy two [T, B, K] arrays
    small = (logcs, valid) + tuple(feats)

    def step_at(carry, t):
        return step(carry, (alphas[t], le[t + 1]) + tuple(x[t + 1] for x in small))

    (beta0, alpha0, acc_f, acc_g), later = jax.lax.scan(step_at, (ones, alphas[-1], zeros_f, zeros_g),
                                                        jnp.arange(alphas.shape[0] - 1), reverse=True)
    gamma0, _ = posterior(alpha0, beta0, valid[0])
    config_posteriors = tuple(jnp.concatenate([first[None], rest]) for first, rest in
                              zip(_config_marginals(engine, gamma0, weighted), later, strict=True))
    acc_g = jax.tree.map(jnp.add, acc_g, _group_sums(engine, gamma0, tuple(f[0] for f in feats)))
    (d_trans,) = factors_vjp(acc_f)
    trans_counts = tuple(t * d for t, d in zip(params.transitions, d_trans, strict=True))
    ll = jnp.sum(weights * jnp.sum(logcs, axis=0))
    return (_initial_counts(engine, params, gamma0), trans_counts, _split_groups(engine, acc_g, patterns), ll,
            config_posteriors, under)
