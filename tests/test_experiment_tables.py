"""The experiments harness of issue #10: `qsrk experiment table2` end to end on three tiny SimKitchen videos, and
the protocol (folds, the paper's accuracy, the visibility split) against brute-force computations."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from experiments.estimators.thresholds import hold_last
from experiments.observations import observe_all, observe_video, read_points, write_points
from experiments.protocol import PREDICTION_TABLE_COLUMNS, fold_scores, kfold, kfold_splits, pair_accuracy
from qsr_kinematics.cli import main
from qsr_kinematics.errors import QSRKError

ROWS = ["QSRNet", "Mesh model", "2-D bounding box", "QSRlib", "Thresholds", "Hold last", "Thresholds, exact metrics"]
TINY = ["--videos", "3", "--folds", "3", "--duration", "6", "--fps", "2", "--width", "320", "--height", "240",
        "--no-progress"]


def _run(root, out):
    args = ["experiment", "table2", *TINY, "--out", str(root / out), "--data", str(root / "videos"),
            "--cache", str(root / "cache"), "--estimators", *ROWS]
    assert main(args) == 0
    return root / out


def _mtimes(folder):
    return {p: p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two runs of table2 on the same videos and cache: (first output, second output, mtimes before the
    second run, mtimes after it) of the cache and video files."""
    root = tmp_path_factory.mktemp("experiment")
    first = _run(root, "first")
    before = {**_mtimes(root / "cache"), **_mtimes(root / "videos")}
    second = _run(root, "second")
    after = {**_mtimes(root / "cache"), **_mtimes(root / "videos")}
    return first, second, before, after


def test_table_files_have_the_columns_and_rows(runs):
    out = runs[0]
    table = pd.read_csv(out / "table.csv")
    assert list(table.columns) == ["estimator", "rcc", "qtc", "qdc"] and list(table["estimator"]) == ROWS
    values = table[["rcc", "qtc", "qdc"]].to_numpy()
    assert np.isfinite(values).all() and (values >= 0).all() and (values <= 100).all()
    for png in ("pair_accuracy.png", "confusion.png", "marginals.png", "kinematic_cpt.png"):
        assert (out / png).stat().st_size > 10_000, png
    smoothed = pd.read_csv(out / "table_smoothed.csv")
    assert list(smoothed["estimator"]) == ["QSRNet (smoothed)"]  # the only row with a temporal model
    pred = pd.read_parquet(out / "predictions.parquet")
    assert tuple(pred.columns) == PREDICTION_TABLE_COLUMNS and pred["both_seen"].dtype == bool
    assert set(pred["mode"]) == {"filter", "smooth"} and set(pred.loc[pred["mode"] == "smooth", "estimator"]) == {
        "QSRNet"}
    # every step of every test video is predicted once per estimator and mode: 3 videos x 12 frames x 20 pairs
    assert (pred.groupby(["estimator", "mode"]).size() == 3 * 12 * 20).all()
    text = (out / "table.md").read_text()
    assert "| QSRNet (smoothed) |" in text and "| Hold last | unseen |" in text
    from qsr_kinematics.model_io import load_model

    assert load_model(out / "qsrnet_fold0.npz").spec.name == "qsrnet"


def test_thresholds_on_exact_metrics_are_exact_on_qtc_and_qdc(runs):
    # the ground truth's QTC and QDC are the calculi's thresholds of the exact metrics
    row = pd.read_csv(runs[0] / "table.csv").set_index("estimator").loc["Thresholds, exact metrics"]
    assert row["qtc"] == pytest.approx(100.0) and row["qdc"] == pytest.approx(100.0)


def test_thresholds_score_zero_on_unseen_steps_and_hold_last_equals_them_on_seen_ones(runs):
    pred = pd.read_parquet(runs[0] / "predictions.parquet")
    seen = pred[pred["both_seen"]]
    a, b = (seen[seen["estimator"] == e].set_index(["fold", "sequence", "frame", "subject", "object"])
            for e in ("Thresholds", "Hold last"))
    pd.testing.assert_frame_equal(a[["rcc", "qtc", "qdc"]], b[["rcc", "qtc", "qdc"]])
    vis = pd.read_csv(runs[0] / "visibility.csv").set_index(["estimator", "subset"])
    assert (vis.loc[("Thresholds", "unseen"), ["rcc", "qtc", "qdc"]] == 0).all()  # NaN metrics: no label
    np.testing.assert_allclose(vis.loc[("Hold last", "seen"), ["rcc", "qtc", "qdc"]].to_numpy(float),
                               vis.loc[("Thresholds", "seen"), ["rcc", "qtc", "qdc"]].to_numpy(float))


def _brute_pair_accuracy(rows: pd.DataFrame, c: str) -> pd.Series:
    """Per (subject, object): correct / labelled steps in percent, by a plain loop."""
    out = {}
    for key, g in rows.groupby(["subject", "object"]):
        labelled = [(p, t) for p, t in zip(g[c], g[f"{c}_true"], strict=True) if t != ""]
        if labelled:
            out[key] = 100.0 * sum(p == t for p, t in labelled) / len(labelled)
    return pd.Series(out, dtype=float)


def test_visibility_shares_sum_to_one_and_all_is_the_share_weighted_mean_per_pair(runs):
    out = runs[0]
    vis = pd.read_csv(out / "visibility.csv")
    shares = vis[vis["subset"] != "all"].groupby("estimator")["share"].sum()
    np.testing.assert_allclose(shares.to_numpy(), 1.0)
    table = pd.read_csv(out / "table.csv").set_index("estimator")
    pred = pd.read_parquet(out / "predictions.parquet")
    for est in ROWS:
        rows = pred[(pred["estimator"] == est) & (pred["mode"] == "filter")]
        for c in ("rcc", "qtc", "qdc"):
            per_fold = []
            for _, f in rows.groupby("fold"):
                acc_all = _brute_pair_accuracy(f, c)
                per_fold.append(acc_all.mean())
                seen, unseen = _brute_pair_accuracy(f[f["both_seen"]], c), _brute_pair_accuracy(f[~f["both_seen"]], c)
                # per pair: all = s * seen + (1 - s) * unseen, s the pair's share of labelled seen steps
                for pair, a in acc_all.items():
                    g = f[(f["subject"] == pair[0]) & (f["object"] == pair[1]) & (f[f"{c}_true"] != "")]
                    s = g["both_seen"].mean()
                    mix = (s * seen.get(pair, 0.0) if s > 0 else 0.0) + ((1 - s) * unseen.get(pair, 0.0) if s < 1
                                                                         else 0.0)
                    assert a == pytest.approx(mix)
            # the table is the mean over folds of the mean over pairs
            assert table.loc[est, c] == pytest.approx(np.mean(per_fold), abs=1e-3)


def test_every_video_is_in_exactly_one_test_fold(runs):
    pred = pd.read_parquet(runs[0] / "predictions.parquet")
    for _, rows in pred.groupby(["estimator", "mode"]):
        folds_of = rows.groupby("sequence")["fold"].unique()
        assert len(folds_of) == 3 and all(len(f) == 1 for f in folds_of)
        assert sorted(f[0] for f in folds_of) == [0, 1, 2]


def test_a_second_run_reuses_the_videos_and_the_perception_cache(runs):
    first, second, before, after = runs
    assert before == after  # nothing rendered or perceived again, no cache file rewritten
    assert any(p.name == "metrics.parquet" for p in before) and any(p.name == "points.npz" for p in before)
    pd.testing.assert_frame_equal(pd.read_csv(first / "table.csv"), pd.read_csv(second / "table.csv"))


def test_a_sweep_runs_the_protocol_per_condition_and_its_default_condition_is_the_plain_table(runs, capsys):
    first = runs[0]
    root = first.parent
    out = root / "cameras"
    rows = ["Thresholds", "Hold last"]
    assert main(["experiment", "cameras", *TINY, "--out", str(out), "--data", str(root / "videos"),
                 "--cache", str(root / "cache"), "--estimators", *rows]) == 0
    capsys.readouterr()
    table = pd.read_csv(out / "table.csv")
    assert list(table.columns) == ["condition", "estimator", "rcc", "qtc", "qdc"]
    assert list(table["condition"]) == ["1 camera"] * 2 + ["2 cameras"] * 2
    # the one-camera condition is table2 on the same videos and perception cache, number for number
    plain = pd.read_csv(first / "table.csv").set_index("estimator").loc[rows].reset_index()
    one = table[table["condition"] == "1 camera"].drop(columns="condition").reset_index(drop=True)
    pd.testing.assert_frame_equal(one, plain)
    # the two-camera videos are their own set (and cache), with both cameras' folders
    two = sorted((root / "videos").glob("A_*_2cam"))
    assert len(two) == 1 and all((v / "cam1" / "camera.json").is_file() for v in two[0].glob("simkitchen_*"))
    caches = {p.name for p in next((root / "cache").glob("segmenter-*")).iterdir()}
    assert caches == {two[0].name, two[0].name.removesuffix("_2cam")}
    vis = pd.read_csv(out / "visibility.csv")
    for (_, _), part in vis.groupby(["condition", "estimator"]):
        share = part.set_index("subset")["share"]
        assert share["all"] == 1.0 and abs(share["seen"] + share["unseen"] - 1.0) < 1e-4
    assert (out / "sweep.png").stat().st_size > 10_000
    assert "| Condition | Estimator | RCC | QTC | QDC |" in (out / "table.md").read_text()
    # the swept parameter's own flag is refused before any work
    assert main(["experiment", "framerate", *TINY, "--out", str(root / "fr"), "--data", str(root / "videos"),
                 "--cache", str(root / "cache")]) == 2
    assert "--fps: the framerate table sets it per condition (2 Hz, 4 Hz, 8 Hz, 15 Hz)" in capsys.readouterr().err
    assert not (root / "fr").exists()


def test_bad_arguments_are_refused_before_any_work(tmp_path, capsys):
    args = ["experiment", "table2", "--videos", "3", "--folds", "4", "--out", str(tmp_path / "o"),
            "--data", str(tmp_path / "videos"), "--cache", str(tmp_path / "cache")]
    assert main(args) == 2
    assert "--folds: 4 folds need at least 4 videos" in capsys.readouterr().err
    assert not (tmp_path / "videos").exists() and not (tmp_path / "o").exists()
    assert main([*args[:4], "--folds", "2", "--out", str(tmp_path / "o"), "--estimators", "Oracle"]) == 2
    assert "--estimators: expected names of" in capsys.readouterr().err
    inside = tmp_path / "videos" / "x"
    inside.mkdir(parents=True)
    assert main([*args[:4], "--folds", "2", "--out", str(inside), "--data", str(tmp_path / "videos")]) == 2
    assert "--out: expected a folder outside --data" in capsys.readouterr().err


def test_kfold_partitions_the_videos_by_seed():
    names = [f"v{i:02d}" for i in range(11)]
    tests = kfold(names, 5, seed=3)
    assert sorted(n for t in tests for n in t) == names  # each video in exactly one test fold
    assert sorted(len(t) for t in tests) == [2, 2, 2, 2, 3]
    assert kfold(names, 5, seed=3) == tests and kfold(names, 5, seed=4) != tests
    for train, test in kfold_splits(names, 5, seed=3):
        assert sorted(train + test) == names and not set(train) & set(test)
    with pytest.raises(QSRKError, match="5 folds need at least 5 videos.*got 4 videos"):
        kfold(names[:4], 5)
    with pytest.raises(QSRKError, match="folds: expected an integer >= 2"):
        kfold(names, 1)


def _hand_table() -> pd.DataFrame:
    """Two pairs; pair (a, b): 4 labelled steps, 3 right (one QTC differs in one symbol of three); pair (a, c):
    2 labelled RCC steps and one unlabelled, nothing right (one prediction missing); QDC all right but one
    missing prediction of (a, c)."""
    rows = [  # frame, subject, object, pred rcc, true rcc, pred qtc, true qtc, both_seen
        (0, "a", "b", "DC", "DC", "-,0,+", "-,0,+", True),
        (1, "a", "b", "PO", "PO", "-,0,+", "-,0,0", True),
        (2, "a", "b", "DC", "DC", "0,0,0", "0,0,0", False),
        (3, "a", "b", "PO", "DC", "0,0,0", "0,0,0", False),
        (0, "a", "c", "", "DC", "", "+,+,+", False),
        (1, "a", "c", "PO", "DC", "0,0,0", "-,-,-", True),
        (2, "a", "c", "PO", "", "0,0,0", "", True),
    ]
    df = pd.DataFrame(rows, columns=["frame", "subject", "object", "rcc", "rcc_true", "qtc", "qtc_true",
                                     "both_seen"])
    df["qdc"], df["qdc_true"] = "close", "close"
    df.loc[4, "qdc"] = ""  # no prediction: wrong
    df.insert(0, "sequence", "s")
    for c, v in (("estimator", "E"), ("mode", "filter"), ("fold", 0)):
        df.insert(0, c, v)
    return df


def test_pair_accuracy_is_the_mean_over_pairs_with_whole_label_qtc():
    acc = pair_accuracy(_hand_table())
    assert acc["rcc"] == pytest.approx((3 / 4 * 100 + 0) / 2)
    assert acc["qtc"] == pytest.approx((3 / 4 * 100 + 0) / 2)  # "-,0,+" against "-,0,0" is wrong
    assert acc["qdc"] == pytest.approx((100 + 100 * 2 / 3) / 2)  # (a, c): the missing prediction is wrong


def test_fold_scores_split_by_visibility():
    scores = fold_scores(_hand_table()).set_index("subset")
    assert scores.loc["seen", "share"] == pytest.approx(4 / 7) and scores.loc["unseen", "share"] == pytest.approx(3 / 7)
    # seen: (a, b) 2 steps, both RCC right; (a, c) one labelled step, wrong -> (100 + 0) / 2
    assert scores.loc["seen", "rcc"] == pytest.approx(50.0)
    # unseen: (a, b) 1 of 2 right; (a, c) one missing prediction -> (50 + 0) / 2
    assert scores.loc["unseen", "rcc"] == pytest.approx(25.0)


def test_pair_accuracy_matches_a_brute_force_on_a_random_table():
    rng = np.random.default_rng(0)
    n = 400
    labels = np.array(["DC", "PO", "PP", "EQ", ""])
    df = pd.DataFrame({"estimator": "E", "mode": "filter", "fold": 0, "sequence": rng.choice(["s1", "s2"], n),
                       "frame": np.arange(n), "subject": rng.choice(["a", "b"], n), "object": rng.choice(["c", "d"], n),
                       "rcc": rng.choice(labels, n), "rcc_true": rng.choice(labels, n), "qtc": "0,0,0",
                       "qtc_true": "0,0,0", "qdc": "close", "qdc_true": "far", "both_seen": rng.random(n) < 0.5})
    acc = pair_accuracy(df)
    assert acc["rcc"] == pytest.approx(_brute_pair_accuracy(df, "rcc").mean())
    assert (acc["qtc"], acc["qdc"]) == (100.0, 0.0)


def test_hold_last_carries_the_last_seen_label_per_pair():
    keys = pd.DataFrame({"sequence": ["s"] * 6 + ["t"] * 2, "subject": ["a"] * 8,
                         "object": ["b", "c", "b", "c", "b", "c", "b", "b"]})
    labels = pd.DataFrame({"rcc": ["PO", "DC", "", "DC", "EQ", "", "", "PO"],
                           "qtc": ["0,0,0"] * 8, "qdc": ["close"] * 8})
    seen = np.array([True, False, False, True, False, True, False, True])
    out = hold_last(labels, keys, seen)
    # (s, a, b): PO seen, then unseen -> PO, then an unseen step's own EQ is ignored -> PO; (s, a, c): nothing
    # before its first seen step, then DC, then a seen step keeps its own (empty) label; (t, a, b): a new
    # sequence starts empty
    assert list(out["rcc"]) == ["PO", "", "PO", "DC", "PO", "", "", "PO"]


def test_points_round_trip_an_interrupted_cache_leaves_nothing_and_a_pool_agrees(tmp_path, monkeypatch):
    rng = np.random.default_rng(1)
    points = {(0, "hand"): rng.normal(size=(5, 3)).astype(np.float32), (3, "bottle"): np.zeros((1, 3), np.float32),
              (3, "hand"): rng.normal(size=(7, 3)).astype(np.float32)}
    write_points(tmp_path / "p.npz", points)
    back = read_points(tmp_path / "p.npz")
    assert back.keys() == points.keys() and all(np.array_equal(back[k], points[k]) for k in points)

    from experiments import observations
    from experiments.simkitchen.dataset import generate_dataset

    summary = generate_dataset(tmp_path / "v", videos=2, seed=5, fps=2.0, duration=2.0, width=160, height=120,
                               progress=False, workers=1)
    videos = [tmp_path / "v" / n for n in summary["names"]]
    video = videos[0]

    def broken(path, pts):
        raise KeyboardInterrupt

    monkeypatch.setattr(observations, "write_points", broken)
    with pytest.raises(KeyboardInterrupt):
        observe_video(video, "true-masks", tmp_path / "cache")
    # no half cache, no temporary folder: the set's folder under the source key is empty
    assert [p.name for p in (tmp_path / "cache" / "true-masks").iterdir()] == ["v"]
    assert list((tmp_path / "cache" / "true-masks" / "v").iterdir()) == []
    monkeypatch.undo()
    cache = observe_video(video, "true-masks", tmp_path / "cache")
    assert sorted(p.name for p in cache.iterdir()) == ["meta.json", "metrics.parquet", "objects.parquet", "points.npz"]
    with pytest.raises(QSRKError, match="source: expected one of"):
        observe_video(video, "masks", tmp_path / "cache")
    # two worker processes make the same caches as the serial loop
    serial = observe_all(videos, "true-masks", tmp_path / "cache", jobs=1, progress=False)
    pooled = observe_all(videos, "true-masks", tmp_path / "pooled", jobs=2, progress=False)
    assert [v.name for v in pooled] == summary["names"]
    for a, b in zip(serial, pooled, strict=True):
        pd.testing.assert_frame_equal(a.metrics, b.metrics)
        pd.testing.assert_frame_equal(a.objects, b.objects)
        assert a.points.keys() == b.points.keys() and all(np.array_equal(a.points[k], b.points[k]) for k in a.points)


def test_ensure_videos_refuses_a_folder_rendered_with_other_parameters(tmp_path):
    import json

    from experiments.videos import ensure_videos, set_folder_name

    folder = tmp_path / set_folder_name("A", 0, 8.0, 2.0, 320, 240)
    folder.mkdir()
    (folder / "dataset.json").write_text(json.dumps({"object_set": "A", "seed": 0, "fps": 4.0, "width": 320,
                                                     "height": 240, "duration": 8.0, "videos": 3}))
    with pytest.raises(QSRKError, match=r"dataset.json: fps: expected 2.0 for this video set, got 4.0"):
        ensure_videos(tmp_path, "A", 3, duration=8.0, fps=2.0, width=320, height=240, progress=False)
    with pytest.raises(QSRKError, match="object_set: expected one of"):
        ensure_videos(tmp_path, "C", 3)


def test_every_table_is_a_command_and_every_default_row_is_registered():
    from experiments.cli import TABLE_NAMES
    from experiments.estimators import ESTIMATORS
    from experiments.estimators.observation_models import calculi_spec, factored_spec
    from experiments.tables import TABLES

    assert TABLE_NAMES == tuple(TABLES)
    assert all(r in ESTIMATORS for t in TABLES.values() for r in t.rows)
    # the factored spec observes each calculus through its own metric and keeps qsrnet's dynamics
    spec = factored_spec()
    assert [(g.metrics, g.given) for g in spec.observations] == [
        (("m1",), ("R",)), (("m2",), ("D",)), (("m3", "m4", "m5"), ("Q",))]
    assert [v.parents for v in spec.variables] == [("R", "Q"), ("Q",), ("D", "Q")]
    assert calculi_spec().name == "qsrnet-calculi"


def test_run_folds_predicts_an_untrained_estimator_once_per_test_set():
    from types import SimpleNamespace

    from experiments.protocol import run_folds

    def metrics(name):
        return pd.DataFrame({"sequence": name, "frame": [0, 1], "subject": "hand", "object": "bottle",
                             "rcc": "DC", "qtc": "0,0,0", "qdc": "close", "since_seen_subject": 0.0,
                             "since_seen_object": 0.0})

    data = {n: SimpleNamespace(metrics=metrics(n)) for n in ("a", "b", "c")}

    class Counting:
        source = "segmenter"

        def __init__(self, name, learns):
            self.name, self.learns, self.calls = name, learns, 0

        def fit(self, train):
            return len(train) if self.learns else None

        def predict(self, fitted, test, mode="filter"):
            self.calls += 1
            return pd.concat([v.metrics for v in test], ignore_index=True)

    fixed, learned = Counting("Thresholds", False), Counting("QSRNet", True)
    splits = [(["a"], ["c"]), (["b"], ["c"]), (["a", "b"], ["c"])]  # Table III: one test set in every fold
    table, _, _ = run_folds([fixed, learned], splits, lambda s, n: data[n], "segmenter", progress=False)
    assert fixed.calls == 1 and learned.calls == 3
    assert (table.groupby(["estimator", "fold"]).size() == 2).all() and len(table) == 12


def test_a_visibility_spec_reads_the_visibility_column_derived_from_since_seen():
    from types import SimpleNamespace

    from experiments.estimators import make_estimator

    est = make_estimator("QSRNet, calculi observations, visibility")
    table = pd.DataFrame({"sequence": "v", "frame": [0, 1, 2], "subject": "hand", "object": "bottle",
                          "since_seen_subject": [np.nan, 0.0, 0.0], "since_seen_object": [0.0, 0.0, 2.0]})
    got = est._inputs(est.spec(), [SimpleNamespace(metrics=table)])
    assert list(got["visibility"]) == ["never_seen", "seen", "unseen"]
    assert "visibility" not in table.columns  # the video's table is not changed
    exact = make_estimator("QSRNet, carry-forward")
    assert exact.source == "segmenter-carry" and "visibility" not in exact._inputs(exact.spec(), [
        SimpleNamespace(metrics=table)]).columns


def test_the_two_scale_noise_row_is_the_preset_for_perceived_tables():
    from experiments.estimators import make_estimator
    from experiments.tables import TABLES
    from qsr_kinematics.spec import load_spec

    name = "QSRNet, calculi observations, visibility, two-scale noise"
    spec = make_estimator(name).spec()
    assert spec == load_spec("qsrnet-calculi-visibility") and name in TABLES["observations"].rows
    assert all(g.outliers for g in spec.observations if g.kind == "threshold")


def test_carrying_sources_perceive_with_their_options_and_get_their_own_caches():
    from experiments.estimators import make_estimator
    from experiments.observations import SOURCES, carry_options, source_key
    from experiments.tables import TABLES
    from perception.occlusion import CarryOptions

    assert carry_options("segmenter") is None and carry_options("true-masks") is None
    assert carry_options("segmenter-carry") == CarryOptions()
    assert carry_options("segmenter-carry-both") == CarryOptions(backward=True)
    assert carry_options("segmenter-carry-attached") == CarryOptions(backward=True, attached=(("hand", "human"),))
    keys = [source_key(s) for s in SOURCES]
    assert len(set(keys)) == len(keys) and keys[0].startswith("segmenter-") and keys[1] == "true-masks"
    assert all(k.startswith(keys[0] + "-carry-") for k in keys[2:])
    for name in ("QSRNet, carried both ways (offline)",
                 "QSRNet, carried both ways (offline), calculi observations, visibility, two-scale noise"):
        assert make_estimator(name).source == "segmenter-carry-both" and name in TABLES["observations"].rows
    attached = [n for n in TABLES["observations"].rows if "hand attached" in n]
    assert len(attached) == 4 and all(make_estimator(n).source == "segmenter-carry-attached" for n in attached)
    per_subject = [n for n in TABLES["observations"].rows if n.endswith("one model per subject class")]
    assert len(per_subject) == 4 and all(make_estimator(n).by == "subject" for n in per_subject)
