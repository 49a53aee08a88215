"""Stream a large Parquet track table in chunks of whole tracks, as an EM data source.

Rows of one track (sequence, subject, object) must be contiguous in the file (as `qsrk sample` and
write_tracks produce); a track never spans two chunks. Memory is one chunk (batch_size tracks) at a time:
the E-step statistics are sums over chunks, so a fit's memory does not grow with the number of tracks.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import QSRKError, input_file
from ..spec import ModelSpec
from ..tracks import KEY_COLUMNS, ROW_COLUMNS, check_key_cells, check_observed_columns, tracks_to_batch
from .em import Chunk

TIME_MULTIPLE = 16  # chunks are padded in time to a multiple of this, to bound recompilation


def _pad_time(batch_metrics, labels, multiple=TIME_MULTIPLE):
    t_len = batch_metrics.shape[1]
    pad = (-t_len) % multiple
    if not pad:
        return batch_metrics, labels
    b = batch_metrics.shape[0]
    m = np.concatenate([batch_metrics, np.full((b, pad, batch_metrics.shape[2]), np.nan, np.float32)], axis=1)
    lab = np.concatenate([labels, np.full((b, pad, labels.shape[2]), -1, np.int32)], axis=1)
    return m, lab


def _track_runs(keys: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """(a code per row of its (sequence, subject, object) key [N], the rows where a run of one key starts)."""
    code = pd.util.hash_pandas_object(keys, index=False).to_numpy()
    return code, np.flatnonzero(np.concatenate([[True], code[1:] != code[:-1]]))


def iter_track_frames(path: str | os.PathLike, columns: list[str], tracks_per_chunk: int,
                      rows_per_read: int = 65536) -> Iterable[pd.DataFrame]:
    """DataFrames of whole tracks, read with ParquetFile.iter_batches: tracks_per_chunk tracks each (the last
    chunk fewer), in the file's order, whatever rows_per_read is. So chunk k holds the same tracks as chunk k
    of the table read whole (`fit`'s in-memory path): a fit's start, made from the first chunk, does not
    depend on the file format or on where the record batches end."""
    import pyarrow.parquet as pq

    path = input_file(path, "track table")
    try:
        pf = pq.ParquetFile(path)
    except Exception as exc:
        raise QSRKError(f"{path}: not a Parquet file ({exc})") from exc
    have = set(pf.schema_arrow.names)
    missing = [c for c in columns if c not in have and c in ROW_COLUMNS]
    if missing:
        raise QSRKError(f"{path}: missing column(s) {missing}")
    if pf.metadata.num_rows == 0:
        raise QSRKError(f"{path}: expected at least one row, got none (a header without data)")
    read_cols = [c for c in columns if c in have]
    pending, first_row = None, 0  # first_row: the file's row number of df's first row
    closed: set[int] = set()
    buffer, count = [], 0  # complete tracks not yet yielded (fewer than tracks_per_chunk)
    for rb in pf.iter_batches(batch_size=rows_per_read, columns=read_cols):
        df = rb.to_pandas()
        if pending is not None:
            df = pd.concat([pending, df], ignore_index=True)
        check_key_cells(df, str(path), first_row)  # an empty key would read as a track of its own
        keys = df[list(KEY_COLUMNS)].astype(str)
        code, starts = _track_runs(keys)
        # every track but the last is complete; the last may continue in the next record batch
        last = starts[-1]
        complete, pending = df.iloc[:last], df.iloc[last:].reset_index(drop=True)
        seen_here: set[int] = set()
        for start in starts[:-1]:
            c = int(code[start])
            if c in closed or c in seen_here:
                _not_contiguous(path, keys.iloc[start], first_row + int(start))
            seen_here.add(c)
        closed.update(seen_here)
        first_row += last
        bounds = list(starts[:-1]) + [last]
        i, n_complete = 0, len(bounds) - 1
        while i < n_complete:
            take = min(tracks_per_chunk - count, n_complete - i)
            buffer.append(complete.iloc[bounds[i]:bounds[i + take]])
            count, i = count + take, i + take
            if count == tracks_per_chunk:
                yield pd.concat(buffer, ignore_index=True)
                buffer, count = [], 0
    if pending is not None and len(pending):
        keys = pending[list(KEY_COLUMNS)].astype(str).iloc[:1]
        if int(_track_runs(keys)[0][0]) in closed:
            _not_contiguous(path, keys.iloc[0], first_row)
        buffer.append(pending)  # count < tracks_per_chunk here: the last track joins the last chunk
    if buffer:
        yield pd.concat(buffer, ignore_index=True)


def tracks_contiguous(path: str | os.PathLike, rows_per_read: int = 65536) -> bool:
    """Whether each (sequence, subject, object) track's rows are one run in the Parquet file (what streaming
    by whole tracks needs), read from the key columns alone. Tables written frame by frame (`qsrk perceive`,
    `qsrk simulate`) interleave their tracks; `fit` reads those whole."""
    import pyarrow.parquet as pq

    closed: set[int] = set()
    current = None  # the track of the last row read
    try:
        pf = pq.ParquetFile(input_file(path, "track table"))
        if not set(KEY_COLUMNS) <= set(pf.schema_arrow.names):
            return True  # iter_track_frames names the missing columns
        for rb in pf.iter_batches(batch_size=rows_per_read, columns=list(KEY_COLUMNS)):
            code, starts = _track_runs(rb.to_pandas().astype(str))
            for start in starts:
                c = int(code[start])
                if c == current:  # the run goes on from the previous record batch
                    continue
                if current is not None:
                    closed.add(current)
                if c in closed:
                    return False
                current = c
    except QSRKError:
        raise
    except Exception:
        return True  # not readable as Parquet: iter_track_frames says so, naming the file
    return True


def _not_contiguous(path, key: pd.Series, row: int):
    raise QSRKError(
        f"{path}: row {row + 1}: track (sequence, subject, object) = ({key['sequence']}, {key['subject']}, "
        f"{key['object']}) continues here after other tracks' rows; a Parquet table is streamed by whole tracks, "
        "each track's rows in one run: sort it, e.g. df.sort_values(['sequence', 'subject', 'object', 't'])"
        ".to_parquet(...), or give a .csv, which is read whole")


def parquet_source(spec: ModelSpec, path: str | os.PathLike, tracks_per_chunk: int = 256,
                   rows_per_read: int = 65536, use_labels: bool = True) -> Callable[[], Iterable[Chunk]]:
    """A re-iterable EM source over a Parquet track table (re-read on every E-step)."""
    import pyarrow.parquet as pq

    path = Path(path)
    try:
        names = set(pq.ParquetFile(path).schema_arrow.names) if path.exists() else set()
    except Exception as exc:
        raise QSRKError(f"{path}: not a Parquet file ({exc})") from exc
    if path.exists():
        check_observed_columns(spec, names, str(path))
    label_sets = spec.label_sets if use_labels else {}
    present = {c: labels for c, labels in label_sets.items() if c in names}
    columns = [*ROW_COLUMNS, *spec.metric_columns, *present]
    nvar = len(spec.variables)
    var_of_column = [v.label_column for v in spec.variables]

    def chunks():
        for df in iter_track_frames(path, columns, tracks_per_chunk, rows_per_read):
            batch = tracks_to_batch(df, spec.metric_columns, present, str(path))
            labels = np.full(batch.metrics.shape[:2] + (nvar,), -1, np.int32)
            for i, col in enumerate(present):
                labels[..., var_of_column.index(col)] = batch.labels[..., i]
            m, lab = _pad_time(batch.metrics, labels)
            yield Chunk(m, batch.lengths, lab if present else None)

    return chunks
