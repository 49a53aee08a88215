"""Model parameters as a pytree: plain arrays in NamedTuples, laid out by the spec.

initial:      joint spec -> ([n_1, ..., n_V],); independent -> ([n_1], ..., [n_V])
transitions:  per variable v, [*parent sizes (in spec order), n_v], each row sums to 1 over the last axis
observations: per group g, Gaussian(mean [*given sizes, d_g], cov) with cov by kind:
              full [*given, d, d], diag [*given, d], tied [d, d], spherical [*given]
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .errors import QSRKError
from .spec import ModelSpec


class Gaussian(NamedTuple):
    """One observation group's parameters: mean [*given, d] and cov (shape by covariance kind)."""

    mean: jnp.ndarray
    cov: jnp.ndarray


class Params(NamedTuple):
    """All parameters of a spec (a pytree): initial tables, one CPT per variable, one Gaussian per group."""

    initial: tuple
    transitions: tuple
    observations: tuple


def transition_shape(spec: ModelSpec, v: int) -> tuple[int, ...]:
    var = spec.variables[v]
    return tuple(len(spec.variable(p).labels) for p in var.parents) + (len(var.labels),)


def initial_shapes(spec: ModelSpec) -> tuple[tuple[int, ...], ...]:
    if spec.initial == "joint":
        return (spec.sizes,)
    return tuple((n,) for n in spec.sizes)


def group_config_shape(spec: ModelSpec, g: int) -> tuple[int, ...]:
    return tuple(len(spec.variable(x).labels) for x in spec.observations[g].given)


def cov_shape(spec: ModelSpec, g: int) -> tuple[int, ...]:
    group = spec.observations[g]
    d, cfg = len(group.metrics), group_config_shape(spec, g)
    return {"full": cfg + (d, d), "diag": cfg + (d,), "tied": (d, d), "spherical": cfg}[group.covariance]


def full_covariance(kind: str, cov: jnp.ndarray, config_shape: tuple[int, ...], d: int) -> jnp.ndarray:
    """Any covariance kind as full matrices [*config_shape, d, d]."""
    if kind == "full":
        return cov
    if kind == "diag":
        return cov[..., :, None] * jnp.eye(d)
    if kind == "tied":
        return jnp.broadcast_to(cov, config_shape + (d, d))
    return cov[..., None, None] * jnp.eye(d)


def transition_zero_masks(spec: ModelSpec) -> tuple[np.ndarray, ...]:
    """Per variable, a {0,1} mask shaped like its CPT: 0 where the spec declares a structural zero."""
    masks = [np.ones(transition_shape(spec, v), dtype=np.float32) for v in range(len(spec.variables))]
    for z in spec.transition_zeros:
        v = spec.index(z.variable)
        var = spec.variables[v]
        index = []
        for p in var.parents:
            labels = spec.variable(p).labels
            index.append(labels.index(z.when[p]) if p in z.when else slice(None))
        index.append(var.labels.index(z.to))
        masks[v][tuple(index)] = 0.0
    for v, m in enumerate(masks):
        if np.any(m.sum(-1) == 0):
            raise QSRKError(f"spec.transition_zeros: every transition of {spec.variables[v].name} is declared "
                            "impossible for some parent assignment")
    return tuple(masks)


def state_zero_mask(spec: ModelSpec) -> np.ndarray:
    """[n_1, ..., n_V] {0,1} mask: 0 for joint states the spec declares impossible."""
    mask = np.ones(spec.sizes, dtype=np.float32)
    for z in spec.state_zeros:
        index = tuple(spec.variables[v].labels.index(z.state[name]) if name in z.state else slice(None)
                      for v, name in enumerate(spec.variable_names))
        mask[index] = 0.0
    if not mask.any():
        raise QSRKError("spec.state_zeros: every joint state is declared impossible")
    return mask


def validate_params(spec: ModelSpec, params: Params, source: str = "params") -> None:
    """Check shapes, finiteness and normalisation of user-provided parameters."""
    def check(arr, shape, where):
        a = np.asarray(arr)
        if a.shape != tuple(shape):
            raise QSRKError(f"{source}.{where}: expected shape {list(shape)}, got {list(a.shape)}")
        if not np.all(np.isfinite(a)):
            raise QSRKError(f"{source}.{where}: contains NaN or inf")
        return a

    if len(params.initial) != len(initial_shapes(spec)):
        raise QSRKError(f"{source}.initial: expected {len(initial_shapes(spec))} arrays, got {len(params.initial)}")
    for i, (a, shape) in enumerate(zip(params.initial, initial_shapes(spec), strict=True)):
        a = check(a, shape, f"initial[{i}]")
        if np.any(a < 0) or abs(a.sum() - 1) > 1e-3:
            raise QSRKError(f"{source}.initial[{i}]: expected a probability table summing to 1, got sum {a.sum()}")
    if len(params.transitions) != len(spec.variables):
        raise QSRKError(f"{source}.transitions: expected {len(spec.variables)} arrays, got {len(params.transitions)}")
    for v, a in enumerate(params.transitions):
        name = spec.variables[v].name
        a = check(a, transition_shape(spec, v), f"transitions[{name}]")
        if np.any(a < 0) or np.max(np.abs(a.sum(-1) - 1)) > 1e-3:
            raise QSRKError(f"{source}.transitions[{name}]: expected rows summing to 1 over the last axis")
    if len(params.observations) != len(spec.observations):
        raise QSRKError(f"{source}.observations: expected {len(spec.observations)} groups, "
                        f"got {len(params.observations)}")
    for g, gp in enumerate(params.observations):
        group = spec.observations[g]
        check(gp.mean, group_config_shape(spec, g) + (len(group.metrics),), f"observations[{group.name}].mean")
        c = check(gp.cov, cov_shape(spec, g), f"observations[{group.name}].cov")
        full = np.asarray(full_covariance(group.covariance, jnp.asarray(c), group_config_shape(spec, g),
                                          len(group.metrics)))
        if np.any(np.linalg.eigvalsh(full.reshape(-1, *full.shape[-2:])) <= 0):
            raise QSRKError(f"{source}.observations[{group.name}].cov: expected positive definite covariances")
