"""Mapping QSRlib results to the label columns of the project's DBN (rcc, qtc, qdc; see calculi.py).

  QSRlib                         project column / labels
  rcc8 dc, ec / rcc5 dr          rcc  DC
  rcc8 po / rcc5 po              rcc  PO
  rcc8 eq / rcc5 eq              rcc  EQ
  rcc8 tpp, ntpp / rcc5 pp       rcc  PP
  rcc8 tppi, ntppi / rcc5 ppi    rcc  PPi
  rcc4, rcc2                     not mapped (rcc4 merges ec into po and eq into pp; rcc2 merges all contact)
  qtcbs / qtccs symbol 1, 2      qtc  q1, q2 (subject's / object's motion w.r.t. the other's previous centre)
  (not in QSRlib)                qtc  q3 = sign of the centre-distance change, same dead zone q
  qtccs symbols 3, 4 (sides)     not mapped (the project's QTC has no side symbols)
  argd label                     qdc  the label itself, which must be one of QDC_LABELS
QTC maps only frame-aligned results (validate off, collapse off): the project labels every frame.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..calculi import QDC_BOUNDARIES, QDC_LABELS
from ..errors import QSRKError
from .output import to_frame
from .qtc import SYMBOLS
from .relations import QSRResult

RCC_TO_PROJECT = {
    "rcc8": {"dc": "DC", "ec": "DC", "po": "PO", "eq": "EQ", "tpp": "PP", "ntpp": "PP", "tppi": "PPi",
             "ntppi": "PPi"},
    "rcc5": {"dr": "DC", "po": "PO", "eq": "EQ", "pp": "PP", "ppi": "PPi"},
}


def project_qdc_argd() -> dict[str, float]:
    """argd thresholds with the project's QDC labels and boundaries (the last label open-ended).

    argd's intervals are (b[i-1], b[i]], the project's [b[i-1], b[i]): they differ only at a boundary.
    """
    return dict(zip(QDC_LABELS, (*QDC_BOUNDARIES, float("inf")), strict=True))


def to_project_labels(result: QSRResult, sequence: str = "qsrlib") -> pd.DataFrame:
    """DataFrame sequence, t, subject, object and the project's label column (rcc, qtc or qdc) of `result`."""
    df = to_frame(result, sequence).drop(columns=["index", result.calculus])
    rel = np.asarray(result.relation, dtype=object)
    calc = result.calculus
    if calc in RCC_TO_PROJECT:
        df["rcc"] = [RCC_TO_PROJECT[calc][r] for r in rel]
    elif calc in ("qtcbs", "qtccs"):
        if result.q3 is None:
            raise QSRKError(f"{calc}: expected a frame-aligned result (validate=False, no_collapse=True) to map "
                            f"to the project's per-frame qtc, got validate={result.params['validate']}, "
                            f"no_collapse={result.params['no_collapse']}")
        q12 = np.array([r[:3] for r in rel], dtype=object)  # "s1,s2" are the first three characters
        df["qtc"] = q12 + "," + SYMBOLS[result.q3.astype(np.int64) + 1]
    elif calc == "argd":
        bad = sorted(set(rel) - set(QDC_LABELS))
        if bad:
            raise QSRKError(f"argd labels: expected labels from {list(QDC_LABELS)} to map to qdc, got {bad}")
        df["qdc"] = rel
    else:
        raise QSRKError(f"calculus: expected one of rcc5, rcc8, qtcbs, qtccs, argd to map to the project's "
                        f"labels, got {calc!r} (its labels merge relations the project keeps apart)")
    return df
