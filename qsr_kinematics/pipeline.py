"""Table-level workflows: fit a spec to a track table, predict relations per row, evaluate, sample tables.

The JAX side (inference, learning, sampling, model parameters) is imported by the functions that use it, so
`evaluate`, `baseline_predict` and `thresholds_predict` (e.g. `qsrk evaluate`, `qsrk baseline`) run without
loading JAX or numpyro.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from .baseline import baseline_labels, thresholds_spec
from .calculi import QDC_LABELS, QTC27, RCC5, Thresholds
from .errors import QSRKError
from .spec import ModelSpec
from .tracks import (
    KEY_COLUMNS,
    ROW_COLUMNS,
    TrackBatch,
    check_observed_columns,
    tracks_to_batch,
    validate_tracks,
)

if TYPE_CHECKING:
    from .model_io import Model
    from .model_set import ModelSet

MODES = ("filter", "smooth", "viterbi")
ROW_KEY = list(ROW_COLUMNS)  # the columns a prediction's row is matched on (pandas wants a list)


def label_columns(spec: ModelSpec) -> list[str]:
    """The output column of each variable: its label column, or its name when it has none."""
    return [v.label_column or v.name for v in spec.variables]


def batch_for(spec: ModelSpec, tracks: pd.DataFrame, source: str = "tracks") -> TrackBatch:
    """The table as a padded batch in the spec's metric columns and label sets."""
    return tracks_to_batch(tracks, spec.metric_columns, spec.label_sets, source)


def predict(model: Model | ModelSet, tracks: pd.DataFrame, mode: str = "filter", source: str = "tracks") -> pd.DataFrame:
    """Per-row relations: key columns, MAP label per variable, and (filter/smooth) p(<column>=<label>) columns.

    A ModelSet (model_set.py) predicts each track with the member of its value of the set's column.

    filter: p(z_t | m_1:t) (online); smooth: p(z_t | m_1:T); viterbi: the joint MAP path (labels only).
    The label of filter/smooth is the argmax of each variable's marginal.
    """
    if mode not in MODES:
        raise QSRKError(f"mode: expected one of {list(MODES)}, got {mode!r}")
    from .model_set import ModelSet, apply_by

    if isinstance(model, ModelSet):  # each track by the member of its value of model.by
        return apply_by(model, tracks, lambda member, rows, src: predict(member, rows, mode, src), source)
    from .inference import engine_for
    from .inference.devices import gather, on_devices

    spec = model.spec
    validate_tracks(tracks, spec.metric_columns, None, source)
    batch, clamp = observed_batch(spec, tracks, source)
    engine = engine_for(spec)
    valid = batch.rows >= 0
    rows = batch.rows[valid]
    out = tracks.loc[:, ROW_KEY].copy()
    cols = label_columns(spec)
    # several devices: each takes a share of the sequences (inference/devices.py); outputs are cut back to [:b]
    metrics, lengths, labels, b = on_devices(batch.metrics, batch.lengths, clamp)
    if mode == "viterbi":
        path = np.asarray(gather(engine.viterbi(model.params, metrics, lengths, labels).states))[:b]
        path = np.asarray(engine.unravel(path))
        for v, var in enumerate(spec.variables):
            lab = np.empty(len(tracks), dtype=object)
            lab[rows] = np.asarray(var.labels, dtype=object)[path[..., v][valid]]
            out[cols[v]] = lab
        return out
    run = engine.filter if mode == "filter" else engine.smooth
    marginals = run(model.params, metrics, lengths, labels).marginals
    for v, var in enumerate(spec.variables):
        marg = np.asarray(gather(marginals[var.name]))[:b]
        p = np.zeros((len(tracks), len(var.labels)), dtype=np.float32)
        p[rows] = marg[valid]
        lab = np.asarray(var.labels, dtype=object)[p.argmax(-1)]
        out[cols[v]] = lab
        for i, name in enumerate(var.labels):
            out[f"p({cols[v]}={name})"] = p[:, i]
    return out


def baseline_predict(spec: ModelSpec, tracks: pd.DataFrame, skip_undeclared: bool = False,
                     source: str = "tracks") -> pd.DataFrame:
    """The spec's deterministic baselines as a prediction table: key columns and the label column of each
    variable with a baseline ("" where its rule is undefined, e.g. a NaN metric); see baseline.py.

    A variable without a baseline raises QSRKError naming it, or, with skip_undeclared, is left out (the
    table then has no column for it). The table needs only the columns the rules read."""
    from .baseline import effective_baseline

    undeclared = [v.name for v in spec.variables if effective_baseline(spec, v) is None]
    if undeclared and not skip_undeclared:
        raise QSRKError(f"spec {spec.name!r}: variable(s) {undeclared} declare no baseline (field 'baseline' of "
                        "docs/spec.md) and no threshold observation group implies one; expected one for every "
                        "variable, or skip them (--skip-undeclared)")
    if len(undeclared) == len(spec.variables):
        raise QSRKError(f"spec {spec.name!r}: expected at least one variable with a baseline, got none")
    labels = baseline_labels(spec, tracks, source=source)
    out = tracks.loc[:, ROW_KEY].copy()
    for var, col in zip(spec.variables, label_columns(spec), strict=True):
        if var.name in labels:
            out[col] = labels[var.name]
    return out


def observed_batch(spec: ModelSpec, tracks: pd.DataFrame, source: str = "tracks"):
    """(TrackBatch of the spec's metrics, labels [B, T, V] clamping the observed variables or None).

    An observed variable (spec.Variable.observed) is data: its column must be in the table with a label on
    every row; the other variables stay free (-1)."""
    observed = [(v, var) for v, var in enumerate(spec.variables) if var.observed]
    if not observed:
        return tracks_to_batch(tracks, spec.metric_columns, {}, source), None
    check_observed_columns(spec, tracks.columns, source)
    batch = tracks_to_batch(tracks, spec.metric_columns, {var.label_column: var.labels for _, var in observed},
                            source)
    valid = batch.rows >= 0
    labels = np.full(batch.metrics.shape[:2] + (len(spec.variables),), -1, np.int32)
    for i, (v, var) in enumerate(observed):
        empty = valid & (batch.labels[..., i] < 0)
        if empty.any():
            row = int(batch.rows[empty][0])
            raise QSRKError(f"{source}: column {var.label_column!r}, row {row + 1}: the observed variable "
                            f"{var.name} needs a value on every row, got an empty cell")
        labels[..., v] = batch.labels[..., i]
    return batch, labels


def thresholds_predict(tracks: pd.DataFrame, thresholds: Thresholds | None = None) -> pd.DataFrame:
    """The deterministic baseline as a prediction table (rcc, qtc, qdc from m1..m5 by the calculi's fixed
    thresholds: baseline.thresholds_spec, evaluated by baseline_predict)."""
    validate_tracks(tracks)
    return baseline_predict(thresholds_spec(thresholds), tracks)


# --per: the groups whose accuracies are averaged. "pair" is the paper's (a subject-object pair pooled over all
# sequences); "sequence-pair" for data sets that reuse object names for different objects across recordings.
GROUPINGS = {"pair": ["subject", "object"], "sequence-pair": ["sequence", "subject", "object"]}
MISSING = ("wrong", "error", "skip")
STANDARD_LABELS = {"rcc": RCC5, "qtc": QTC27, "qdc": QDC_LABELS}


@dataclass(frozen=True)
class Evaluation:
    """The result of `evaluation`.

    accuracy: percent per label column (per group over its scored steps, then averaged over groups);
    coverage: per column, the share (0..1) of truth's labelled rows that have a predicted label;
    labelled: per column, truth's labelled rows; groups: per column, groups averaged; per: the grouping.
    """

    accuracy: dict[str, float]
    coverage: dict[str, float]
    labelled: dict[str, int]
    groups: dict[str, int]
    per: str

    @property
    def total_coverage(self) -> float:
        """Predicted share of all labelled cells, over every scored column (0..1)."""
        n = sum(self.labelled.values())
        return sum(self.coverage[c] * self.labelled[c] for c in self.labelled) / n if n else 0.0


def evaluate(pred: pd.DataFrame, truth: pd.DataFrame, columns: list[str] | None = None, per: str = "pair",
             missing: str = "wrong") -> dict[str, float]:
    """Accuracy in percent per label column, as in the paper: per (subject, object) pair over all its
    labelled steps, then averaged over pairs. Rows are matched on (sequence, t, subject, object); truth rows
    with an empty label are not scored; by default a missing prediction counts as wrong. See `evaluation`
    for the checks, `per` and `missing`, and for the coverage."""
    return evaluation(pred, truth, columns, per, missing).accuracy


def evaluation(pred: pd.DataFrame, truth: pd.DataFrame, columns: list[str] | None = None, per: str = "pair",
               missing: str = "error") -> Evaluation:
    """Score a prediction table against a truth table (neither needs metric columns); QSRKError when the
    score would mean something else than it says.

    columns: the label columns (default: truth's rcc / qtc / qdc, and any other text column both tables have).
    per: "pair" (the paper's) or "sequence-pair" (see GROUPINGS). missing: what a truth-labelled row without a
    predicted label counts as: "error" (refuse, naming an example), "wrong" (the paper's), or "skip" (not
    scored; the coverage says how much was scored).
    Errors: a key column missing, duplicate rows, a label column missing from pred, a column truth never
    labels, no labelled truth rows, no shared rows, a predicted label that is neither truth's nor the
    calculus' (nor named by pred's p(column=label) columns).
    """
    if per not in GROUPINGS:
        raise QSRKError(f"per: expected one of {list(GROUPINGS)}, got {per!r}")
    if missing not in MISSING:
        raise QSRKError(f"missing: expected one of {list(MISSING)}, got {missing!r}")
    for name, df in (("pred", pred), ("truth", truth)):
        _check_row_key(df, name)
    columns = _label_columns_to_score(pred, truth, columns)
    p, t = _keyed(pred, columns), _keyed(truth, columns)
    merged = t.merge(p, on=ROW_KEY, how="left", suffixes=("_true", "_pred"), indicator=True)
    if not (merged["_merge"] == "both").any():
        raise QSRKError(f"pred and truth share no rows (matched on {ROW_KEY}); e.g. truth has "
                        f"{_key_text(t.iloc[0])}, pred {_key_text(p.iloc[0]) if len(p) else 'no rows'}")
    accuracy, coverage, labelled, groups = {}, {}, {}, {}
    for c in columns:
        _check_vocabulary(c, _labels(pred[c]), _labels(truth[c]), pred)
        true, guess = _labels(merged[f"{c}_true"]), _labels(merged[f"{c}_pred"])
        scored = true != ""
        predicted = scored & (guess != "")
        labelled[c], n_predicted = int(scored.sum()), int(predicted.sum())
        coverage[c] = n_predicted / labelled[c]
        if n_predicted < labelled[c] and missing == "error":
            pos = int(np.flatnonzero(scored & ~predicted)[0])
            raise QSRKError(f"pred: column {c!r}: expected a label for each of truth's {labelled[c]} labelled "
                            f"rows, got {n_predicted} ({100 * coverage[c]:.1f}%), none for e.g. "
                            f"{_key_text(merged.iloc[pos])}; predict every truth row, or choose how missing "
                            "predictions count (missing: wrong / skip)")
        if missing == "skip":
            if not n_predicted:
                raise QSRKError(f"pred: column {c!r}: expected labels on some of truth's labelled rows, got none")
            scored = predicted
        ok = pd.DataFrame({"ok": (true == guess) & scored, "n": scored})
        per_group = pd.concat([merged[GROUPINGS[per]], ok], axis=1).groupby(GROUPINGS[per])[["ok", "n"]].sum()
        per_group = per_group[per_group["n"] > 0]
        groups[c] = len(per_group)
        accuracy[c] = float(100.0 * (per_group["ok"] / per_group["n"]).mean()) if len(per_group) else 0.0
    return Evaluation(accuracy, coverage, labelled, groups, per)


def _check_row_key(df: pd.DataFrame, name: str) -> None:
    missing = [k for k in ROW_KEY if k not in df.columns]
    if missing:
        raise QSRKError(f"{name}: missing column(s) {missing} (have {list(df.columns)})")
    dup = _key_frame(df).duplicated().to_numpy()
    if dup.any():
        pos = int(np.flatnonzero(dup)[0])
        raise QSRKError(f"{name}: row {pos + 1}: duplicate row for {_key_text(_key_frame(df).iloc[pos])}")


def _key_frame(df: pd.DataFrame) -> pd.DataFrame:
    out = df[ROW_KEY].copy()
    for k in KEY_COLUMNS:
        out[k] = out[k].astype(str)
    out["t"] = pd.to_numeric(out["t"], errors="coerce").astype(float)
    return out


def _keyed(df: pd.DataFrame, columns: list[str]) -> pd.DataFrame:
    return pd.concat([_key_frame(df), df[columns]], axis=1)


def _key_text(row) -> str:
    return "(" + ", ".join(f"{k}={row[k]!r}" if k != "t" else f"t={float(row[k]):g}" for k in ROW_KEY) + ")"


def _labels(column: pd.Series) -> pd.Series:
    """Labels as str, NaN / None as "" (unlabelled or not predicted)."""
    return column.astype(object).where(column.notna(), "").astype(str)


def _label_columns_to_score(pred: pd.DataFrame, truth: pd.DataFrame, columns: list[str] | None) -> list[str]:
    """The given columns, or truth's standard label columns (rcc, qtc, qdc) plus the other text columns both
    tables share; each must be in both tables, and truth must label some row of it."""
    if columns is None:
        standard = [c for c in STANDARD_LABELS if c in truth.columns]
        other = sorted(c for c in truth.columns if c in pred.columns and c not in ROW_KEY and c not in standard
                       and not c.startswith("p(") and not pd.api.types.is_numeric_dtype(truth[c]))
        columns = standard + other
        if not columns:
            raise QSRKError(f"truth: expected label columns (e.g. rcc, qtc, qdc), got {list(truth.columns)}")
    for c in columns:
        for name, df in (("truth", truth), ("pred", pred)):
            if c not in df.columns:
                raise QSRKError(f"{name}: missing label column {c!r} (scoring {columns}; have "
                                f"{list(df.columns)}); choose the columns to score (--columns)")
    if len(truth) == 0:
        raise QSRKError("truth: expected labelled rows, got an empty table")
    for c in columns:
        if not (_labels(truth[c]) != "").any():
            raise QSRKError(f"truth: column {c!r}: expected some labelled rows, got none (all empty)")
    return list(columns)


def _check_vocabulary(column: str, guess: pd.Series, true: pd.Series, pred: pd.DataFrame) -> None:
    """Refuse predicted labels outside truth's labels, the calculus' labels and those pred's p(column=label)
    columns name, and truth labels outside the calculus', the predicted ones and the p(column=label) ones
    where that vocabulary is known (a calculus column, or a model's output): a typo, another case ('po') or
    another calculus would otherwise count as wrong and lower the score silently."""
    prefix = f"p({column}="
    modelled = {c[len(prefix):-1] for c in pred.columns if c.startswith(prefix) and c.endswith(")")}
    standard = set(STANDARD_LABELS.get(column, ()))
    for name, labels, known in (("pred", guess, set(true) | standard | modelled),
                                ("truth", true, set(guess) | standard | modelled if standard or modelled else None)):
        if known is None:  # a custom column scored against rules' labels: a true label may never be predicted
            continue
        unknown = sorted(set(labels) - known - {""})
        if unknown:
            n = int(labels.isin(unknown).sum())
            other = "truth" if name == "pred" else "prediction (its p(label) columns)"
            raise QSRKError(f"{name}: column {column!r}: unknown labels {unknown[:5]} ({n} rows); expected labels "
                            f"of the {other} or the calculus, e.g. {sorted(known - {''})[:8]}")


def sample_tracks(model: Model | ModelSet, sequences: int, steps: int, seed: int = 0, dt: float = 0.25,
                  subject: str = "subject", object_: str = "object") -> pd.DataFrame:
    """A labelled track table drawn from a model: sequences seq000.., t = k dt, with label columns.

    A ModelSet: `sequences` from each member (seed + its index), its value in the set's column; where that
    column is not subject or object, the sequence names get the value as a prefix (value/seq0000), so that
    each track keeps one value."""
    from .model_set import ModelSet

    if isinstance(model, ModelSet):
        parts = []
        for i, (value, member) in enumerate(model.models.items()):
            part = sample_tracks(member, sequences, steps, seed + i, dt, subject, object_)
            part[model.by] = value
            if model.by not in ("subject", "object"):
                part["sequence"] = value + "/" + part["sequence"]
            parts.append(part)
        return pd.concat(parts, ignore_index=True)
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
