"""The experiment figures (PNG), from the predictions table and a fitted model.

predictions (the harness' predictions.parquet): one row per estimator, mode, fold and pair-step, columns
  estimator, mode ("filter" | "smooth"), fold, sequence, frame, subject, object, rcc, qtc, qdc,
  rcc_true, qtc_true, qdc_true, both_seen (bool).
Accuracy is the paper's: per pair of Table I, correct steps / scored steps (a step is scored where the truth
has a label, e.g. not QTC's first step; an empty prediction is wrong), in percent.

Each function draws one PNG at `path` (Matplotlib's object API, Agg: no display, no pyplot state) and returns
the numbers it plotted, so that tests and tables can check them.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from experiments.estimators.tracks import check_columns
from experiments.protocol import PREDICTION_TABLE_COLUMNS
from perception.pairs import PAPER_PAIRS
from qsr_kinematics.calculi import QDC_LABELS, QTC27, RCC5
from qsr_kinematics.errors import QSRKError
from qsr_kinematics.outputs import atomic_output

CALCULI = ("rcc", "qtc", "qdc")
TITLES = {"rcc": "RCC-5", "qtc": "QTC", "qdc": "QDC"}
LABELS = {"rcc": RCC5, "qtc": QTC27, "qdc": QDC_LABELS}
NONE = "(none)"   # the confusion column of steps without a prediction (an object unseen)
PREDICTION_COLUMNS = PREDICTION_TABLE_COLUMNS  # what the harness writes as predictions.parquet


def check_predictions(predictions: pd.DataFrame) -> pd.DataFrame:
    return check_columns(predictions, PREDICTION_COLUMNS, "predictions")


def _filtered(predictions: pd.DataFrame, mode: str = "filter") -> pd.DataFrame:
    rows = check_predictions(predictions)
    rows = rows[rows["mode"] == mode].copy()
    if rows.empty:
        raise QSRKError(f"predictions: column 'mode': expected rows with mode {mode!r}, got modes "
                        f"{sorted(set(predictions['mode']))}")
    labels = [*CALCULI, *(f"{c}_true" for c in CALCULI)]
    rows[labels] = rows[labels].astype(object).where(rows[labels].notna(), "").astype(str)  # missing = ""
    return rows


def _save(fig: Figure, path: str | os.PathLike) -> Path:
    """Write the PNG through atomic_output: an interruption leaves no half-written figure."""
    path = Path(path)
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    return path


def pair_accuracies(predictions: pd.DataFrame, mode: str = "filter") -> dict[str, pd.DataFrame]:
    """calculus -> accuracy (percent) [pairs x estimators]: rows the pairs present, in Table I order
    ("subject-object"), columns the estimators in order of appearance; steps pooled over folds and videos."""
    rows = _filtered(predictions, mode)
    estimators = list(dict.fromkeys(rows["estimator"]))
    present = set(zip(rows["subject"], rows["object"], strict=True))
    pairs = [p for p in PAPER_PAIRS if p in present] + sorted(present - set(PAPER_PAIRS))
    out = {}
    for c in CALCULI:
        scored = rows[rows[f"{c}_true"].astype(str) != ""]
        correct = (scored[c].astype(str) == scored[f"{c}_true"].astype(str)).astype(float)
        acc = correct.groupby([scored["subject"], scored["object"], scored["estimator"]]).mean() * 100
        table = acc.unstack("estimator").reindex(index=pd.MultiIndex.from_tuples(pairs), columns=estimators)
        table.index = [f"{s}-{o}" for s, o in pairs]
        out[c] = table
    return out


def pair_accuracy_bars(predictions: pd.DataFrame, path: str | os.PathLike, mode: str = "filter"
                       ) -> dict[str, pd.DataFrame]:
    """Grouped bars of each estimator's accuracy per Table I pair, one panel per calculus; returns
    pair_accuracies (the plotted heights)."""
    tables = pair_accuracies(predictions, mode)
    first = tables["rcc"]
    n_pairs, n_est = first.shape
    fig = Figure(figsize=(max(10, 0.6 * n_pairs + 3), 9), layout="constrained")
    axes = fig.subplots(3, 1, sharex=True)
    width = 0.8 / max(n_est, 1)
    x = np.arange(n_pairs)
    for ax, c in zip(axes, CALCULI, strict=True):
        for j, est in enumerate(first.columns):
            ax.bar(x + (j - (n_est - 1) / 2) * width, tables[c][est].to_numpy(), width, label=est)
        ax.set_ylabel(f"{TITLES[c]} accuracy (%)")
        ax.set_ylim(0, 100)
        ax.grid(axis="y", alpha=0.3)
    handles, names = axes[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="outside upper center", ncol=min(n_est, 6), fontsize=9)
    axes[0].set_title(f"Accuracy per Table I pair ({mode}; an empty prediction counts as wrong)")
    axes[-1].set_xticks(x, first.index, rotation=60, ha="right", fontsize=8)
    _save(fig, path)
    return tables


def confusion(predictions: pd.DataFrame, estimator: str = "QSRNet", mode: str = "filter"
              ) -> dict[str, pd.DataFrame]:
    """calculus -> row-normalised confusion [true labels x (predicted labels + NONE)] of one estimator: row
    i, column j = the share of the scored steps with true label i that got label j (NONE: no label); a true
    label that never occurs has a row of NaN."""
    rows = _filtered(predictions, mode)
    rows = rows[rows["estimator"] == estimator]
    if rows.empty:
        raise QSRKError(f"estimator: expected one of {sorted(set(predictions['estimator']))}, got {estimator!r}")
    out = {}
    for c in CALCULI:
        labels = list(LABELS[c])
        true = rows[f"{c}_true"].astype(str)
        pred = rows[c].astype(str).replace("", NONE)
        scored = true != ""
        counts = pd.crosstab(true[scored], pred[scored]).reindex(index=labels, columns=[*labels, NONE],
                                                                 fill_value=0)
        total = counts.sum(axis=1).replace(0, np.nan)
        out[c] = counts.div(total, axis=0)
    return out


def confusion_matrices(predictions: pd.DataFrame, path: str | os.PathLike, estimator: str = "QSRNet",
                       mode: str = "filter") -> dict[str, pd.DataFrame]:
    """Heat maps of `confusion` (one panel per calculus); returns the plotted matrices."""
    mats = confusion(predictions, estimator, mode)
    fig = Figure(figsize=(22, 9), layout="constrained")
    axes = fig.subplots(1, 3, width_ratios=[6, 28, 6])
    for ax, c in zip(axes, CALCULI, strict=True):
        m = mats[c]
        im = ax.imshow(m.to_numpy(dtype=float), vmin=0, vmax=1, cmap="viridis", aspect="auto")
        ax.set_xticks(range(m.shape[1]), m.columns, rotation=90, fontsize=7)
        ax.set_yticks(range(m.shape[0]), m.index, fontsize=7)
        ax.set_xlabel("predicted")
        ax.set_ylabel("true")
        ax.set_title(f"{TITLES[c]} ({estimator}, {mode}; rows sum to 1)")
        if m.shape[0] <= 6:   # small matrices: print the shares
            for (i, j), v in np.ndenumerate(m.to_numpy(dtype=float)):
                if np.isfinite(v) and v >= 0.005:
                    ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=7,
                            color="black" if v > 0.6 else "white")
    fig.colorbar(im, ax=axes, shrink=0.6, label="share of the true label's steps")
    _save(fig, path)
    return mats


def pair_marginals(model, metrics: pd.DataFrame, subject: str = "hand", object: str = "bottle",
                   mode: str = "filter") -> dict[str, pd.DataFrame]:
    """variable column (rcc, qtc, qdc) -> marginals [T x labels] of one pair of one video's metric table,
    by qsr_kinematics.pipeline.predict (p(<column>=<label>) columns), indexed by the pair's frames."""
    from qsr_kinematics.pipeline import label_columns, predict

    rows = metrics[(metrics["subject"] == subject) & (metrics["object"] == object)]
    if rows.empty:
        raise QSRKError(f"metrics: expected rows of the pair ({subject}, {object}), got none")
    if rows["sequence"].nunique() != 1:
        raise QSRKError(f"metrics: expected one video, got sequences {sorted(set(rows['sequence']))}")
    rows = rows.sort_values("frame").reset_index(drop=True)
    pred = predict(model, rows, mode)
    out = {}
    for col, var in zip(label_columns(model.spec), model.spec.variables, strict=True):
        p = pred[[f"p({col}={lab})" for lab in var.labels]].to_numpy(dtype=float)
        out[col] = pd.DataFrame(p, index=rows["frame"].to_numpy(), columns=list(var.labels))
    return out


def marginals_over_time(model, metrics: pd.DataFrame, truth: pd.DataFrame, subject: str = "hand",
                        object: str = "bottle", path: str | os.PathLike = "marginals.png", mode: str = "filter"
                        ) -> dict[str, pd.DataFrame]:
    """The filtered marginals of R, Q and D over time for one pair of one test video (heat maps, labels x
    frame), the true label drawn over them (green dots; truth: the exact table with rcc, qtc, qdc by frame),
    and the frames where an object of the pair is unseen (since_seen_subject / object > 0) shaded. Returns
    pair_marginals."""
    marg = pair_marginals(model, metrics, subject, object, mode)
    rows = metrics[(metrics["subject"] == subject) & (metrics["object"] == object)].sort_values("frame")
    frames = rows["frame"].to_numpy()
    unseen = ((rows["since_seen_subject"].to_numpy() > 0) | (rows["since_seen_object"].to_numpy() > 0)
              if {"since_seen_subject", "since_seen_object"} <= set(rows.columns) else np.zeros(len(rows), bool))
    gt = truth[(truth["subject"] == subject) & (truth["object"] == object)]
    if "sequence" in gt.columns:
        gt = gt[gt["sequence"] == rows["sequence"].iloc[0]]
    gt = gt.set_index("frame").reindex(frames)
    fig = Figure(figsize=(12, 11), layout="constrained")
    axes = fig.subplots(3, 1, sharex=True, height_ratios=[5, 27, 5])
    for ax, (col, m) in zip(axes, marg.items(), strict=True):
        labels = list(m.columns)
        ax.imshow(m.to_numpy().T, aspect="auto", origin="lower", vmin=0, vmax=1, cmap="magma",
                  extent=(frames[0] - 0.5, frames[-1] + 0.5, -0.5, len(labels) - 0.5), interpolation="nearest")
        if col in gt.columns:
            index = {lab: i for i, lab in enumerate(labels)}
            y = np.array([index.get(str(v), np.nan) for v in gt[col]], dtype=float)
            ax.plot(frames, y, "o", ms=3, color="lime", mec="black", mew=0.5, label="truth")
        for k in np.flatnonzero(unseen):
            ax.axvspan(frames[k] - 0.5, frames[k] + 0.5, color="white", alpha=0.3, lw=0)
        ax.set_yticks(range(len(labels)), labels, fontsize=6 if len(labels) > 10 else 8)
        ax.set_ylabel(TITLES.get(col, col))
    axes[0].set_title(f"{subject}-{object}: {mode}ed marginals (colour), truth (green dots), "
                      "an object unseen (light bands)")
    axes[0].legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("frame")
    _save(fig, path)
    return marg


def kinematic_table(model) -> pd.DataFrame:
    """P(R' | R, Q) of a fitted qsrnet model [R x Q rows, R' columns]: the transition CPT of the variable R,
    stored as params.transitions[spec.index("R")] with shape [*parent sizes in the order of R's parents, |R|]
    (params.py); rows indexed "R | Q" (R's labels major), columns R's labels."""
    spec = model.spec
    if "R" not in spec.variable_names:
        raise QSRKError(f"model: expected a variable 'R', got variables {list(spec.variable_names)}")
    var = spec.variable("R")
    if set(var.parents) != {"R", "Q"}:
        raise QSRKError(f"model: expected R's parents (R, Q) (the kinematic CPT), got {list(var.parents)}")
    cpt = np.asarray(model.params.transitions[spec.index("R")], dtype=float)
    order = [var.parents.index("R"), var.parents.index("Q")]
    cpt = np.transpose(cpt, (*order, 2))                 # [R, Q, R']
    r_labels, q_labels = var.labels, spec.variable("Q").labels
    index = [f"{r} | {q}" for r in r_labels for q in q_labels]
    return pd.DataFrame(cpt.reshape(-1, len(r_labels)), index=index, columns=list(r_labels))


def kinematic_cpt(model, path: str | os.PathLike) -> pd.DataFrame:
    """Heat map of kinematic_table: one panel per previous R, rows Q, columns R'; returns the table."""
    table = kinematic_table(model)
    spec = model.spec
    r_labels, q_labels = spec.variable("R").labels, spec.variable("Q").labels
    values = table.to_numpy().reshape(len(r_labels), len(q_labels), len(r_labels))
    fig = Figure(figsize=(3 * len(r_labels) + 1.5, 8.5), layout="constrained")
    axes = fig.subplots(1, len(r_labels), sharey=True)
    for ax, r, block in zip(np.atleast_1d(axes), r_labels, values, strict=True):
        im = ax.imshow(block, vmin=0, vmax=1, cmap="viridis", aspect="auto")
        ax.set_xticks(range(len(r_labels)), r_labels, fontsize=8)
        ax.set_title(f"R = {r}")
        ax.set_xlabel("R'")
    np.atleast_1d(axes)[0].set_yticks(range(len(q_labels)), q_labels, fontsize=7)
    np.atleast_1d(axes)[0].set_ylabel("Q (q1, q2, q3)")
    fig.suptitle("Kinematic CPT P(R' | R, Q)")
    fig.colorbar(im, ax=axes, shrink=0.7, label="probability")
    _save(fig, path)
    return table


def sweep_accuracy(summary: pd.DataFrame, title: str, path: str | os.PathLike) -> dict[str, pd.DataFrame]:
    """A sweep's accuracies against its conditions, one panel per calculus: per estimator (filtered) a line
    over all steps and a dashed one over the steps where both objects are seen, and the seen share in a fourth
    panel. summary: experiments.tables' sweep summary (condition, estimator, mode, subset, share, rcc, qtc, qdc).
    Returns calculus -> accuracy [conditions x estimators] of all steps, and "seen_share" [conditions]."""
    check_columns(summary, ("condition", "estimator", "mode", "subset", "share", *CALCULI), "summary")
    rows = summary[summary["mode"] == "filter"]
    conditions = list(dict.fromkeys(rows["condition"]))
    estimators = list(dict.fromkeys(rows["estimator"]))

    def table(subset, column):
        part = rows[rows["subset"] == subset]
        return part.pivot(index="condition", columns="estimator", values=column).reindex(
            index=conditions, columns=estimators)

    fig = Figure(figsize=(15, 3.8), layout="constrained")
    axes = fig.subplots(1, 4)
    x = np.arange(len(conditions))
    out = {}
    for ax, c in zip(axes, CALCULI, strict=False):
        every, seen = table("all", c), table("seen", c)
        for i, est in enumerate(estimators):
            colour = f"C{i}"
            ax.plot(x, every[est], "o-", color=colour, label=est)
            ax.plot(x, seen[est], "s--", color=colour, alpha=0.6, label=f"{est} (seen)")
        ax.set_title(TITLES[c])
        ax.set_xticks(x, conditions)
        ax.set_ylabel("accuracy (%)")
        ax.grid(alpha=0.3)
        out[c] = every
    share = table("seen", "share").iloc[:, 0] * 100
    axes[3].bar(x, share, color="0.6")
    axes[3].set_xticks(x, conditions)
    axes[3].set_ylim(0, 100)
    axes[3].set_title("steps with both objects seen (%)")
    axes[0].legend(fontsize=7, loc="lower left")
    fig.suptitle(title + " (solid: all steps; dashed: both objects seen)")
    _save(fig, path)
    out["seen_share"] = share
    return out
