"""The one entry point for learning: fit(spec, data, method=...) -> Model (with history=True: (Model, history)).

methods: "supervised" (Dirichlet-smoothed counting, learning.fit_supervised), "em" (MAP-EM, semi-supervised
whenever some label columns are present), "gradient" (optax on the marginal or conditional log-likelihood),
"bayes" (NUTS over the CPTs with the engine's marginal likelihood; small data only).
init: "thresholds" (fit_supervised on the labels of the spec's baseline rules, baseline.baseline_labels: for
the presets QDC from m2, QTC from the rates with a dead zone fitted to them, RCC-5 from m1, m2 and the rates
with PP or PPi decided once per containment episode; a variable without a rule, or whose rule reads a column
the spec does not observe, starts from k-means as below), "kmeans" (fit_supervised on per-variable k-means
clusters of the metrics its observation groups depend on, learning.kmeans; no rules needed), "labels"
(fit_supervised on the data's own labels; with partial labels, on the labelled steps alone), "random"
(random_params), or a Params; or a sequence of these, one start each. With "thresholds" and "kmeans", true
labels override the pseudo-labels where present. A fit runs max(restarts, number of inits) starts: the inits
given, then random_params(seed + r) for each further restart r; the fit with the best log-posterior
(objective) is kept. The default (init=None): "thresholds", and with semi-supervised data (in the first
chunk every variable labelled on some step, some step labelled in none: `default_init`) ["thresholds",
"labels"], both informed starts: either alone ended in a local optimum on some sampled truths
(docs/learning.md, "Starts").

Units: every method fits standardised metrics, z = (x - loc) / scale per column (learning.standardise: median
and robust scale of the observed values), and the fitted params are moved back, so the Model, its means and
covariances are in the user's units and the same table in other units gives the same labels; loc and scale are
kept in model.info["metric_scaling"]. So the supervised covariance floor, the priors' scales and the random
starts are relative to each column's scale. A full or tied group whose metrics are (nearly) linearly dependent is
refused before any estimator runs (standardise.check_metric_rank). The log-posteriors in the history and info
are those of the standardised metrics (they differ from the user units' by sum log scale per observed value).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import pandas as pd

from ..baseline import baseline_labels
from ..errors import QSRKError
from ..inference import check_inputs, engine_for
from ..model_io import Model, validate_model
from ..params import Params, cov_shape, full_covariance, group_config_shape, validate_params
from ..sampling import random_params
from ..spec import ModelSpec
from ..tracks import TrackBatch, check_observed_columns, tracks_to_batch
from .em import RESCALE_ADVICE, Chunk, EMOptions, array_source, fit_em, prepare_source
from .kmeans import kmeans_pseudo_labels
from .priors import PriorOptions
from .standardise import (
    RANK_TOLERANCE,
    ColumnScaling,
    check_metric_rank,
    column_scaling,
    metric_dependence,
    observation_mean_std,
    params_to_standard,
    params_to_user,
    spec_to_standard,
    standardise_metrics,
    standardised_source,
)
from .supervised import SupervisedOptions, fit_supervised

METHODS = ("supervised", "em", "gradient", "bayes")
INITS = ("thresholds", "kmeans", "labels", "random")


LARGE_TABLE_ROWS = 1_000_000  # a Parquet table read whole instead of streamed is worth a warning above this


def _parquet_rows(path) -> int:
    import pyarrow.parquet as pq

    return pq.ParquetFile(path).metadata.num_rows


def as_source(spec: ModelSpec, data, batch_size: int = 256, source_name: str = "tracks", stream: bool = True):
    """(source, in-memory batch or None). data: a track DataFrame, a TrackBatch, a Chunk / (metrics,
    lengths, labels) tuple, or a path to a Parquet file (streamed in chunks of batch_size tracks when
    `stream`, else read whole like a .csv: supervised counting holds the whole table anyway, and a table
    read whole need not keep each track's rows together)."""
    if isinstance(data, str | os.PathLike):
        p = Path(data)
        if stream and p.suffix.lower() in (".parquet", ".pq") and p.is_file():
            from .streaming import tracks_contiguous

            stream = tracks_contiguous(p)  # a table written frame by frame is read whole, like a .csv
            if not stream and _parquet_rows(p) > LARGE_TABLE_ROWS:
                warnings.warn(f"{p}: each track's rows are not one run, so the table is read whole instead of "
                              "streamed by tracks; sort it by (sequence, subject, object, t) to fit it in "
                              "bounded memory", stacklevel=2)
        if not stream or p.suffix.lower() not in (".parquet", ".pq"):
            from ..tracks import read_tracks

            data = read_tracks(p)
        else:
            from .streaming import parquet_source

            return parquet_source(spec, p, batch_size), None
    if isinstance(data, pd.DataFrame):
        check_observed_columns(spec, data.columns, source_name)
        data = tracks_to_batch(data, spec.metric_columns, spec.label_sets, source_name)
    if isinstance(data, TrackBatch):
        present = _labels_present(data.labels)
        chunk = Chunk(data.metrics, data.lengths, data.labels if present else None)
    elif isinstance(data, Chunk | tuple):
        chunk = Chunk(*data)
    else:
        raise QSRKError(f"data: expected a track table, a TrackBatch, (metrics, lengths, labels) or a Parquet "
                        f"path, got {type(data).__name__}")
    shape = np.shape(chunk.metrics)
    if len(shape) != 3 or shape[-1] != len(spec.metric_columns):
        raise QSRKError(f"metrics: expected [sequences, steps, {len(spec.metric_columns)}] (one column per spec metric "
                        f"{list(spec.metric_columns)}), got shape {list(shape)}")
    if chunk.labels is not None and np.asarray(chunk.labels).shape[-1] != len(spec.variables):
        raise QSRKError(f"labels: expected one column per variable ({len(spec.variables)}), got "
                        f"{np.asarray(chunk.labels).shape[-1]}")
    if not isinstance(data, TrackBatch):  # a user's arrays: the inference calls' checks, before any fitting
        # (lengths past T, inf metrics and labels out of range reached the supervised counts unchecked: an
        # IndexError, or "column is all NaN" for a column of inf)
        check_inputs(engine_for(spec), chunk.metrics, chunk.lengths, chunk.labels)
    return array_source(chunk.metrics, chunk.lengths, chunk.labels, batch_size), chunk


def _labels_present(labels) -> bool:
    return labels is not None and labels.size > 0 and bool((np.asarray(labels) >= 0).any())


def _first_chunk(source: Callable[[], Iterable[Chunk]]) -> Chunk:
    for chunk in source():
        return chunk
    raise QSRKError("data: no sequences")


def threshold_pseudo_labels(spec: ModelSpec, metrics: np.ndarray, seed: int = 0) -> np.ndarray:
    """labels [B, T, V] int32 (-1: unknown) from metrics [B, T, M] (spec.metric_columns): each variable's
    baseline rule (baseline.baseline_labels) where it reads only observed metrics, k-means labels
    (learning.kmeans, seeded) for the other variables."""
    from ..baseline import effective_baseline

    observed = set(spec.metric_columns)
    rules = {v.name: effective_baseline(spec, v) for v in spec.variables}
    ruled = [n for n, r in rules.items() if r is not None and set(r.columns) <= observed]
    out = kmeans_pseudo_labels(spec, metrics, [v.name for v in spec.variables if v.name not in ruled], seed)
    b, t_len = out.shape[:2]
    for name, lab in baseline_labels(spec, metrics, ruled).items():
        v = spec.index(name)
        lookup = {s: i for i, s in enumerate(spec.variables[v].labels)}
        out[..., v] = np.array([lookup.get(s, -1) for s in lab.reshape(-1)], np.int32).reshape(b, t_len)
    return out


def initial_params(spec: ModelSpec, chunk: Chunk, init, seed: int = 0, scaling: ColumnScaling | None = None
                   ) -> Params:
    """The starting point of a fit from the first chunk of data, in user or standardised units.

    chunk.metrics are in the user's units (see the module docstring for `init`). With `scaling` the start is in standardised units (what the estimators run on): a given Params
    is moved there, "thresholds" rules still read the user's units, the counting fit reads standardised
    metrics, and "random" draws random_params directly in standardised units (of the standardised spec,
    standardise.spec_to_standard, whose threshold boundaries are standardised too)."""
    fit_spec = spec if scaling is None else spec_to_standard(spec, scaling)
    if isinstance(init, Params):
        validate_params(spec, init, "init")
        return init if scaling is None else params_to_standard(spec, init, scaling)
    if init not in INITS:
        raise QSRKError(f"init: expected one of {list(INITS)} or Params, got {init!r}")
    if init == "random":
        return random_params(fit_spec, seed)
    metrics = chunk.metrics if scaling is None else standardise_metrics(scaling, chunk.metrics)
    if init == "labels":
        if not _labels_present(chunk.labels):
            raise QSRKError("init: 'labels' needs label columns in the data "
                            f"(expected {[v.label_column for v in spec.variables]})")
        labels = chunk.labels
    else:
        # rules read the user's units; k-means depends on the scale, so it clusters the standardised metrics
        labels = (threshold_pseudo_labels(spec, chunk.metrics, seed) if init == "thresholds"
                  else kmeans_pseudo_labels(spec, metrics, seed=seed))
        if _labels_present(chunk.labels):  # true labels, where present, override the pseudo-labels
            labels = np.where(chunk.labels >= 0, chunk.labels, labels)
    try:
        params, _ = fit_supervised(fit_spec, labels, metrics, chunk.lengths, as_start=True)
    except QSRKError as exc:
        raise QSRKError(f"init {init!r}: {exc}") from exc
    return params


def default_init(chunk: Chunk):
    """init=None's starts for data whose first chunk is `chunk`: ["thresholds", "labels"] where the data are
    semi-supervised (every variable labelled on some step, and some step with no label at all: the labelled
    steps alone are the second start), else "thresholds" (no labels, a variable never labelled, or every
    step labelled in some variable, such as QTC unlabelled on a recording's first frame only)."""
    if chunk.labels is None or np.size(chunk.labels) == 0:
        return "thresholds"
    labels = np.asarray(chunk.labels)
    valid = np.arange(labels.shape[1])[None, :] < np.asarray(chunk.lengths)[:, None]
    steps = labels[valid] >= 0  # [steps, V]
    semi = steps.any(0).all() and not steps.any(-1).all()
    return ["thresholds", "labels"] if semi else "thresholds"


def start_list(init, restarts: int) -> list:
    """The start of each run of a fit: init (one of INITS or a Params, or a non-empty sequence of them), then
    "random" up to `restarts` runs in all."""
    # Params is a NamedTuple: one start, not a sequence of them
    inits = list(init) if isinstance(init, list | tuple) and not isinstance(init, Params) else [init]
    if not inits:
        raise QSRKError(f"init: expected one of {list(INITS)}, a Params, or a non-empty list of them, got []")
    for i in inits:
        if not isinstance(i, Params) and i not in INITS:
            raise QSRKError(f"init: expected one of {list(INITS)} or Params (or a list of them), got {i!r}")
    return inits + ["random"] * max(0, restarts - len(inits))


def _fit(spec: ModelSpec, data, method: str = "supervised", init=None, restarts: int = 1,
              max_iters: int = 100, tol: float = 1e-5, seed: int = 0, progress: bool = True,
              prior: PriorOptions | None = None, batch_size: int = 256, shard: bool = True,
              objective: str = "generative", learning_rate: float = 0.05, supervised: SupervisedOptions | None = None,
              bayes_samples: int = 200, bayes_warmup: int = 200, source_name: str = "tracks"):
    """Fit `spec` to data; returns (Model, history). See `fit` and the module docstring.

    history: {"method", "restarts": [per-restart history], "best_restart", ...the best restart's entries}.
    """
    if method not in METHODS:
        raise QSRKError(f"method: expected one of {list(METHODS)}, got {method!r}")
    if restarts < 1:
        raise QSRKError(f"restarts: expected >= 1, got {restarts}")
    if init is not None:
        start_list(init, restarts)  # a bad init is refused before any data are read
    if isinstance(batch_size, bool) or not isinstance(batch_size, int | np.integer) or batch_size < 1:
        raise QSRKError(f"batch_size: expected an integer >= 1, got {batch_size!r}")  # before any chunk is cut
    prior = prior or PriorOptions()
    raw_source, chunk = as_source(spec, data, batch_size, source_name, stream=method != "supervised")
    if method == "supervised":
        if chunk is None:
            chunk = _concat_chunks(raw_source)
        if not _labels_present(chunk.labels):
            raise QSRKError(f"{source_name}: supervised fitting needs label columns "
                            f"{[v.label_column for v in spec.variables]}")
        unlabelled = [f"{v.name} ({v.label_column!r})" for i, v in enumerate(spec.variables)
                      if not (chunk.labels[..., i] >= 0).any()]
        if unlabelled:  # its CPTs would be the prior alone, and every group given it has no complete rows
            raise QSRKError(f"{source_name}: supervised fitting needs labels of every variable; no row labels "
                            f"{', '.join(unlabelled)} (the column is missing or empty); fit with --method em "
                            "to treat it as hidden")
    # the estimators run on standardised metrics; the params come back to the user's units at the end
    scaling = column_scaling(spec, raw_source, source_name)
    check_metric_rank(spec, raw_source, scaling, source_name)
    source = standardised_source(raw_source, scaling)
    user_spec, spec = spec, spec_to_standard(spec, scaling)  # the estimators see standardised thresholds too
    if method == "supervised":
        params, info = fit_supervised(spec, chunk.labels, standardise_metrics(scaling, chunk.metrics),
                                      chunk.lengths, supervised)
        hist = {"method": "supervised", "sequences": int(len(chunk.lengths)), "steps": int(chunk.lengths.sum())}
        info = _info(spec, "supervised", hist, info["transition_counts"], info["group_counts"], scaling)
        return check_fitted(user_spec, params_to_user(spec, params, scaling, user_spec), info, source_name), hist
    prepared = prepare_source(spec, source, source_name)
    first = _first_chunk(raw_source)
    inits = start_list(default_init(first) if init is None else init, restarts)
    runs = []
    for r, start_init in enumerate(inits):
        start = initial_params(user_spec, first, start_init, seed + r, scaling)
        desc = f"{method} {r + 1}/{len(inits)}" if len(inits) > 1 else method
        if method == "em":
            params, hist = fit_em(spec, source, start, EMOptions(max_iters, tol, batch_size, prior, shard,
                                                                  progress), prepared, desc)
            score = hist["log_posterior"][-1]
        elif method == "gradient":
            from .gradient import GradientOptions, fit_gradient

            params, hist = fit_gradient(spec, source, start, GradientOptions(
                max_iters=max_iters, tol=tol, learning_rate=learning_rate, objective=objective, prior=prior,
                progress=progress), prepared, desc)
            score = hist["best_objective"]
        else:
            from .bayes import BayesOptions, fit_bayes

            if chunk is None:
                chunk = _concat_chunks(raw_source)
            standard_chunk = chunk._replace(metrics=standardise_metrics(scaling, chunk.metrics))
            params, hist = fit_bayes(spec, standard_chunk, start, BayesOptions(
                num_samples=bayes_samples, num_warmup=bayes_warmup, seed=seed + r, prior=prior, progress=progress,
                em_iters=max_iters, tol=tol), prepared)
            score = hist["log_posterior"][-1]
        runs.append((score, params, hist))
    scores = np.array([s for s, _, _ in runs], dtype=float)
    if not np.isfinite(scores).any():
        raise QSRKError(f"{source_name}: {method} fit failed: the objective is {scores.max()} for every start; "
                        f"{RESCALE_ADVICE}")
    best = int(np.nanargmax(np.where(np.isfinite(scores), scores, -np.inf)))
    _, params, hist = runs[best]
    history = dict(hist)
    history.update({"method": method, "best_restart": best, "restarts": [h for _, _, h in runs]})
    if method == "bayes":
        history.update({"num_samples": bayes_samples, "num_warmup": bayes_warmup})
    stats = _expected_counts(spec, params, source, prepared, shard)
    history.setdefault("sequences", stats.sequences)  # gradient and bayes histories may not count them
    history.setdefault("steps", stats.steps)
    info = _info(spec, method, history, stats.transitions, _group_counts(stats), scaling)
    return check_fitted(user_spec, params_to_user(spec, params, scaling, user_spec), info, source_name), history


ITERATIVE_OPTIONS = ("init", "restarts", "max_iters", "tol", "seed", "progress", "prior", "batch_size", "shard",
                     "objective", "learning_rate", "bayes_samples", "bayes_warmup")


def fit(spec: ModelSpec, data, method: str = "supervised", *, supervised: SupervisedOptions | None = None,
        source: str = "tracks", history: bool = False, **options):
    """Fit `spec` to a track table (a DataFrame, a .csv/.parquet path, streamed for em/gradient, or a Chunk).

    method "supervised" (default; every variable needs its label column): Dirichlet-smoothed counting with
    `supervised` settings. "em", "gradient", "bayes" take `options` (init, restarts, max_iters, tol, seed,
    progress, prior, batch_size, shard, objective, learning_rate, bayes_samples, bayes_warmup; see the module
    docstring); label columns present on some rows clamp those steps. Returns the Model, or (Model, history)
    with history=True. The model is checked as `load_model` checks a file, so a fit never returns a model that
    another command would refuse; it fails and says why instead.
    """
    unknown = sorted(set(options) - set(ITERATIVE_OPTIONS))
    if unknown:
        raise QSRKError(f"fit: unknown option(s) {unknown}; expected some of {list(ITERATIVE_OPTIONS)}")
    if method == "supervised" and options:
        raise QSRKError(f"fit: options {sorted(options)} apply to em/gradient/bayes, not supervised fitting")
    if method == "supervised" and isinstance(data, pd.DataFrame):
        missing = [v.name for v in spec.variables if not v.label_column or v.label_column not in data.columns]
        if missing:
            raise QSRKError(f"{source}: supervised fitting needs a label column for variables {missing} "
                            f"(expected columns {[v.label_column for v in spec.variables]})")
    model, hist = _fit(spec, data, method=method, supervised=supervised, source_name=source, **options)
    return (model, hist) if history else model


def check_fitted(spec: ModelSpec, params: Params, info: dict, source: str = "tracks") -> Model:
    """The fitted Model when load_model would accept it as a file (Model's own checks, then
    model_io.validate_model); otherwise QSRKError saying why the fit gives an unusable model and what to
    change in the data or the spec."""
    try:
        model = Model(spec, params, info)
        validate_model(model, source="model")
    except QSRKError as exc:
        raise QSRKError(f"{source}: the fit gives a model that cannot be used ({exc}){_dependence(spec, params)}; "
                        f"{RESCALE_ADVICE}") from None
    return model


def _dependence(spec: ModelSpec, params: Params) -> str:
    """'; in group g the metrics are (nearly) linearly dependent (m3 - m4 - m5 ~ 0) ...' for the first group with
    a fitted covariance that is (nearly) singular (standardise.metric_dependence, the formatting the pre-fit
    rank check uses), or '' (the cause is elsewhere, e.g. an overflow)."""
    for g, group in enumerate(spec.observations):
        gp = params.observations[g]
        cov = np.asarray(getattr(gp, "cov", np.zeros(0)), np.float64)
        if cov.shape != cov_shape(spec, g) or not np.all(np.isfinite(cov)):
            continue
        d = len(group.metrics)
        full = np.asarray(full_covariance(group.covariance, cov, group_config_shape(spec, g), d)).reshape(-1, d, d)
        means = np.broadcast_to(np.asarray(gp.mean, np.float64).reshape(-1, d), (len(full), d))
        found = [metric_dependence(group.metrics, c, m) for c, m in zip(full, means, strict=True)]
        smallest, text = min(found, key=lambda f: f[0])
        if smallest >= RANK_TOLERANCE and np.all(np.linalg.eigvalsh(full) > 0):
            continue
        return f"; in group {group.name!r} the metrics are (nearly) linearly dependent ({text}) or some have next " \
               "to no spread"
    return ""


def _concat_chunks(source) -> Chunk:
    chunks = list(source())
    t_max = max(c.metrics.shape[1] for c in chunks)

    def pad(a, fill):
        return np.pad(a, [(0, 0), (0, t_max - a.shape[1])] + [(0, 0)] * (a.ndim - 2), constant_values=fill)

    metrics = np.concatenate([pad(c.metrics, np.nan) for c in chunks])
    lengths = np.concatenate([c.lengths for c in chunks])
    if all(c.labels is None for c in chunks):
        return Chunk(metrics, lengths, None)
    nvar = next(c.labels.shape[-1] for c in chunks if c.labels is not None)
    labels = np.concatenate([pad(c.labels if c.labels is not None else
                                 np.full(c.metrics.shape[:2] + (nvar,), -1, np.int32), -1) for c in chunks])
    return Chunk(metrics, lengths, labels)


def _expected_counts(spec, params, source, prepared, shard):
    """The E-step statistics under the fitted model: expected transition counts per variable, per-group
    responsibilities (_group_counts), and how many sequences and steps the data has."""
    from .em import estep

    return estep(spec, params, source, prepared.centres, shard)


def _per_config(spec: ModelSpec, g: int, counts) -> list[float]:
    """Group g's (expected) samples per configuration [prod(given sizes)] as a JSON list."""
    flat = np.asarray(counts, np.float64).reshape(-1)
    return np.broadcast_to(flat, (int(np.prod(group_config_shape(spec, g))),)).round(6).tolist()


def _group_counts(stats) -> list:
    """Per group, the expected samples per configuration (Gaussian: from the pattern sums; other kinds: the
    posterior weights of their rows)."""
    rows = stats.rows or (None,) * len(stats.groups)
    return [r[1].sum(0) if r is not None else sum(n for n, _, _ in per.values()) if per else np.zeros(1)
            for per, r in zip(stats.groups, rows, strict=True)]


def _info(spec, method, hist, trans_counts, group_counts, scaling: ColumnScaling) -> dict:
    """model.info: sample counts (group_config_counts: per group the (expected) samples of each configuration,
    flattened in row-major order of its given variables), the fit's figures, and the metric_scaling."""
    info = {"method": method, "sequences": int(hist.get("sequences", 0)), "steps": int(hist.get("steps", 0)),
            "transition_counts": {spec.variables[v].name: float(np.sum(c)) for v, c in enumerate(trans_counts)},
            "group_counts": {g.name: float(np.sum(c)) for g, c in zip(spec.observations, group_counts,
                                                                       strict=True)},
            "group_config_counts": {g.name: _per_config(spec, i, c)
                                    for i, (g, c) in enumerate(zip(spec.observations, group_counts, strict=True))},
            "metric_scaling": scaling.to_info()}
    for key in ("iterations", "converged", "best_restart", "num_samples", "num_warmup"):
        if key in hist:
            info[key] = hist[key]
    for key in ("log_posterior", "objective"):
        if hist.get(key):
            info[f"final_{key}"] = float(hist[key][-1])
    return info


def describe_model(model: Model, top: int = 5, all_configurations: bool = False) -> str:
    """A text summary: spec, fit information, each group's means and sds, each variable's top transitions.

    Fit information: sample counts and the metric scaling. Per observation group, each configuration's mean and
    standard deviation of every metric in the user's units (the `top` configurations with the most (expected)
    samples, or all of them). Per variable the `top` most likely changes P(v' = b | parents), i.e. entries where
    v' differs from v's own previous value (all entries if v is not its own parent). A ModelSet: a line for
    the set, then each member's summary under its value."""
    from ..model_set import ModelSet, describe_set

    if isinstance(model, ModelSet):
        return describe_set(model, lambda member: describe_model(member, top, all_configurations))
    spec, params, info = model.spec, model.params, model.info
    lines = [f"model {spec.name}: {spec.num_states} joint states, initial {spec.initial}"]
    for v in spec.variables:
        lines.append(f"  variable {v.name} ({len(v.labels)} labels, column {v.label_column}) | parents "
                     f"{', '.join(v.parents) or '-'}")
    for g in spec.observations:
        what = {"gaussian": g.covariance, "threshold": "noisy threshold"}.get(g.kind, f"{g.kind}, {g.covariance}")
        lines.append(f"  group {g.name}: {', '.join(g.metrics)} | {', '.join(g.given) or '-'} ({what})")
    if info:
        lines.append(f"fit: method {info.get('method', '?')}, {info.get('sequences', '?')} tracks, "
                     f"{info.get('steps', '?')} steps" + (f", {info['iterations']} iterations"
                                                          if "iterations" in info else ""))
        for name, n in info.get("transition_counts", {}).items():
            lines.append(f"  transitions of {name}: {n:.1f} (expected) samples")
        for name, n in info.get("group_counts", {}).items():
            lines.append(f"  observations of {name}: {n:.1f} (expected) samples")
        scaling = info.get("metric_scaling")
        if isinstance(scaling, dict) and scaling:
            lines.append("  fitted in standardised units (x - loc) / scale: " + ", ".join(
                f"{c} loc {s.get('loc', float('nan')):.6g} scale {s.get('scale', float('nan')):.6g}"
                for c, s in scaling.items() if isinstance(s, dict)))
    for g in range(len(spec.observations)):
        lines.extend(_describe_group(spec, g, params.observations[g], info, top, all_configurations))
    for vi, var in enumerate(spec.variables):
        table = np.asarray(params.transitions[vi], np.float64)
        parents = list(var.parents)
        entries = []
        for idx in np.ndindex(*table.shape):
            cfg, nxt = idx[:-1], idx[-1]
            if var.name in parents and cfg[parents.index(var.name)] == nxt:
                continue
            entries.append((table[idx], cfg, nxt))
        entries.sort(key=lambda e: -e[0])
        lines.append(f"top transitions of {var.name}:")
        for p, cfg, nxt in entries[:top]:
            cond = ", ".join(f'{u} = "{spec.variable(u).labels[i]}"' for u, i in zip(parents, cfg, strict=True))
            lines.append(f'  P({var.name}\' = "{var.labels[nxt]}" | {cond or "-"}) = {p:.3f}')
    return "\n".join(lines)


def _describe_group(spec: ModelSpec, g: int, group_params, info: dict, top: int, all_configurations: bool):
    """Lines of describe_model for observation group g: per configuration its (expected) samples and
    'm1 = mean (sd std)' per metric (user units), the configurations with the most samples first."""
    group = spec.observations[g]
    if group.kind == "threshold":  # the rule, its noise and tails: the whole model of the group
        b, sigma, tails, w_out, r_out = (np.asarray(a, np.float64) for a in group_params)
        ivs = ", ".join("/".join(iv) for iv in group.rule.intervals)
        comp = f" symbol {group.rule.component}" if group.rule.component is not None else ""
        outliers = f"; outliers: {100 * float(w_out):.3g} % of the steps with {float(r_out):.3g} x sigma" \
            if group.outliers else ""
        return [f"observations of {group.name} ({group.metrics[0]} | {group.given[0]}{comp}; noisy threshold): "
                f"intervals {ivs} cut at {', '.join(f'{x:.6g}' for x in b)}; sigma {float(sigma):.6g}, mean "
                f"excess of the open intervals {tails[0]:.6g} (below) and {tails[1]:.6g} (above){outliers}"]
    summary = observation_mean_std(spec, g, group_params)
    kind = "" if group.kind == "gaussian" else f"{group.kind}, "
    head = f"observations of {group.name} ({', '.join(group.metrics)} | {', '.join(group.given) or '-'}; " \
           f"{kind}{group.covariance} covariance)"
    if summary is None:
        return [f"{head}: {type(group_params).__name__} parameters (no mean / std summary)"]
    mean, std = summary
    d = len(group.metrics)
    cfg_shape = group_config_shape(spec, g)
    n_cfg = int(np.prod(cfg_shape))
    mean, std = mean.reshape(n_cfg, d), std.reshape(n_cfg, d)
    counts = info.get("group_config_counts", {}).get(group.name) if info else None
    counts = np.asarray(counts, np.float64) if counts is not None and len(counts) == n_cfg else None
    order = np.arange(n_cfg) if counts is None else np.argsort(-counts, kind="stable")
    shown = order if all_configurations else order[:top]
    by = "" if counts is None else ", most (expected) samples first"
    left = n_cfg - len(shown)
    more = f"; {left} left out (--all lists every one)" if left else ""
    lines = [f"{head}: mean (sd: standard deviation) per configuration{by}, {len(shown)} of {n_cfg}{more}"]
    for c in shown:
        idx = np.unravel_index(c, cfg_shape) if cfg_shape else ()
        cond = ", ".join(f'{x} = "{spec.variable(x).labels[i]}"' for x, i in zip(group.given, idx, strict=True))
        samples = "" if counts is None else f" ({counts[c]:.1f} samples)"
        values = ", ".join(f"{m} = {mean[c, j]:.6g} (sd {std[c, j]:.6g})" for j, m in enumerate(group.metrics))
        lines.append(f"  {cond or '-'}{samples}: {values}")
    return lines
