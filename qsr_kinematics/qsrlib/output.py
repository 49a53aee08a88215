"""Output of a QSRResult: QSRlib's string format (to diff against QSRlib runs) and a label-column DataFrame."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING

import numpy as np

from .relations import QSRResult

if TYPE_CHECKING:
    import pandas as pd


def to_qsrlib_strings(result: QSRResult) -> list[str]:
    """QSRlib's lines "t,a,b,{'calc': 'relation'}", one per row, in the result's order."""
    names, calc = result.names, result.calculus
    # Everything after the stamp depends only on (pair, label): build that table once, then one
    # concatenation per row.
    tail = np.array([[f",{names[i]},{names[j]},{{'{calc}': '{lab}'}}" for lab in result.labels]
                     for i, j in result.pairs.tolist()], dtype=object).reshape(len(result.pairs), len(result.labels))
    return (result.stamp + tail[result.pair, result.code]).tolist()


def to_qsrlib_json(result: QSRResult) -> str:
    """The JSON list of QSRlib strings (what `qsrk qsrlib` prints), exactly as json.dumps writes it."""
    strings = to_qsrlib_strings(result)
    # The strings are made of the object names, the calculus, its labels, stamps (digits, '.', '-', 'e', 'n',
    # 'a', 'i', 'f') and ",{}': ". When none of those needs a JSON escape, joining them gives json.dumps's
    # text, 20x faster than its per-character escaping.
    parts = (*result.names, result.calculus, *result.labels)
    if all(_needs_no_escape(p) for p in parts):
        return '["' + '", "'.join(strings) + '"]' if strings else "[]"
    return json.dumps(strings)


def _needs_no_escape(text: str) -> bool:
    """json.dumps writes `text` between quotes unchanged: printable ASCII without '"' or '\\'."""
    return text.isascii() and text.isprintable() and '"' not in text and "\\" not in text


def to_frame(result: QSRResult, sequence: str = "qsrlib") -> pd.DataFrame:
    """Label columns: sequence, t, index, subject, object, <calculus> (QSRlib's labels), one row per result row.

    t is the timestamp of the (later) frame; NaN for QTC states inserted by validation. index is the frame
    (1-based) or, for QTC, the position in the pair's chain.
    """
    import pandas as pd  # only here: the QSRlib text output must not pay for pandas

    return pd.DataFrame({
        "sequence": np.full(len(result), sequence, dtype=object),
        "t": result.t.astype(float),
        "index": result.index.astype(np.int64),
        "subject": result.subject.astype(str),
        "object": result.object.astype(str),
        result.calculus: result.relation.astype(str),
    })
