"""The evaluation protocol of the paper (section V) with the visibility split of issue #10.

Folds: k-fold over videos, fixed by a seed: the names in a seeded random order, cut into k nearly equal
consecutive parts; part i is fold i's test set, the other videos its training set, so each video is in exactly
one test fold.

Accuracy (the paper's): for each pair of Table I (subject, object), correct steps / all its labelled steps, in
percent; then the mean over pairs. A step without a predicted label counts as wrong; QTC is correct only when
the whole label (all three symbols) is. This is `qsr_kinematics.pipeline.evaluation` with per="pair",
missing="wrong" (frames stand in for times in its row key).

Visibility: a step is "seen" when both objects of its pair are seen in that frame by the reference perception
(`observations.both_seen`), else "unseen". The accuracies of each subset are means over the pairs that have
steps in it, so the accuracy over all steps is the share-weighted mean of the seen and unseen ones per pair,
not of the subset means. share = the subset's steps / all steps (over all pairs).

The predictions table (what the figures read), one row per estimator, mode, fold and step:
  estimator, mode ("filter" | "smooth"), fold, sequence, frame, subject, object, rcc, qtc, qdc,
  rcc_true, qtc_true, qdc_true, both_seen (bool)
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence

import numpy as np
import pandas as pd

from qsr_kinematics.errors import QSRKError

from .estimators import LABELS
from .observations import both_seen

KEY = ["sequence", "frame", "subject", "object"]
PREDICTION_TABLE_COLUMNS = ("estimator", "mode", "fold", *KEY, *LABELS, *(f"{c}_true" for c in LABELS),
                            "both_seen")
SUBSETS = ("all", "seen", "unseen")


def kfold(names: Sequence[str], folds: int = 5, seed: int = 0) -> list[list[str]]:
    """The test videos of each fold [folds][~len(names) / folds] (see the module docstring)."""
    names = list(names)
    if not isinstance(folds, (int, np.integer)) or isinstance(folds, bool) or folds < 2:
        raise QSRKError(f"folds: expected an integer >= 2, got {folds!r}")
    if len(set(names)) != len(names):
        raise QSRKError(f"videos: expected distinct names, got {names}")
    if len(names) < folds:
        raise QSRKError(f"folds: {folds} folds need at least {folds} videos (one test video per fold), got "
                        f"{len(names)} videos; render more videos (--videos) or use fewer folds (--folds)")
    order = np.random.default_rng(seed).permutation(len(names))
    return [[names[i] for i in part] for part in np.array_split(order, folds)]


def kfold_splits(names: Sequence[str], folds: int = 5, seed: int = 0) -> list[tuple[list[str], list[str]]]:
    """(training videos, test videos) of each fold."""
    tests = kfold(names, folds, seed)
    return [([n for n in names if n not in set(test)], test) for test in tests]


def prediction_rows(estimator: str, mode: str, fold: int, predictions: pd.DataFrame,
                    reference: pd.DataFrame) -> pd.DataFrame:
    """The predictions table's rows of one estimator run: every step of the reference table (the test videos'
    perceived metrics, with the exact labels and since_seen_* columns), its prediction ("" where none)."""
    missing = [c for c in (*KEY, *LABELS) if c not in predictions.columns]
    if missing:
        raise QSRKError(f"estimator {estimator!r}: predictions: missing column(s) {missing}, expected "
                        f"{[*KEY, *LABELS]}")
    if predictions.duplicated(KEY).any():
        row = predictions[predictions.duplicated(KEY)].iloc[0]
        raise QSRKError(f"estimator {estimator!r}: predictions: duplicate row for {dict(row[KEY])}")
    truth = reference[KEY].copy()
    for c in LABELS:
        truth[f"{c}_true"] = reference[c].fillna("").astype(str)
    truth["both_seen"] = both_seen(reference)
    out = truth.merge(predictions[[*KEY, *LABELS]], on=KEY, how="left", validate="one_to_one")
    for c in LABELS:
        out[c] = out[c].astype(object).where(out[c].notna(), "").astype(str)
    out.insert(0, "fold", fold)
    out.insert(0, "mode", mode)
    out.insert(0, "estimator", estimator)
    return out[list(PREDICTION_TABLE_COLUMNS)]


def pair_accuracy(rows: pd.DataFrame) -> dict[str, float]:
    """Percent per label column of one estimator's predictions-table rows (the module docstring's accuracy);
    NaN where no row is labelled."""
    from qsr_kinematics.pipeline import evaluation

    out = {}
    for c in LABELS:
        labelled = rows[f"{c}_true"] != ""
        if not labelled.any():
            out[c] = float("nan")
            continue
        pred = rows.loc[labelled, ["sequence", "frame", "subject", "object", c]].rename(columns={"frame": "t"})
        truth = rows.loc[labelled, ["sequence", "frame", "subject", "object", f"{c}_true"]].rename(
            columns={"frame": "t", f"{c}_true": c})
        out[c] = evaluation(pred, truth, [c], per="pair", missing="wrong").accuracy[c]
    return out


def subset_rows(rows: pd.DataFrame, subset: str) -> pd.DataFrame:
    if subset == "all":
        return rows
    if subset == "seen":
        return rows[rows["both_seen"]]
    if subset == "unseen":
        return rows[~rows["both_seen"]]
    raise QSRKError(f"subset: expected one of {list(SUBSETS)}, got {subset!r}")


def fold_scores(predictions: pd.DataFrame) -> pd.DataFrame:
    """Per estimator, mode, fold and subset: share (of the run's steps) and the accuracies rcc, qtc, qdc."""
    records = []
    for (est, mode, fold), rows in predictions.groupby(["estimator", "mode", "fold"], sort=False):
        for subset in SUBSETS:
            part = subset_rows(rows, subset)
            acc = pair_accuracy(part) if len(part) else dict.fromkeys(LABELS, float("nan"))
            records.append({"estimator": est, "mode": mode, "fold": fold, "subset": subset,
                            "share": len(part) / len(rows), **acc})
    return pd.DataFrame(records, columns=["estimator", "mode", "fold", "subset", "share", *LABELS])


def summarize(scores: pd.DataFrame) -> pd.DataFrame:
    """Mean and spread (sample standard deviation; NaN for one fold) over folds of fold_scores, per estimator,
    mode and subset: columns estimator, mode, subset, folds, share, rcc, qtc, qdc, rcc_std, qtc_std, qdc_std."""
    cols = ["share", *LABELS]
    grouped = scores.groupby(["estimator", "mode", "subset"], sort=False)
    mean = grouped[cols].mean()
    std = grouped[list(LABELS)].std(ddof=1).add_suffix("_std")
    folds = grouped["fold"].nunique().rename("folds")
    return pd.concat([folds, mean, std], axis=1).reset_index()


def run_folds(estimators: Sequence, splits: Sequence[tuple[Sequence[str], Sequence[str]]],
              videos: Callable[[str, str], object], reference: str,
              progress: bool = True) -> tuple[pd.DataFrame, dict, dict]:
    """Fit each estimator on each fold's training videos and predict its test videos in each of its modes.

    videos(source, name) -> the VideoData of a video as perceived by source ("exact" reads VideoData.exact, so
    any perception's VideoData serves it); reference: the perception whose metric table defines the steps,
    the truth and the visibility of every row. An estimator whose fit returns None predicts each test set once.
    Returns (predictions table, {estimator: fitted of fold 0},
    {"fit": {estimator: seconds}, "predict": {estimator: seconds}} summed over folds)."""
    from tqdm import tqdm

    tables, fitted0 = [], {}
    seconds = {"fit": {}, "predict": {}}
    # fit() returning None means nothing was learned, so the predictions depend on the test videos alone: made
    # once per test set (Table III tests every fold on the same set-B videos)
    untrained: dict[tuple, pd.DataFrame] = {}
    bar = tqdm(total=len(splits) * len(estimators), unit="fit", desc="folds x estimators", disable=not progress)
    try:
        for fold, (train, test) in enumerate(splits):
            reference_table = pd.concat([videos(reference, n).metrics for n in test], ignore_index=True)
            for est in estimators:
                source = est.source if est.source != "exact" else reference
                t0 = time.perf_counter()
                fitted = est.fit([videos(source, n) for n in train])
                t1 = time.perf_counter()
                for mode in getattr(est, "modes", ("filter",)):
                    key = (est.name, mode, tuple(test))
                    if fitted is None and key in untrained:
                        pred = untrained[key]
                    else:
                        pred = est.predict(fitted, [videos(source, n) for n in test], mode)
                        if fitted is None:
                            untrained[key] = pred
                    tables.append(prediction_rows(est.name, mode, fold, pred, reference_table))
                t2 = time.perf_counter()
                seconds["fit"][est.name] = seconds["fit"].get(est.name, 0.0) + t1 - t0
                seconds["predict"][est.name] = seconds["predict"].get(est.name, 0.0) + t2 - t1
                if fold == 0:
                    fitted0[est.name] = fitted
                bar.update(1)
            jax = sys.modules.get("jax")  # only if an estimator used it (Thresholds alone never import it)
            if jax is not None:
                # each compiled function holds memory maps; a table's folds x estimators of fits with new
                # shapes ran out of them (vm.max_map_count) before the last fold: start every fold afresh
                jax.clear_caches()
    finally:
        bar.close()
    return pd.concat(tables, ignore_index=True), fitted0, seconds
