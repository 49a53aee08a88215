"""The paper's Tables II-IV end to end: render the video sets, perceive them (cached), run the protocol, write.

  table2  set A, k-fold over videos: every estimator (the paper's Table II, with baselines and oracle rows)
  table3  new shapes: fold i trains on set A's training videos of fold i, tests on every set-B video
  table4  set A, k-fold: QSRNet against the comparison model (independent HMMs)
  observations  set A, k-fold: QSRNet's one joint Gaussian against factored and calculi observation models, the
                 observed visibility variable and occlusion carry-forward (issue #11)
  cameras / framerate / noise   beyond the paper, set A, k-fold, once per rendering condition: one camera against
                 two calibrated cameras (the paper's multi-camera remark), 2 / 4 / 8 / 15 Hz, and 0.5x / 1x / 2x / 4x
                 the depth sensor's noise (the same scripts and folds under every condition)

Files under the output folder:
  table.md             the paper's layout (estimator | RCC | QTC | QDC, mean ± spread over folds), smoothed rows
                       beside the filtered ones, and the visibility split
  table.csv            estimator,rcc,qtc,qdc: mean accuracy (percent) over folds, filtered (a sweep's tables
                       start with a condition column: condition,estimator,rcc,qtc,qdc; so do its other csv files)
  table_smoothed.csv   the same for the estimators with a temporal model, smoothed
  visibility.csv       estimator, subset (all / seen / unseen), share, rcc, qtc, qdc (filtered)
  folds.csv            every fold's scores (estimator, mode, fold, subset, share, rcc, qtc, qdc)
  predictions.parquet  protocol.PREDICTION_TABLE_COLUMNS
  qsrnet_fold0.npz     the QSRNet model fitted on fold 0 (qsr_kinematics.model_io)
  timings.json         wall seconds per stage (render, perceive per source, fit and predict per estimator)
  *.png                the figures (experiments.figures): pair_accuracy, confusion, marginals, kinematic_cpt
                       (a sweep: sweep.png, accuracy against the condition, and the figures of its first condition)
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from qsr_kinematics.errors import QSRKError
from qsr_kinematics.outputs import atomic_output

from .estimators import ESTIMATORS, LABELS, make_estimator
from .observations import observe_all
from .protocol import fold_scores, kfold_splits, run_folds, summarize
from .videos import ensure_videos

# The rows of Tables II / III in the paper's order, then the baselines and oracle rows of issue #10; only the
# registered ones run (estimators.ESTIMATORS).
FULL_ROWS = ("QSRNet", "Mesh model", "2-D bounding box", "QSRlib", "Thresholds", "Hold last", "QSRNet, true masks",
             "QSRNet, exact metrics", "Thresholds, exact metrics")


@dataclass(frozen=True)
class Condition:
    """One rendering condition of a sweep: its label in the tables and the rendering parameters it sets."""

    label: str
    render: dict


@dataclass(frozen=True)
class TableSpec:
    title: str
    train_set: str
    test_set: str | None   # None: k-fold within the training set
    rows: tuple[str, ...]
    conditions: tuple[Condition, ...] = ()  # a sweep: the whole protocol once per condition
    swept: str | None = None                # the rendering parameter the conditions set (its flag must be left)


# The rows of the sweeps: the point-cloud estimators that every condition changes (the box and mesh baselines
# read the first camera only; add them with --estimators), with the segmenter and with the true masks.
SWEEP_ROWS = ("QSRNet", "Thresholds", "Hold last", "QSRNet, true masks")


TABLES = {
    "table2": TableSpec("Table II: accuracy comparisons", "A", None, FULL_ROWS),
    "table3": TableSpec("Table III: accuracy comparisons using new objects", "A", "B", FULL_ROWS),
    "table4": TableSpec("Table IV: accuracy comparisons with the comparison model", "A", None,
                        ("QSRNet", "Comparison model")),
    # beyond the paper: the one joint Gaussian against observation models that follow the calculi (issue #11)
    "observations": TableSpec("Observation models and occlusion: the joint Gaussian against factored and calculi "
                              "observations, the visibility variable and carry-forward",
                              "A", None, ("QSRNet", "QSRNet, factored observations", "QSRNet, calculi observations",
                                          "QSRNet, visibility", "QSRNet, calculi observations, visibility",
                                          "QSRNet, calculi observations, visibility, two-scale noise",
                                          "QSRNet, carry-forward",
                                          "QSRNet, carry-forward, calculi observations, visibility",
                                          "QSRNet, carried both ways (offline)",
                                          "QSRNet, carried both ways (offline), calculi observations, visibility, "
                                          "two-scale noise", "QSRNet, one model per subject class",
                                          "QSRNet, calculi observations, visibility, two-scale noise, one model "
                                          "per subject class", "QSRNet, hand attached (offline)",
                                          "QSRNet, hand attached (offline), one model per subject class",
                                          "QSRNet, hand attached (offline), calculi observations, visibility, "
                                          "two-scale noise",
                                          "QSRNet, hand attached (offline), calculi observations, visibility, "
                                          "two-scale noise, one model per subject class", "Thresholds")),
    "cameras": TableSpec("Occlusion: one camera against two calibrated cameras", "A", None, SWEEP_ROWS,
                         (Condition("1 camera", {"cameras": 1}), Condition("2 cameras", {"cameras": 2})), "cameras"),
    "framerate": TableSpec("Frame rate", "A", None, SWEEP_ROWS,
                           tuple(Condition(f"{f} Hz", {"fps": float(f)}) for f in (2, 4, 8, 15)), "fps"),
    "noise": TableSpec("Depth noise (a factor on the sensor's sigma, 1 mm + 1.5 mm z^2)", "A", None, SWEEP_ROWS,
                       tuple(Condition(f"{x:g}x", {"depth_noise": x}) for x in (0.5, 1.0, 2.0, 4.0)), "depth_noise"),
}
SWEPT_FLAGS = {"cameras": "--cameras", "fps": "--fps", "depth_noise": "--depth-noise"}
OUTPUT_FILES = {"table.csv": "table", "table_smoothed.csv": "table", "visibility.csv": "table",
                "folds.csv": "table", "predictions.parquet": "table", "qsrnet_fold0.npz": "model"}
SMOOTHED = " (smoothed)"


def default_rows(table: str) -> list[str]:
    return list(TABLES[table].rows)


def reference_source(estimators) -> str:
    """The perception whose steps, truth and visibility every row is scored on: the segmenter's when any
    estimator reads it (the paper's setting), else the true masks'."""
    return "segmenter" if any(e.source.startswith("segmenter") for e in estimators) else "true-masks"


def _write_csv(df: pd.DataFrame, path: Path) -> None:
    with atomic_output(path) as tmp:
        df.to_csv(tmp, index=False, float_format="%.4f")


def _lead(summary: pd.DataFrame) -> list[str]:
    """The columns before estimator: ["condition"] in a sweep's tables, else none."""
    return ["condition"] if "condition" in summary.columns else []


def accuracy_rows(summary: pd.DataFrame, mode: str, suffix: str = "") -> pd.DataFrame:
    """[condition,] estimator, rcc, qtc, qdc (+ _std) of one mode's "all" rows, in the summary's order."""
    rows = summary[(summary["mode"] == mode) & (summary["subset"] == "all")]
    out = rows[[*_lead(summary), "estimator", *LABELS, *(f"{c}_std" for c in LABELS)]].copy()
    out["estimator"] = out["estimator"] + suffix
    return out.reset_index(drop=True)


def _cell(mean: float, std: float) -> str:
    if pd.isna(mean):
        return "-"
    return f"{mean:.2f} %" if pd.isna(std) else f"{mean:.2f} ± {std:.2f} %"


def markdown(title: str, caption: str, summary: pd.DataFrame) -> str:
    """table.md: the accuracies (filtered rows, each followed by its smoothed row), then the visibility split;
    a sweep's summary (with a condition column) gets a Condition column in both."""
    lead = _lead(summary)
    head = "".join(f"{c.capitalize()} | " for c in lead)
    bar = "---|" * len(lead)
    filtered, smoothed = accuracy_rows(summary, "filter"), accuracy_rows(summary, "smooth", SMOOTHED)
    lines = [f"# {title}", "", caption, "", f"| {head}Estimator | RCC | QTC | QDC |", f"|{bar}---|---|---|---|"]
    for _, row in filtered.iterrows():
        twins = [s for _, s in smoothed.iterrows() if s["estimator"] == row["estimator"] + SMOOTHED
                 and all(s[c] == row[c] for c in lead)]
        for r in (row, *twins):
            lines.append("| " + "".join(f"{r[c]} | " for c in lead) + f"{r['estimator']} | "
                         + " | ".join(_cell(r[c], r[f"{c}_std"]) for c in LABELS) + " |")
    lines += ["", "Steps where both objects of the pair are seen, and the others (filtered):", "",
              f"| {head}Estimator | steps | share | RCC | QTC | QDC |", f"|{bar}---|---|---|---|---|---|"]
    vis = summary[summary["mode"] == "filter"]
    for _, r in vis.iterrows():
        lines.append("| " + "".join(f"{r[c]} | " for c in lead) + f"{r['estimator']} | {r['subset']} | "
                     f"{100 * r['share']:.1f} % | " + " | ".join(_cell(r[c], r[f"{c}_std"]) for c in LABELS) + " |")
    return "\n".join(lines) + "\n"


def check_table_outputs(out: Path, inputs: dict[str, Path]) -> None:
    """Before any work: the output folder is none of the input folders nor inside one, exists (made here), and
    none of its files would overwrite an input (outputs.check_outputs, the rendered video folders included)."""
    from qsr_kinematics.outputs import Output, check_outputs

    real = out.resolve()
    for flag, folder in inputs.items():
        folder = folder.resolve()
        if real.is_relative_to(folder):
            raise QSRKError(f"--out: expected a folder outside {flag} {str(folder)!r}, got {str(out)!r}")
    out.mkdir(parents=True, exist_ok=True)
    data = inputs["--data"]
    videos = [v for v in data.glob("*/*") if v.is_dir()] if data.is_dir() else []
    check_outputs([Output("--out", out / name, kind) for name, kind in OUTPUT_FILES.items()], videos=videos)
    for name in ("table.md", "timings.json"):
        if (out / name).is_dir():
            raise QSRKError(f"--out: expected {name} to be a file name, got the folder {str(out / name)!r}")


def check_table_args(table: str, videos: int, folds: int, jobs: int, rows: list[str]) -> None:
    """QSRKError naming the flag, the expected and the actual value."""
    if table not in TABLES:
        raise QSRKError(f"table: expected one of {list(TABLES)}, got {table!r}")
    for flag, value, low in (("--videos", videos, 1), ("--folds", folds, 2), ("--jobs", jobs, 1)):
        if not isinstance(value, int) or isinstance(value, bool) or value < low:
            raise QSRKError(f"{flag}: expected an integer >= {low}, got {value!r}")
    if videos < folds:
        raise QSRKError(f"--folds: {folds} folds need at least {folds} videos (one test video per fold), got "
                        f"--videos {videos}; render more videos or use fewer folds")
    unknown = [r for r in rows if r not in ESTIMATORS]
    if unknown or not rows:
        raise QSRKError(f"--estimators: expected names of {list(ESTIMATORS)}, got {rows!r}")


RENDER_DEFAULTS = {"cameras": 1, "fps": 4.0, "depth_noise": 1.0}


def run_table(table: str, out, videos: int = 20, folds: int = 5, seed: int = 0, jobs: int = 1, cache=None,
              data=None, rows: list[str] | None = None, duration: float = 30.0, fps: float = 4.0,
              width: int = 640, height: int = 480, cameras: int = 1, depth_noise: float = 1.0,
              progress: bool = True, scheduler=None) -> dict:
    """Run one table (see the module docstring) and write its files under `out`; returns a summary dict
    (summary DataFrame, timings, paths). cache / data: the perception cache and the rendered videos (default
    <out>/../cache and <out>/../videos, shared by the tables); scheduler: perceive on a Dask scheduler
    (perception.parallel.map_videos: "local" or an address) instead of `jobs` local processes. A sweep sets its
    swept parameter per condition, so that argument must be left at its default."""
    from experiments.simkitchen.dataset import check_params

    rows = default_rows(table) if rows is None else list(rows)
    check_table_args(table, videos, folds, jobs, rows)
    from perception.parallel import check_parallel

    check_parallel(jobs, scheduler, ("--jobs", "--scheduler"))
    check_params(videos, seed, "A", fps, width, height, duration, cameras, depth_noise)
    spec = TABLES[table]
    base = {"duration": duration, "fps": fps, "width": width, "height": height, "cameras": cameras,
            "depth_noise": depth_noise}
    if spec.swept is not None and base[spec.swept] != RENDER_DEFAULTS[spec.swept]:
        raise QSRKError(f"{SWEPT_FLAGS[spec.swept]}: the {table} table sets it per condition "
                        f"({', '.join(c.label for c in spec.conditions)}); expected the default "
                        f"{RENDER_DEFAULTS[spec.swept]:g}, got {base[spec.swept]!r}")
    out = Path(out)
    cache = Path(cache) if cache is not None else out.parent / "cache"
    data = Path(data) if data is not None else out.parent / "videos"
    check_table_outputs(out, {"--cache": cache, "--data": data})
    estimators = [make_estimator(r) for r in rows]
    t_start = time.perf_counter()
    runs = [(c.label, _evaluate(spec, estimators, {**base, **c.render}, videos, folds, seed, jobs, scheduler, cache,
                                data, progress)) for c in (spec.conditions or (Condition("", {}),))]

    if spec.conditions:
        predictions = pd.concat([r["predictions"].assign(condition=label) for label, r in runs], ignore_index=True)
        per_run = [(label, fold_scores(r["predictions"])) for label, r in runs]  # scored once per condition
        scores = pd.concat([sc.assign(condition=label) for label, sc in per_run], ignore_index=True)
        summary = pd.concat([summarize(sc).assign(condition=label) for label, sc in per_run], ignore_index=True)
        predictions, scores, summary = (df[["condition", *df.columns.drop("condition")]]
                                        for df in (predictions, scores, summary))
        timings = {label: r["timings"] for label, r in runs}
        conditions = "; conditions: " + ", ".join(label for label, _ in runs)
    else:
        predictions, scores = runs[0][1]["predictions"], fold_scores(runs[0][1]["predictions"])
        summary, timings, conditions = summarize(scores), runs[0][1]["timings"], ""
    first = runs[0][1]
    reference = first["reference"]
    shown = {k: v for k, v in base.items() if k != spec.swept}
    caption = (f"SimKitchen, {_split_text(spec, videos, folds)}, seed {seed}; {videos} videos of "
               f"{shown.get('duration', duration):g} s" + (f" at {shown['fps']:g} Hz" if "fps" in shown else "")
               + f", {width} x {height}" + (f", {cameras} camera(s)" if "cameras" in shown else "")
               + (f", depth noise {depth_noise:g}x" if "depth_noise" in shown else "") + conditions
               + f". Mean ± sample std over {folds} folds of the mean over pairs of per-pair accuracy; filtered "
               f"(online) unless marked smoothed. Seen: both objects of the pair seen by the {reference} perception "
               f"in that frame.")
    text = markdown(spec.title, caption, summary)
    with atomic_output(out / "predictions.parquet") as tmp:
        predictions.to_parquet(tmp, index=False)
    lead = _lead(summary)
    _write_csv(scores, out / "folds.csv")
    _write_csv(accuracy_rows(summary, "filter")[[*lead, "estimator", *LABELS]], out / "table.csv")
    _write_csv(accuracy_rows(summary, "smooth", SMOOTHED)[[*lead, "estimator", *LABELS]], out / "table_smoothed.csv")
    vis = summary[summary["mode"] == "filter"][[*lead, "estimator", "subset", "share", *LABELS]]
    _write_csv(vis, out / "visibility.csv")
    if "QSRNet" in first["fitted0"]:
        from qsr_kinematics.model_io import save_model

        save_model(first["fitted0"]["QSRNet"], out / "qsrnet_fold0.npz")
    with atomic_output(out / "table.md") as tmp:
        tmp.write_text(text)
    figures = _figures(out, first["predictions"], first["fitted0"].get("QSRNet"), first["perceived"], first["splits"])
    if spec.conditions:
        from experiments.figures import sweep_accuracy

        sweep_accuracy(summary, spec.title, out / "sweep.png")
        figures.append(str(out / "sweep.png"))
    timings["total"] = time.perf_counter() - t_start
    timings = _rounded(timings)
    with atomic_output(out / "timings.json") as tmp:
        tmp.write_text(json.dumps(timings, indent=1))
    return {"summary": summary, "text": text, "timings": timings, "figures": figures, "out": str(out),
            "reference": reference, "splits": first["splits"]}


def _evaluate(spec: TableSpec, estimators, render: dict, videos: int, folds: int, seed: int, jobs: int, scheduler,
              cache: Path, data: Path, progress: bool) -> dict:
    """The protocol under one rendering: render the sets (experiments.videos), perceive them (cached), run the
    folds. Returns predictions, fitted0 ({estimator: fitted on fold 0}), perceived (the reference perception's
    {name: VideoData}), splits, reference and timings (render, perceive, fit, predict; seconds)."""
    timings: dict = {"render": {}, "perceive": {}}
    sets = {}
    for object_set in dict.fromkeys([spec.train_set] + ([spec.test_set] if spec.test_set else [])):
        t0 = time.perf_counter()
        sets[object_set] = ensure_videos(data, object_set, videos, seed=seed, progress=progress, workers=jobs,
                                         **render)
        timings["render"][object_set] = time.perf_counter() - t0
    folders = [f for fs in sets.values() for f in fs]

    reference = reference_source(estimators)
    sources = sorted({e.source for e in estimators} - {"exact"} | {reference})
    perceived = {}
    for source in sources:
        t0 = time.perf_counter()
        perceived[source] = {v.name: v for v in observe_all(folders, source, cache, jobs, progress, scheduler)}
        timings["perceive"][source] = time.perf_counter() - t0

    train_names = [f.name for f in sets[spec.train_set]]
    splits = kfold_splits(train_names, folds, seed)
    if spec.test_set:
        test_names = [f.name for f in sets[spec.test_set]]
        splits = [(train, test_names) for train, _ in splits]
    predictions, fitted0, seconds = run_folds(estimators, splits, lambda s, n: perceived[s][n], reference, progress)
    timings.update(seconds)
    return {"predictions": predictions, "fitted0": fitted0, "perceived": perceived[reference], "splits": splits,
            "reference": reference, "timings": timings}


def _split_text(spec: TableSpec, videos: int, folds: int) -> str:
    if spec.test_set:
        return (f"trained on set {spec.train_set} ({folds} folds' training videos of {videos}), tested on all "
                f"{videos} set-{spec.test_set} videos")
    return f"set {spec.train_set}, {folds}-fold over {videos} videos"


def _rounded(x):
    if isinstance(x, dict):
        return {k: _rounded(v) for k, v in x.items()}
    return round(float(x), 2)


def _figures(out: Path, predictions: pd.DataFrame, model, videos: dict, splits) -> list[str]:
    """The figures of experiments.figures as PNGs under out (matplotlib: the `experiments` extra)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError as exc:
        raise QSRKError("figures need matplotlib: pip install 'qsr-kinematics[experiments]'") from exc
    from experiments import figures

    paths = []
    names = list(dict.fromkeys(predictions["estimator"]))
    shown = "QSRNet" if "QSRNet" in names else names[0]  # the confusion matrices' estimator
    for name, call in (("pair_accuracy.png", lambda p: figures.pair_accuracy_bars(predictions, p)),
                       ("confusion.png", lambda p: figures.confusion_matrices(predictions, p, shown))):
        call(out / name)
        paths.append(str(out / name))
    if model is not None:
        video = videos[splits[0][1][0]]
        figures.marginals_over_time(model, video.metrics, video.exact, "hand", "bottle", out / "marginals.png")
        figures.kinematic_cpt(model, out / "kinematic_cpt.png")
        paths += [str(out / "marginals.png"), str(out / "kinematic_cpt.png")]
    return paths
