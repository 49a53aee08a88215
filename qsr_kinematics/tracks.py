"""The metric-track table (long format) and its conversion to padded batches.

One row per (sequence, time step, ordered object pair):
  sequence (str), t (float s, strictly increasing per sequence and pair), subject, object (str),
  metric columns (float, NaN = missing: m1..m5 for the presets, any the spec observes), optional label columns
  (e.g. rcc, qtc, qdc; "" or NaN = unlabelled). See docs/tracks.md.

A table needs only what its use needs: reading checks the key columns, t and that the metric columns present
(named m<number>) are numeric; each use checks its own metric columns (a spec's `metric_columns`, the
thresholds baseline's m1..m5).
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd

from .calculi import METRICS
from .errors import QSRKError, input_file, shown
from .outputs import TABLE_SUFFIXES, atomic_output

KEY_COLUMNS = ("sequence", "subject", "object")  # one track: a pair in a recording
ROW_COLUMNS = ("sequence", "t", "subject", "object")  # one row: a track's step
METRIC_NAME = re.compile(r"m[0-9]+")  # columns named so are metrics by convention: checked numeric on reading
MAX_MAGNITUDE = 1e15  # largest |metric| or |t| accepted: float32 squares of it stay finite (see _check_magnitudes)


class TrackBatch(NamedTuple):
    """A padded batch: one batch row per (sequence, subject, object) track.

    metrics: [B, T, M] float32, NaN = missing (also at padded steps).
    lengths: [B] int32, number of valid steps of each track.
    labels: [B, T, V] int32, label index per variable, -1 = unlabelled or padded.
    rows: [B, T] int64, index of the source row in the table, -1 at padded steps.
    keys: DataFrame [B] of (sequence, subject, object).
    """

    metrics: np.ndarray
    lengths: np.ndarray
    labels: np.ndarray
    rows: np.ndarray
    keys: pd.DataFrame


def present_metric_columns(df: pd.DataFrame) -> list[str]:
    """The table's columns named m<number> (m1, m2, ..., m12), in table order."""
    return [c for c in df.columns if isinstance(c, str) and METRIC_NAME.fullmatch(c)]


def read_tracks(path: str | os.PathLike) -> pd.DataFrame:
    """Read a track table from .csv or .parquet and check what every use needs: the key columns, t (see
    validate_tracks) and that the m<number> columns present are numbers. Which metric columns a table must
    have depends on its use: the commands check theirs (e.g. a spec's metric_columns)."""
    path = input_file(path, "track table")
    suffix = path.suffix.lower()
    try:
        if suffix == ".csv":
            df = read_csv_table(path)
        elif suffix in (".parquet", ".pq"):
            df = pd.read_parquet(path)
        else:
            raise QSRKError(f"{path}: expected a .csv or .parquet file, got suffix {suffix!r}")
    except QSRKError:
        raise
    except Exception as exc:  # the reader's own message is the useful part
        raise QSRKError(f"{path}: cannot read track table: {_one_line(exc)}") from exc
    validate_tracks(df, present_metric_columns(df), source=str(path))
    return df


# pandas' default missing-value spellings; in a text column they are names and labels like any other
NA_SPELLINGS = frozenset({"", "#N/A", "#N/A N/A", "#NA", "-1.#IND", "-1.#QNAN", "-NaN", "-nan", "1.#IND", "1.#QNAN",
                          "<NA>", "N/A", "NA", "NULL", "NaN", "None", "n/a", "nan", "null"})


def read_csv_table(path: str | os.PathLike, text_columns: Sequence[str] = KEY_COLUMNS) -> pd.DataFrame:
    """A CSV table where only an empty cell is missing in a text column (a label or an object may be called
    "None", "NA" or "null"), while a numeric column also takes pandas' missing spellings (NaN, nan, NA, ...).

    A column is numeric when it is named t or m<number>, or when its cells are numbers and missing spellings
    with at least one number; those columns are parsed by pandas' own reader, as with its defaults.
    text_columns: read as text whatever they hold (default the key columns).
    """
    df = pd.read_csv(path, dtype={c: str for c in text_columns}, keep_default_na=False, na_values=[""])
    numeric = [i for i, col in enumerate(df.columns) if col not in text_columns and df[col].dtype.kind in "OT"
               and _numbers_or_missing(df[col], by_name=isinstance(col, str)
                                       and (col == "t" or METRIC_NAME.fullmatch(col) is not None))]
    if numeric:
        again = pd.read_csv(path, usecols=numeric, keep_default_na=True)
        for i, j in zip(numeric, range(again.shape[1]), strict=True):  # by position: a header may repeat a name
            df.isetitem(i, again.iloc[:, j].to_numpy())
    return df


def _numbers_or_missing(column: pd.Series, by_name: bool) -> bool:
    """Whether every cell is a number or a missing spelling (by_name: a column numeric by its name, where
    non-numbers are then reported by validate_tracks; else at least one number is needed)."""
    cells = column.dropna().astype(str).str.strip()
    missing = cells.isin(NA_SPELLINGS).to_numpy()
    numbers = pd.to_numeric(cells.where(~missing), errors="coerce").notna().to_numpy()
    if by_name:
        return bool(missing.any())
    return bool(numbers.any() and (numbers | missing).all())


def write_tracks(df: pd.DataFrame, path: str | os.PathLike) -> None:
    """Write a table to .csv or .parquet atomically (outputs.atomic_output: nothing half-written)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in TABLE_SUFFIXES:
        raise QSRKError(f"{path}: expected a .csv or .parquet file name, got suffix {suffix!r}")

    if suffix == ".csv" and "t" in df.columns and df["t"].dtype.kind == "f" and df["t"].dtype != np.float64:
        # a float32 time is written as its shortest decimal (0.33333334), which reads back as another float64
        # than the float32 itself: the rows would no longer match their table's on (sequence, t, subject, object)
        df = df.assign(t=df["t"].astype(np.float64))
    with atomic_output(path) as tmp:
        if suffix == ".csv":
            df.to_csv(tmp, index=False)
        else:
            df.to_parquet(tmp, index=False)


def read_tracks_loose(path: str | os.PathLike) -> pd.DataFrame:
    """A prediction or truth table: the row key (sequence, t, subject, object) and labels; metrics not needed.

    Checks that the file exists and is a readable .csv / .parquet table with the key columns and numeric t.
    """
    path = input_file(path, "table")
    suffix = path.suffix.lower()
    if suffix not in TABLE_SUFFIXES:
        raise QSRKError(f"{path}: expected a .csv or .parquet file, got suffix {suffix!r}")
    try:
        df = pd.read_parquet(path) if suffix != ".csv" else read_csv_table(path)
    except Exception as exc:  # the reader's own message is the useful part
        raise QSRKError(f"{path}: cannot read table: {_one_line(exc)}") from exc
    missing = [c for c in ROW_COLUMNS if c not in df.columns]
    if missing:
        raise QSRKError(f"{path}: missing column(s) {missing} (have {list(df.columns)})")
    check_key_cells(df, str(path))  # an empty key matches nothing, or every other empty key
    _check_not_datetime(df["t"], "t", str(path))
    t = pd.to_numeric(df["t"], errors="coerce")
    bad = ~np.isfinite(t.to_numpy(dtype=float))
    if bad.any():
        pos = int(np.flatnonzero(bad)[0])
        raise QSRKError(f"{path}: column 't', {_row_label(pos)}: expected a finite time in seconds, got "
                        f"{shown(df['t'].iloc[pos])}")
    return df


def check_key_cells(df: pd.DataFrame, source: str, first_row: int = 0) -> None:
    """Refuse an empty (NaN, None or blank) sequence / subject / object cell, naming the column and row
    (first_row: the file's row number of df's first row, for a table read in pieces)."""
    for col in KEY_COLUMNS:
        empty = df[col].isna().to_numpy() | (df[col].astype(object).astype(str).str.strip() == "").to_numpy()
        if empty.any():
            pos = first_row + int(np.flatnonzero(empty)[0])
            raise QSRKError(f"{source}: column {col!r}, {_row_label(pos)}: expected a name, got an empty cell")


def _check_not_datetime(column: pd.Series, col: str, source: str) -> None:
    """Refuse a datetime or timedelta column where numbers are expected: pd.to_numeric would read it as
    nanoseconds in silence (and a table written from it holds date strings that no reader takes back)."""
    if column.dtype.kind in "mM":
        what = "seconds (e.g. (t - t.min()).dt.total_seconds())" if col == "t" else "numbers"
        raise QSRKError(f"{source}: column {col!r}: expected {what}, got dtype {column.dtype}")


def _one_line(exc: BaseException) -> str:
    """An exception's message on one line (readers' messages may span several)."""
    return " ".join(str(exc).split()) or type(exc).__name__


def _row_label(pos: int) -> str:
    """Human-readable row number (1-based data row, as in a CSV file without its header)."""
    return f"row {pos + 1}"


def validate_tracks(
    df: pd.DataFrame,
    metric_columns: Sequence[str] = METRICS,
    label_sets: Mapping[str, Sequence[str]] | None = None,
    source: str = "tracks",
) -> None:
    """Check a track table; raise QSRKError naming the column, the row and the problem.

    metric_columns: the metric columns this use needs (default m1..m5, the presets'); others are not checked.
    Checks: the key columns, t and metric_columns present, at least one row, numeric metrics and t (finite, |x| <= MAX_MAGNITUDE; NaN = a
    missing metric), t strictly increasing per (sequence, subject, object), no
    duplicate rows, and (when label_sets is given) that every non-empty label is one of its column's labels.
    """
    metric_columns = list(metric_columns)
    for col in ROW_COLUMNS:
        if col not in df.columns:
            raise QSRKError(f"{source}: missing column {col!r} (have {list(df.columns)})")
    for col in metric_columns:
        if col not in df.columns:
            raise QSRKError(f"{source}: missing column {col!r} (this use needs the metric columns "
                            f"{metric_columns}; have {list(df.columns)})")
    if len(df) == 0:
        raise QSRKError(f"{source}: expected at least one row, got none (a header without data)")
    check_key_cells(df, source)
    for col in ["t", *metric_columns]:
        _check_not_datetime(df[col], col, source)
        try:
            values = pd.to_numeric(df[col], errors="coerce")
        except (TypeError, ValueError) as exc:  # e.g. nested values in a Parquet column
            raise QSRKError(f"{source}: column {col!r}: expected numbers, got {df[col].dtype} ({_one_line(exc)})") \
                from None
        bad = values.isna() & df[col].notna()
        if bad.any():
            pos = int(np.flatnonzero(bad.to_numpy())[0])
            raise QSRKError(
                f"{source}: column {col!r}, {_row_label(pos)}: expected a number, got {shown(df[col].iloc[pos])}"
            )
        _check_magnitudes(values.to_numpy(dtype=float), col, source)
    t = pd.to_numeric(df["t"], errors="coerce").to_numpy(dtype=float)
    if np.isnan(t).any():
        pos = int(np.flatnonzero(np.isnan(t))[0])
        raise QSRKError(f"{source}: column 't', {_row_label(pos)}: missing time")
    keys = df[list(KEY_COLUMNS)].astype(str)
    dup = pd.concat([keys, df["t"]], axis=1).duplicated(keep="first").to_numpy()
    if dup.any():
        pos = int(np.flatnonzero(dup)[0])
        raise QSRKError(
            f"{source}: {_row_label(pos)}: duplicate row for (sequence, t, subject, object) = "
            f"({keys.iloc[pos, 0]}, {t[pos]}, {keys.iloc[pos, 1]}, {keys.iloc[pos, 2]})"
        )
    group = keys.groupby(list(KEY_COLUMNS), sort=False).ngroup().to_numpy()
    order = np.lexsort((np.arange(len(df)), group))
    same = group[order][1:] == group[order][:-1]
    decreasing = same & (np.diff(t[order]) <= 0)
    if decreasing.any():
        pos = int(order[1:][np.flatnonzero(decreasing)[0]])
        raise QSRKError(
            f"{source}: column 't', {_row_label(pos)}: expected t strictly increasing within sequence "
            f"{keys.iloc[pos, 0]!r}, pair ({keys.iloc[pos, 1]}, {keys.iloc[pos, 2]}); got {t[pos]} after a later or "
            "equal time"
        )
    for col, labels in (label_sets or {}).items():
        if col not in df.columns:
            continue
        values = _label_strings(df[col])
        allowed = set(labels) | {""}
        bad = ~np.isin(values, list(allowed))
        if bad.any():
            pos = int(np.flatnonzero(bad)[0])
            raise QSRKError(
                f"{source}: column {col!r}, {_row_label(pos)}: unknown label {values[pos]!r}; "
                f"expected one of {list(labels)}"
            )


def _check_magnitudes(values: np.ndarray, col: str, source: str) -> None:
    """Refuse inf and |x| > MAX_MAGNITUDE in a numeric column (values [N] float, NaN = missing, allowed).

    The models compute in float32 (largest value ~3.4e38) with squared metrics in their covariances, so a value
    beyond ~1e15 overflows or swamps every other value of its column; a fit on it saves a model nothing loads.
    """
    with np.errstate(invalid="ignore"):
        bad = np.isinf(values) | (np.abs(values) > MAX_MAGNITUDE)
    if not bad.any():
        return
    pos = int(np.flatnonzero(bad)[0])
    x = values[pos]
    if np.isinf(x):
        raise QSRKError(f"{source}: column {col!r}, {_row_label(pos)}: expected a finite number, got {x} "
                        "(leave the cell empty or NaN for a missing value)")
    raise QSRKError(f"{source}: column {col!r}, {_row_label(pos)}: expected |value| <= {MAX_MAGNITUDE:g}, got "
                    f"{x:g}; rescale the column (e.g. metres, not nanometres) or mark the value missing (NaN)")


def _label_strings(column: pd.Series) -> np.ndarray:
    """Labels as an object array of str, with NaN/None as "" (unlabelled)."""
    return column.astype(object).where(column.notna(), "").astype(str).to_numpy(dtype=object)


def check_observed_columns(spec, columns, source: str = "tracks") -> None:
    """An observed variable (spec.Variable.observed) is data, read from its label column on every row: the
    column must be in the table, for fitting as for inference (absent, a fit would see the variable as
    never labelled and fail later on a group with no complete rows, or treat it as hidden)."""
    for var in spec.variables:
        if var.observed and var.label_column not in columns:
            raise QSRKError(f"{source}: missing column {var.label_column!r} of the observed variable {var.name} "
                            f"(values {list(var.labels)}; the spec reads it as data on every row)")


def tracks_to_batch(
    df: pd.DataFrame,
    metric_columns: Sequence[str] = METRICS,
    label_sets: Mapping[str, Sequence[str]] | None = None,
    source: str = "tracks",
) -> TrackBatch:
    """Pad a validated table into a TrackBatch (tracks in order of first appearance, steps in row order).

    label_sets maps a label column to its labels, in the order of the variables (missing column = unlabelled).
    """
    label_sets = dict(label_sets or {})
    validate_tracks(df, metric_columns, label_sets, source)
    keys = df[list(KEY_COLUMNS)].astype(str)
    group = keys.groupby(list(KEY_COLUMNS), sort=False).ngroup().to_numpy()
    order = np.lexsort((np.arange(len(df)), group))
    counts = np.bincount(group)
    n_tracks, max_len = len(counts), int(counts.max()) if len(counts) else 0
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    step = np.arange(len(df)) - np.repeat(starts, counts)
    g_sorted = group[order]
    rows = np.full((n_tracks, max_len), -1, dtype=np.int64)
    rows[g_sorted, step] = order
    metrics = np.full((n_tracks, max_len, len(metric_columns)), np.nan, dtype=np.float32)
    values = df[list(metric_columns)].apply(pd.to_numeric).to_numpy(dtype=np.float32)
    metrics[g_sorted, step] = values[order]
    labels = np.full((n_tracks, max_len, len(label_sets)), -1, dtype=np.int32)
    for v, (col, names) in enumerate(label_sets.items()):
        if col not in df.columns:
            continue
        lookup = {name: i for i, name in enumerate(names)}
        lookup[""] = -1
        idx = np.array([lookup[s] for s in _label_strings(df[col])], dtype=np.int32)
        labels[g_sorted, step, v] = idx[order]
    first = order[starts]
    track_keys = keys.iloc[first].reset_index(drop=True)
    return TrackBatch(metrics, counts.astype(np.int32), labels, rows, track_keys)
