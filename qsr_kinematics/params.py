"""Model parameters as a pytree: plain arrays in NamedTuples, laid out by the spec.

initial:      joint spec -> ([n_1, ..., n_V],); independent -> ([n_1], ..., [n_V])
transitions:  per variable v, [*parent sizes (in spec order), n_v], each row sums to 1 over the last axis
observations: per group g, by the group's kind (cov by covariance kind: full [*c, d, d], diag [*c, d],
              tied [d, d], spherical [*c], with c the configuration shape):
              gaussian   Gaussian(mean [*given, d], cov)                       c = given sizes
              student_t  StudentT(mean [*given, d], cov, dof [*given])
              mixture    Mixture(weights [*given, K], mean [*given, K, d], cov)  c = given sizes + (K,)
              threshold  Threshold(boundaries [n_b], sigma [], tails [2], outlier_weight [], outlier_scale [])
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .errors import QSRKError
from .spec import ModelSpec, initial_zero_masks, state_zero_mask, transition_zero_masks

__all__ = ["Gaussian", "Mixture", "Params", "StudentT", "Threshold", "cov_shape", "group_shapes", "full_covariance", "group_config_shape", "initial_shapes",
           "initial_zero_masks", "state_zero_mask", "transition_shape", "transition_zero_masks", "validate_params"]


class Gaussian(NamedTuple):
    """One observation group's parameters: mean [*given, d] and cov (shape by covariance kind)."""

    mean: jnp.ndarray
    cov: jnp.ndarray


class StudentT(NamedTuple):
    """A multivariate Student-t per configuration: location mean [*given, d], scale matrix cov (by covariance
    kind), degrees of freedom dof [*given] (> 0)."""

    mean: jnp.ndarray
    cov: jnp.ndarray
    dof: jnp.ndarray


class Mixture(NamedTuple):
    """A K-component Gaussian mixture per configuration: weights [*given, K] (rows sum to 1), component means
    [*given, K, d] and covariances (by covariance kind, configurations [*given, K])."""

    weights: jnp.ndarray
    mean: jnp.ndarray
    cov: jnp.ndarray


class Threshold(NamedTuple):
    """The noisy-threshold density of one metric given a variable (inference/kinds.py): the intervals'
    boundaries [n_b] (increasing), the metric's noise sigma [] (> 0) and the mean excess beyond the outer
    boundaries of the noise-free metric on the two open intervals, tails [2] = (below b_1, above b_n), > 0.
    With outliers (the group's `outliers`): a share outlier_weight [] in [0, 1) of the steps has noise
    outlier_scale [] >= 1 times wider (0 and 1, unused, without)."""

    boundaries: jnp.ndarray
    sigma: jnp.ndarray
    tails: jnp.ndarray
    outlier_weight: jnp.ndarray = np.float32(0.0)
    outlier_scale: jnp.ndarray = np.float32(1.0)


GROUP_TYPES = {"gaussian": Gaussian, "student_t": StudentT, "mixture": Mixture, "threshold": Threshold}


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


def component_shape(spec: ModelSpec, g: int) -> tuple[int, ...]:
    """The shape of a group's Gaussian components: its configurations, and K for a mixture."""
    group = spec.observations[g]
    cfg = group_config_shape(spec, g)
    return cfg + (group.components,) if group.kind == "mixture" else cfg


def cov_shape(spec: ModelSpec, g: int) -> tuple[int, ...]:
    group = spec.observations[g]
    d, cfg = len(group.metrics), component_shape(spec, g)
    return {"full": cfg + (d, d), "diag": cfg + (d,), "tied": (d, d), "spherical": cfg}[group.covariance]


def group_shapes(spec: ModelSpec, g: int) -> dict[str, tuple[int, ...]]:
    """The shape of each array of group g's parameters, by field name of its kind's NamedTuple."""
    group = spec.observations[g]
    d, cfg = len(group.metrics), group_config_shape(spec, g)
    if group.kind == "threshold":
        return {"boundaries": (len(group.rule.boundaries),), "sigma": (), "tails": (2,), "outlier_weight": (),
                "outlier_scale": ()}
    shapes = {"mean": component_shape(spec, g) + (d,), "cov": cov_shape(spec, g)}
    if group.kind == "student_t":
        shapes["dof"] = cfg
    if group.kind == "mixture":
        shapes = {"weights": cfg + (group.components,), **shapes}
    return shapes


def full_covariance(kind: str, cov: jnp.ndarray, config_shape: tuple[int, ...], d: int) -> jnp.ndarray:
    """Any covariance kind as full matrices [*config_shape, d, d]."""
    if kind == "full":
        return cov
    eye = jnp.eye(d, dtype=jnp.result_type(cov))  # the covariances' dtype (jnp.eye's default is float64 under x64)
    if kind == "diag":
        return cov[..., :, None] * eye
    if kind == "tied":
        return jnp.broadcast_to(cov, config_shape + (d, d))
    return cov[..., None, None] * eye


def _labels(spec: ModelSpec, names, index) -> str:
    return ", ".join(f"{n}={spec.variable(n).labels[int(i)]}" for n, i in zip(names, index, strict=True))


def check_param_shapes(spec: ModelSpec, params: Params, source: str = "params") -> None:
    """Check the structure and shapes of params against the spec (the first part of validate_params): the
    number of tables and groups, each group's kind, each array's shape. Shapes are static, so this runs under
    jit / vmap / grad too (the public inference functions call it); QSRKError names the array, the expected
    and the actual value."""
    def shape_of(arr, shape, where):
        actual = tuple(jnp.shape(arr))
        if actual != tuple(shape):
            raise QSRKError(f"{source}.{where}: expected shape {list(shape)}, got {list(actual)}")
        dtype = jnp.result_type(arr)  # static under jit; integers or float16 broke the scans' carries
        if dtype not in (jnp.float32, jnp.float64):
            raise QSRKError(f"{source}.{where}: expected float32 (or float64) values, got {dtype}")

    if not isinstance(params, Params):
        raise QSRKError(f"{source}: expected Params(initial, transitions, observations), got {type(params).__name__}")
    shapes = initial_shapes(spec)
    if len(params.initial) != len(shapes):
        raise QSRKError(f"{source}.initial: expected {len(shapes)} arrays, got {len(params.initial)}")
    for i, (a, shape) in enumerate(zip(params.initial, shapes, strict=True)):
        shape_of(a, shape, f"initial[{i}]")
    if len(params.transitions) != len(spec.variables):
        raise QSRKError(f"{source}.transitions: expected {len(spec.variables)} arrays, got {len(params.transitions)}")
    for v, a in enumerate(params.transitions):
        shape_of(a, transition_shape(spec, v), f"transitions[{spec.variables[v].name}]")
    if len(params.observations) != len(spec.observations):
        raise QSRKError(f"{source}.observations: expected {len(spec.observations)} groups, "
                        f"got {len(params.observations)}")
    for g, gp in enumerate(params.observations):
        group = spec.observations[g]
        where = f"observations[{group.name}]"
        kind_type = GROUP_TYPES[group.kind]
        if not isinstance(gp, tuple) or len(gp) != len(kind_type._fields):
            raise QSRKError(f"{source}.{where}: expected {kind_type.__name__}({', '.join(kind_type._fields)}) for a "
                            f"{group.kind} group, got {type(gp).__name__}")
        for (name, shape), a in zip(group_shapes(spec, g).items(), gp, strict=True):
            shape_of(a, shape, f"{where}.{name}")


def validate_params(spec: ModelSpec, params: Params, source: str = "params") -> None:
    """Check parameters against the spec; QSRKError names the array, the expected and the actual value.

    Checks: structure and shapes (check_param_shapes), finiteness, probability tables (rows summing to 1
    within 1e-3), exactly 0 on every declared transition zero and on the initial states the state zeros
    forbid, positive definite covariances.

    Declared zeros must be exactly 0 (not renormalised away): the engine uses the tables as given, so any mass
    there makes a declared-impossible transition or start possible. Every table this package writes
    (random_params, counting, EM, gradient, NUTS) has exact zeros there.
    """
    check_param_shapes(spec, params, source)

    def check(arr, where):
        a = np.asarray(arr)
        if not np.all(np.isfinite(a)):
            raise QSRKError(f"{source}.{where}: contains NaN or inf")
        return a

    for i, (a, mask) in enumerate(zip(params.initial, initial_zero_masks(spec), strict=True)):
        a = check(a, f"initial[{i}]")
        if np.any(a < 0) or abs(a.sum() - 1) > 1e-3:
            raise QSRKError(f"{source}.initial[{i}]: expected a probability table summing to 1, got sum {a.sum()}")
        bad = np.argwhere((a != 0) & (mask == 0))
        if len(bad):
            names = spec.variable_names if spec.initial == "joint" else (spec.variable_names[i],)
            raise QSRKError(f"{source}.initial[{i}]: p({_labels(spec, names, bad[0])}) = {a[tuple(bad[0])]:.6g} at "
                            "a state the spec's state_zeros forbid; expected exactly 0")
    for v, (a, mask) in enumerate(zip(params.transitions, transition_zero_masks(spec), strict=True)):
        var = spec.variables[v]
        a = check(a, f"transitions[{var.name}]")
        if np.any(a < 0) or np.max(np.abs(a.sum(-1) - 1)) > 1e-3:
            raise QSRKError(f"{source}.transitions[{var.name}]: expected rows summing to 1 over the last axis, got "
                            f"row sums in [{a.sum(-1).min():.6g}, {a.sum(-1).max():.6g}]")
        bad = np.argwhere((a != 0) & (mask == 0))
        if len(bad):
            *row, value = (int(i) for i in bad[0])
            given = f" | {_labels(spec, var.parents, row)}" if var.parents else ""
            raise QSRKError(f"{source}.transitions[{var.name}]: P({var.name}' = {var.labels[value]}{given}) = "
                            f"{a[tuple(bad[0])]:.6g} on a declared transition zero; expected exactly 0")
    for g, gp in enumerate(params.observations):
        group = spec.observations[g]
        where = f"observations[{group.name}]"
        arrays = {name: check(a, f"{where}.{name}") for name, a in zip(group_shapes(spec, g), gp, strict=True)}
        if "cov" in arrays:
            full = np.asarray(full_covariance(group.covariance, jnp.asarray(arrays["cov"]), component_shape(spec, g),
                                              len(group.metrics)))
            if np.any(np.linalg.eigvalsh(full.reshape(-1, *full.shape[-2:])) <= 0):
                raise QSRKError(f"{source}.{where}.cov: expected positive definite covariances")
        if group.kind == "student_t":
            dof = arrays["dof"]
            if np.any(dof <= 0):
                raise QSRKError(f"{source}.{where}.dof: expected degrees of freedom > 0, got min {dof.min():.6g}")
            if group.dof is not None and np.any(np.abs(dof - group.dof) > 1e-6 * group.dof):
                raise QSRKError(f"{source}.{where}.dof: the spec fixes dof = {group.dof}, got {np.unique(dof)[:5]}")
        if group.kind == "mixture":
            w = arrays["weights"]
            if np.any(w < 0) or np.max(np.abs(w.sum(-1) - 1)) > 1e-3:
                raise QSRKError(f"{source}.{where}.weights: expected rows of non-negative weights summing to 1, "
                                f"got row sums in [{w.sum(-1).min():.6g}, {w.sum(-1).max():.6g}]")
        if group.kind == "threshold":
            b, sigma, tails = arrays["boundaries"], arrays["sigma"], arrays["tails"]
            if np.any(np.diff(b) <= 0):
                raise QSRKError(f"{source}.{where}.boundaries: expected strictly increasing values, got {list(b)}")
            if not group.fit_boundaries and np.any(np.abs(b - np.asarray(group.rule.boundaries)) >
                                                   1e-5 * (1 + np.abs(b))):
                raise QSRKError(f"{source}.{where}.boundaries: the spec fixes them at {list(group.rule.boundaries)}"
                                f" (fit_boundaries false), got {list(b)}")
            if not sigma > 0 or np.any(tails <= 0):
                raise QSRKError(f"{source}.{where}: expected sigma > 0 and tails > 0, got sigma {float(sigma):.6g}, "
                                f"tails {list(tails)}")
            w, r = float(arrays["outlier_weight"]), float(arrays["outlier_scale"])
            if not (0.0 <= w < 1.0 and r >= 1.0) or (not group.outliers and w != 0.0):
                raise QSRKError(f"{source}.{where}: expected outlier_weight in [0, 1) (0 when the spec's outliers "
                                f"is false, here {str(group.outliers).lower()}) and outlier_scale >= 1, got "
                                f"{w:.6g} and {r:.6g}")
