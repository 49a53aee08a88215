"""Table-level workflows: fit a spec to a track table, predict relations per row, evaluate, sample tables.

The JAX side (inference, learning, sampling, model parameters) is imported by the functions that use it, so
`evaluate` and `thresholds_predict` (e.g. `qsrk evaluate`) run without loading JAX or numpyro.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from .calculi import Thresholds, threshold_labels
from .errors import QSRKError
from .spec import ModelSpec
from .tracks import KEY_COLUMNS, TrackBatch, tracks_to_batch, validate_tracks

if TYPE_CHECKING:
    from .learning import SupervisedOptions
    from .model_io import Model

MODES = ("filter", "smooth", "viterbi")


def label_columns(spec: ModelSpec) -> list[str]:
    """The output column of each variable: its label column, or its name when it has none."""
    return [v.label_column or v.name for v in spec.variables]


def batch_for(spec: ModelSpec, tracks: pd.DataFrame, source: str = "tracks") -> TrackBatch:
    """The table as a padded batch in the spec's metric columns and label sets."""
    return tracks_to_batch(tracks, spec.metric_columns, spec.label_sets, source)


def fit(spec: ModelSpec, tracks, options: SupervisedOptions | None = None, source: str = "tracks",
        method: str = "supervised", **kwargs) -> Model:
    """Fit `spec` to a track table (or a Parquet path, streamed, for em/gradient).

    method "supervised" (default; every variable needs its label column): Dirichlet-smoothed counting.
    "em", "gradient", "bayes": see qsr_kinematics.fitting.fit_model (kwargs: init, restarts, max_iters, tol,
    seed, progress, prior, batch_size, ...); label columns present on some rows clamp those steps.
    """
    if method != "supervised":
        from .fitting import fit_model

        model, _ = fit_model(spec, tracks, method=method, source_name=source, **kwargs)
        return model
    if kwargs:
        raise QSRKError(f"fit: options {sorted(kwargs)} apply to em/gradient/bayes, not supervised fitting")
    from .learning import fit_supervised
    from .model_io import Model

    if not isinstance(tracks, pd.DataFrame):
        from .tracks import read_tracks

        tracks = read_tracks(tracks)
    missing = [v.name for v in spec.variables if not v.label_column or v.label_column not in tracks.columns]
    if missing:
        raise QSRKError(f"{source}: supervised fitting needs a label column for variables {missing} "
                        f"(expected columns {[v.label_column for v in spec.variables]})")
    batch = batch_for(spec, tracks, source)
    params, info = fit_supervised(spec, batch.labels, batch.metrics, batch.lengths, options)
    info = {"method": "supervised", "sequences": int(len(batch.lengths)), "steps": int(batch.lengths.sum()),
            "transition_counts": {spec.variables[v].name: float(c.sum())
                                  for v, c in enumerate(info["transition_counts"])},
            "group_counts": {g.name: float(np.sum(c)) for g, c in zip(spec.observations, info["group_counts"],
                                                                       strict=True)}}
    return Model(spec, params, info)


def predict(model: Model, tracks: pd.DataFrame, mode: str = "filter", source: str = "tracks") -> pd.DataFrame:
    """Per-row relations: key columns, MAP label per variable, and (filter/smooth) p(<column>=<label>) columns.

    filter: p(z_t | m_1:t) (online); smooth: p(z_t | m_1:T); viterbi: the joint MAP path (labels only).
    The label of filter/smooth is the argmax of each variable's marginal.
    """
    if mode not in MODES:
        raise QSRKError(f"mode: expected one of {list(MODES)}, got {mode!r}")
    from .inference import engine_for

    spec = model.spec
    validate_tracks(tracks, spec.metric_columns, None, source)
    batch = tracks_to_batch(tracks, spec.metric_columns, {}, source)
    engine = engine_for(spec)
    valid = batch.rows >= 0
    rows = batch.rows[valid]
    out = tracks.loc[:, ["sequence", "t", "subject", "object"]].copy()
    cols = label_columns(spec)
    if mode == "viterbi":
        path = np.asarray(engine.unravel(engine.viterbi(model.params, batch.metrics, batch.lengths)))
        for v, var in enumerate(spec.variables):
            lab = np.empty(len(tracks), dtype=object)
            lab[rows] = np.asarray(var.labels, dtype=object)[path[..., v][valid]]
            out[cols[v]] = lab
        return out
    marginals = (engine.filter(model.params, batch.metrics, batch.lengths).marginals if mode == "filter"
                 else engine.smooth(model.params, batch.metrics, batch.lengths))
    for v, (var, marg) in enumerate(zip(spec.variables, marginals, strict=True)):
        p = np.zeros((len(tracks), len(var.labels)), dtype=np.float32)
        p[rows] = np.asarray(marg)[valid]
        lab = np.asarray(var.labels, dtype=object)[p.argmax(-1)]
        out[cols[v]] = lab
        for i, name in enumerate(var.labels):
            out[f"p({cols[v]}={name})"] = p[:, i]
    return out


def thresholds_predict(tracks: pd.DataFrame, thresholds: Thresholds | None = None) -> pd.DataFrame:
    """The deterministic baseline as a prediction table (rcc, qtc, qdc from m1..m5)."""
    validate_tracks(tracks)
    out = tracks.loc[:, ["sequence", "t", "subject", "object"]].copy()
    labels = threshold_labels(tracks[["m1", "m2", "m3", "m4", "m5"]].to_numpy(dtype=float), thresholds)
    for col, lab in labels.items():
        out[col] = lab
    return out


def evaluate(pred: pd.DataFrame, truth: pd.DataFrame, columns: list[str] | None = None) -> dict[str, float]:
    """Accuracy in percent per label column, as in the paper: per (subject, object) pair over all its
    labelled steps, then averaged over pairs. Rows are matched on (sequence, t, subject, object); truth rows
    with an empty label are not scored; a missing prediction counts as wrong."""
    keys = ["sequence", "t", "subject", "object"]
    for name, df in (("pred", pred), ("truth", truth)):
        for k in keys:
            if k not in df.columns:
                raise QSRKError(f"{name}: missing column {k!r}")
    if columns is None:
        candidates = [c for c in truth.columns if c in pred.columns and c not in keys and not c.startswith("p(")
                      and not pd.api.types.is_numeric_dtype(truth[c])]
        columns = sorted(candidates, key=lambda c: (c not in ("rcc", "qtc", "qdc"), ("rcc", "qtc", "qdc", c).index(c)))
    if not columns:
        raise QSRKError("evaluate: no label column is present in both tables (expected e.g. rcc, qtc, qdc)")
    p = pred[keys + columns].copy()
    t = truth[keys + columns].copy()
    for df in (p, t):
        for k in KEY_COLUMNS:
            df[k] = df[k].astype(str)
        df["t"] = df["t"].astype(float)
    merged = t.merge(p, on=keys, how="left", suffixes=("_true", "_pred"))
    result = {}
    for c in columns:
        true = merged[f"{c}_true"].astype(object).where(merged[f"{c}_true"].notna(), "").astype(str)
        guess = merged[f"{c}_pred"].astype(object).where(merged[f"{c}_pred"].notna(), "").astype(str)
        scored = true != ""
        if not scored.any():
            continue
        correct = (true == guess) & scored
        per_pair = pd.DataFrame({"subject": merged["subject"], "object": merged["object"], "ok": correct,
                                 "n": scored}).groupby(["subject", "object"])[["ok", "n"]].sum()
        per_pair = per_pair[per_pair["n"] > 0]
        result[c] = float(100.0 * (per_pair["ok"] / per_pair["n"]).mean())
    return result


def sample_tracks(model: Model, sequences: int, steps: int, seed: int = 0, dt: float = 0.25,
                  subject: str = "subject", object_: str = "object") -> pd.DataFrame:
    """A labelled track table drawn from a model: sequences seq000.., t = k dt, with label columns."""
    from .sampling import sample

    spec = model.spec
    labels, metrics, columns = sample(spec, model.params, sequences, steps, seed)
    b, t_len = labels.shape[:2]
    df = pd.DataFrame({
        "sequence": np.repeat([f"seq{i:04d}" for i in range(b)], t_len),
        "t": np.tile(np.arange(t_len) * dt, b),
        "subject": subject,
        "object": object_,
    })
    for i, c in enumerate(columns):
        df[c] = metrics[..., i].reshape(-1).astype(np.float64)
    for v, (var, col) in enumerate(zip(spec.variables, label_columns(spec), strict=True)):
        df[col] = np.asarray(var.labels, dtype=object)[labels[..., v].reshape(-1)]
    return df
