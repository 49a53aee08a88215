"""No command loses data or answers wrongly in silence (issue #15): each case is one line on stderr, exit status
2, inputs unchanged and nothing written."""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from qsr_kinematics.cli import main
from qsr_kinematics.model_io import Model, load_model, save_model
from qsr_kinematics.pipeline import sample_tracks
from qsr_kinematics.sampling import random_params
from qsr_kinematics.spec import ModelSpec, ObservationGroup, Variable, qsrnet
from qsr_kinematics.tracks import write_tracks

REPO = Path(__file__).resolve().parents[1]
METRICS = ["m1", "m2", "m3", "m4", "m5"]


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def assert_refused(capsys, argv, message: str, keep=(), absent=()):
    """Exit 2, exactly one stderr line `qsrk CMD: error: ...` containing `message`, the files `keep` byte for
    byte as before, the files `absent` not there."""
    before = {p: digest(p) for p in keep}
    code, out, err = run(capsys, *argv)
    lines = err.strip().splitlines()
    assert code == 2, (code, out, err)
    command = " ".join(map(str, argv[:2])) if argv[0] == "tracks" else argv[0]  # "tracks smooth-rates"
    assert len(lines) == 1 and lines[0].startswith(f"qsrk {command}: error: "), err
    assert message in lines[0], lines[0]
    assert "Traceback" not in err
    assert {p: digest(p) for p in keep} == before
    for p in absent:
        assert not Path(p).exists(), p
    return lines[0]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """train.csv, test.csv (labelled, qsrnet), model.npz (fitted on train), pred.csv (its filter of test)."""
    d = tmp_path_factory.mktemp("data")
    truth = Model(qsrnet(), random_params(qsrnet(), 0))
    write_tracks(sample_tracks(truth, 20, 30, seed=1), d / "train.csv")
    write_tracks(sample_tracks(truth, 3, 30, seed=2), d / "test.csv")
    assert main(["fit", "--spec", "qsrnet", "--tracks", str(d / "train.csv"), "--out", str(d / "model.npz")]) == 0
    assert main(["filter", "--model", str(d / "model.npz"), "--tracks", str(d / "test.csv"),
                 "--out", str(d / "pred.csv")]) == 0
    return d


def tiny_spec_file(path: Path, covariance: str = "diag") -> Path:
    """A two-variable spec over m1..m5 whose label columns (a, b) the tables lack: em / gradient / bayes fit it
    unsupervised, and its 4 joint states compile fast."""
    spec = ModelSpec("tiny", (Variable("A", ("x", "y"), ("A",), "a"), Variable("B", ("u", "v"), ("B",), "b")),
                     (ObservationGroup("g", tuple(METRICS), ("A", "B"), covariance),))
    path.write_text(spec.to_json())
    return path


# ---- no command writes over one of its inputs or a video's ground truth ----------------------------------
def test_filter_refuses_to_write_over_its_tracks(data, tmp_path, capsys):
    test = tmp_path / "test.csv"
    shutil.copy(data / "test.csv", test)
    assert_refused(capsys, ["filter", "--model", data / "model.npz", "--tracks", test, "--out", test],
                   "--out: expected a new file", keep=[test])
    link = tmp_path / "link.csv"
    link.symlink_to(test)
    assert_refused(capsys, ["smooth", "--model", data / "model.npz", "--tracks", test, "--out", link],
                   "which is the input --tracks", keep=[test])
    hard = tmp_path / "hard.csv"
    os.link(test, hard)
    assert_refused(capsys, ["viterbi", "--model", data / "model.npz", "--tracks", hard, "--out", test],
                   "which is the input --tracks", keep=[test])


def test_fit_refuses_to_write_over_its_tracks_or_a_model_under_a_table_name(data, tmp_path, capsys):
    train = tmp_path / "train.csv"
    shutil.copy(data / "train.csv", train)
    assert_refused(capsys, ["fit", "--spec", "qsrnet", "--tracks", train, "--out", train],
                   "--out: expected a .npz file (a model file), got", keep=[train])
    assert_refused(capsys, ["fit", "--spec", "qsrnet", "--tracks", train, "--out", tmp_path / "m.csv"],
                   "(suffix '.csv')", keep=[train], absent=[tmp_path / "m.csv"])
    assert_refused(capsys, ["sample", "--model", data / "model.npz", "--sequences", 2, "--steps", 3,
                            "--out", data / "model.npz"], "expected a .csv, .parquet or .pq file (a track table)", keep=[data / "model.npz"])


def test_missing_output_folder_is_named_before_any_work(data, tmp_path, capsys):
    assert_refused(capsys, ["filter", "--model", data / "model.npz", "--tracks", data / "test.csv",
                            "--out", tmp_path / "nowhere" / "p.csv"], "does not exist; create it first")
    assert not (tmp_path / "nowhere").exists()
    (tmp_path / "folder.csv").mkdir()
    assert_refused(capsys, ["filter", "--model", data / "model.npz", "--tracks", data / "test.csv",
                            "--out", tmp_path / "folder.csv"], "expected a file name, got the folder")


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    """A SimKitchen data set of one 4-frame 160 x 120 video (dataset.json, tracks.parquet, the video folder)."""
    from experiments.simkitchen.dataset import generate_dataset

    out = tmp_path_factory.mktemp("sk")
    summary = generate_dataset(out, videos=1, seed=3, fps=2.0, duration=2.0, width=160, height=120,
                               progress=False, workers=1)
    return out / summary["names"][0]


def test_perceive_refuses_a_videos_ground_truth(video, capsys):
    files = [video / "tracks.parquet", video / "poses.parquet", video.parent / "tracks.parquet"]
    for out in files:
        assert_refused(capsys, ["perceive", video, "--masks", "--no-progress", "--out", out],
                       "--out: expected a new file", keep=files)
    assert_refused(capsys, ["perceive", video, "--masks", "--no-progress", "--out", video / "labels.csv"],
                   "ground truth or recording of the input video folder", absent=[video / "labels.csv"])


def test_perceive_checks_its_output_before_any_frame(video, tmp_path, capsys, monkeypatch):
    import importlib

    def no_work(*args, **kwargs):
        raise AssertionError("frames were processed before the output was checked")

    # perception/__init__ re-exports the function perceive under the submodule's name
    monkeypatch.setattr(importlib.import_module("perception.perceive"), "perceive", no_work)
    monkeypatch.setattr(importlib.import_module("perception.overlay"), "overlay_frames", no_work)
    assert_refused(capsys, ["perceive", video, "--masks", "--no-progress", "--out", tmp_path / "t.npz"],
                   "--out: expected a .csv, .parquet or .pq file (a track table)", absent=[tmp_path / "t.npz"])
    assert_refused(capsys, ["overlay", video, "--masks", "--out", tmp_path / "o.png"],
                   "--out: expected a .gif, .mp4 or .avi file (an animation)", absent=[tmp_path / "o.png"])


def test_non_rigid_camera_says_what_is_wrong(video, tmp_path, capsys):
    bad = tmp_path / "bad_camera"
    shutil.copytree(video, bad)
    cam = json.loads((bad / "camera.json").read_text())
    cam["camera_to_world"] = (2 * np.eye(4) - np.diag([0, 0, 0, 1])).tolist()  # a scale by 2
    (bad / "camera.json").write_text(json.dumps(cam))
    line = assert_refused(capsys, ["perceive", bad, "--masks", "--no-progress", "--out", tmp_path / "t.parquet"],
                          "camera_to_world: expected a rigid transform", absent=[tmp_path / "t.parquet"])
    assert "det R = 8" in line and "got shape" not in line


# ---- a fit gives a model every command loads, or fails and says why ---------------------------------------
def _corrupt(data: Path, tmp_path: Path, change) -> Path:
    df = pd.read_csv(data / "train.csv", dtype={"sequence": str})
    change(df)
    path = tmp_path / "train.csv"
    df.to_csv(path, index=False)
    return path


@pytest.mark.parametrize("value,message", [
    (np.inf, "column 'm2', row 6: expected a finite number, got inf"),
    (-np.inf, "column 'm2', row 6: expected a finite number, got -inf"),
    (1e30, "column 'm2', row 6: expected |value| <= 1e+15, got 1e+30; rescale"),
])
def test_fit_refuses_non_finite_or_huge_metrics(data, tmp_path, capsys, value, message):
    train = _corrupt(data, tmp_path, lambda df: df.__setitem__("m2", df["m2"].where(df.index != 5, value)))
    assert_refused(capsys, ["fit", "--spec", "qsrnet", "--tracks", train, "--out", tmp_path / "m.npz"], message,
                   keep=[train], absent=[tmp_path / "m.npz"])


def test_fit_on_collinear_metrics_fails_and_says_what_to_do(data, tmp_path, capsys):
    def collinear(df):  # in millimetres, with m3 = m4 + m5 exactly: no covariance floor keeps it invertible
        df[METRICS] *= 1000
        df["m3"] = df["m4"] + df["m5"]

    train = _corrupt(data, tmp_path, collinear)
    # refused before fitting (learning.standardise.check_metric_rank), naming the dependence and the remedies
    line = assert_refused(capsys, ["fit", "--spec", "qsrnet", "--tracks", train, "--out", tmp_path / "m.npz"],
                          "linearly dependent", keep=[train], absent=[tmp_path / "m.npz"])
    assert "m3 - m4 - m5 ~ 0" in line and "drop one of those metrics" in line and "'diag'" in line


def test_em_on_mixed_units_fits_the_same_model_rescaled(data, tmp_path, capsys):
    """Distances in millimetres and pixels next to rates in metres per second broke EM (a -inf log-posterior)
    before fitting standardised the metrics; now the fit is the metre fit with m1 x 1000 and m2 x 640."""
    def mixed_units(df):
        df["m1"] *= 1000
        df["m2"] *= 640

    spec = tiny_spec_file(tmp_path / "tiny.json", "full")
    metres = tmp_path / "metres.csv"
    shutil.copy(data / "train.csv", metres)
    train = _corrupt(data, tmp_path, mixed_units)
    for tracks, out in ((metres, "metres.npz"), (train, "mixed.npz")):
        code, _, err = run(capsys, "fit", "--spec", spec, "--tracks", tracks, "--out", tmp_path / out,
                           "--method", "em", "--max-iters", 3, "--no-progress")
        assert code == 0, err
    m, x = (load_model(tmp_path / f).params.observations[0].mean for f in ("metres.npz", "mixed.npz"))
    factor = np.array([1000.0, 640.0, 1.0, 1.0, 1.0])
    np.testing.assert_allclose(np.asarray(x, np.float64), np.asarray(m, np.float64) * factor, rtol=1e-3,
                               atol=1e-4 * np.abs(np.asarray(x)).max())


def test_header_only_tables_are_refused(data, tmp_path, capsys):
    header = tmp_path / "header.csv"
    pd.read_csv(data / "train.csv").iloc[:0].to_csv(header, index=False)
    message = "expected at least one row, got none"
    assert_refused(capsys, ["fit", "--spec", "qsrnet", "--tracks", header, "--out", tmp_path / "m.npz"], message,
                   keep=[header], absent=[tmp_path / "m.npz"])
    assert_refused(capsys, ["filter", "--model", data / "model.npz", "--tracks", header, "--out",
                            tmp_path / "p.csv"], message, keep=[header], absent=[tmp_path / "p.csv"])


def test_gradient_fit_records_its_tracks(data, tmp_path, capsys):
    spec = tiny_spec_file(tmp_path / "tiny.json")
    code, out, err = run(capsys, "fit", "--spec", spec, "--tracks", data / "train.csv", "--out",
                         tmp_path / "g.npz", "--method", "gradient", "--max-iters", 2, "--no-progress")
    assert code == 0, err
    assert "on 20 tracks, 600 steps" in out
    info = load_model(tmp_path / "g.npz").info
    assert (info["sequences"], info["steps"]) == (20, 600)


def test_bayes_fit_honours_samples_and_warmup(data, tmp_path, capsys):
    spec = tiny_spec_file(tmp_path / "tiny.json")
    code, out, err = run(capsys, "fit", "--spec", spec, "--tracks", data / "train.csv", "--out",
                         tmp_path / "b.npz", "--method", "bayes", "--max-iters", 2, "--samples", 4,
                         "--warmup", 3, "--no-progress")
    assert code == 0, err
    assert "4 NUTS samples after 3 warm-up steps" in out
    info = load_model(tmp_path / "b.npz").info
    assert (info["num_samples"], info["num_warmup"], info["iterations"]) == (4, 3, 2)
    assert_refused(capsys, ["fit", "--spec", spec, "--tracks", data / "train.csv", "--out", tmp_path / "e.npz",
                            "--method", "em", "--samples", 4], "--samples applies to --method bayes",
                   absent=[tmp_path / "e.npz"])


def test_a_garbage_model_file_never_suggests_unpickling(data, tmp_path, capsys):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(pickle.dumps({"not": "a model"}))
    for argv in (["show", junk],
                 ["filter", "--model", junk, "--tracks", data / "test.csv", "--out", tmp_path / "p.csv"]):
        line = assert_refused(capsys, argv, "not a qsr-kinematics model file", keep=[junk],
                              absent=[tmp_path / "p.csv"])
        assert "pickle" not in line.lower()
    arrays = dict(np.load(data / "model.npz"))
    np.savez(tmp_path / "objects.npz", **{**arrays, "transitions.0": np.array([object()], dtype=object)})
    line = assert_refused(capsys, ["show", tmp_path / "objects.npz"], "not a qsr-kinematics model file")
    assert "pickle" not in line.lower()


# ---- evaluate is strict, reports coverage, and groups explicitly ------------------------------------------
def labelled(sequences=("s0", "s1"), steps=4, metrics=True) -> pd.DataFrame:
    """A truth table of pairs (h, a) and (h, b) in each sequence; with metrics=False no metric columns."""
    rows = [(s, k * 0.5, "h", o) for s in sequences for o in ("a", "b") for k in range(steps)]
    df = pd.DataFrame(rows, columns=["sequence", "t", "subject", "object"])
    for m in METRICS if metrics else ():
        df[m] = 0.5
    df["rcc"] = np.where(np.arange(len(df)) % 3 == 0, "PO", "DC")
    df["qtc"] = "0,0,0"
    df["qdc"] = "close"
    return df


def test_evaluate_needs_no_metrics_and_reports_coverage(tmp_path, capsys):
    truth = labelled(metrics=False)
    truth.to_csv(tmp_path / "truth.csv", index=False)
    truth.to_csv(tmp_path / "pred.csv", index=False)
    code, out, err = run(capsys, "evaluate", "--pred", tmp_path / "pred.csv", "--truth", tmp_path / "truth.csv")
    assert code == 0, err
    assert out.splitlines() == ["rcc: 100.00%", "qtc: 100.00%", "qdc: 100.00%",
                                "coverage: 100.00% of 16 labelled truth rows predicted; averaged per pair (2 groups)"]


def test_evaluate_refuses_predictions_that_share_no_rows(tmp_path, capsys):
    labelled(("s0",)).to_csv(tmp_path / "truth.csv", index=False)
    labelled(("other",)).to_csv(tmp_path / "pred.csv", index=False)
    assert_refused(capsys, ["evaluate", "--pred", tmp_path / "pred.csv", "--truth", tmp_path / "truth.csv"],
                   "pred and truth share no rows")


def test_evaluate_refuses_partial_predictions_unless_told_how_to_count_them(tmp_path, capsys):
    truth = labelled(("s0", "s1"), steps=10)  # 40 rows
    truth.to_csv(tmp_path / "truth.csv", index=False)
    truth.iloc[::10].to_csv(tmp_path / "pred.csv", index=False)  # a tenth of the rows, all correct
    argv = ["evaluate", "--pred", tmp_path / "pred.csv", "--truth", tmp_path / "truth.csv"]
    assert_refused(capsys, argv, "expected a label for each of truth's 40 labelled rows, got 4 (10.0%)")
    code, out, _ = run(capsys, *argv, "--missing", "skip", "--json")
    result = json.loads(out)
    assert code == 0 and result["coverage"] == 10 and result["rcc"] == 100
    code, out, _ = run(capsys, *argv, "--missing", "wrong", "--json")
    assert code == 0 and json.loads(out)["rcc"] == 10 and json.loads(out)["coverage"] == 10


def test_evaluate_refuses_unknown_labels(tmp_path, capsys):
    truth = labelled()
    truth.to_csv(tmp_path / "truth.csv", index=False)
    truth.assign(rcc=truth["rcc"].replace("PO", "P0")).to_csv(tmp_path / "pred.csv", index=False)
    assert_refused(capsys, ["evaluate", "--pred", tmp_path / "pred.csv", "--truth", tmp_path / "truth.csv"],
                   "pred: column 'rcc': unknown labels ['P0'] (6 rows)")
    # and truth labels outside the calculus' and the prediction's (lower case here) scored every row wrong
    truth.assign(rcc=truth["rcc"].str.lower()).to_csv(tmp_path / "lower.csv", index=False)
    assert_refused(capsys, ["evaluate", "--pred", tmp_path / "truth.csv", "--truth", tmp_path / "lower.csv"],
                   "truth: column 'rcc': unknown labels ['dc'")
    # a custom column scored against a rule's labels is not checked: a true label may never be predicted
    truth.assign(contact="none").to_csv(tmp_path / "t2.csv", index=False)
    truth.assign(contact=["none", "touch"] * (len(truth) // 2)).to_csv(tmp_path / "p2.csv", index=False)
    code, out, _ = run(capsys, "evaluate", "--pred", tmp_path / "t2.csv", "--truth", tmp_path / "p2.csv",
                       "--columns", "contact")
    assert code == 0 and out.startswith("contact: 50.00%"), out


def test_evaluate_refuses_a_missing_label_column_and_an_empty_truth(tmp_path, capsys):
    truth = labelled()
    truth.to_csv(tmp_path / "truth.csv", index=False)
    truth.drop(columns="qdc").to_csv(tmp_path / "pred.csv", index=False)
    argv = ["evaluate", "--pred", tmp_path / "pred.csv", "--truth", tmp_path / "truth.csv"]
    assert_refused(capsys, argv, "pred: missing label column 'qdc'")
    code, out, _ = run(capsys, *argv, "--columns", "rcc,qtc")
    assert code == 0 and out.startswith("rcc: 100.00%\nqtc: 100.00%\ncoverage")
    truth.iloc[:0].to_csv(tmp_path / "truth.csv", index=False)
    assert_refused(capsys, argv + ["--columns", "rcc"], "truth: expected labelled rows, got an empty table")


def test_evaluate_per_pair_pools_sequences_and_per_sequence_pair_does_not(tmp_path, capsys):
    truth = labelled(("s0", "s1"), steps=4)
    truth.to_csv(tmp_path / "truth.csv", index=False)
    # (h, a) right in s0 only: 4 of 8 steps; (h, b) right everywhere except one step of s1: 7 of 8
    wrong = ((truth["sequence"] == "s1") & (truth["object"] == "a")) | (
        (truth["sequence"] == "s1") & (truth["object"] == "b") & (truth["t"] == 0))
    truth.assign(rcc=truth["rcc"].where(~wrong, "EQ")).to_csv(tmp_path / "pred.csv", index=False)
    argv = ["evaluate", "--pred", tmp_path / "pred.csv", "--truth", tmp_path / "truth.csv", "--json"]
    pair = json.loads(run(capsys, *argv)[1])
    seq_pair = json.loads(run(capsys, *argv, "--per", "sequence-pair")[1])
    assert pair["per"] == "pair" and pair["rcc"] == pytest.approx(100 * (4 / 8 + 7 / 8) / 2)
    assert seq_pair["per"] == "sequence-pair"
    assert seq_pair["rcc"] == pytest.approx(100 * (1 + 0 + 1 + 3 / 4) / 4)


# ---- files: one atomic writer, permissions of a plain open(), --version ------------------------------------
@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_written_files_get_the_umask_permissions(data, tmp_path, capsys, umask):
    from perception.overlay import write_animation

    old = os.umask(umask)
    try:
        assert run(capsys, "sample", "--model", data / "model.npz", "--sequences", 1, "--steps", 3,
                   "--out", tmp_path / "s.parquet")[0] == 0
        save_model(load_model(data / "model.npz"), tmp_path / "m.npz")
        write_animation([np.zeros((4, 4, 3), np.uint8)] * 2, tmp_path / "a.gif", fps=2.0)
    finally:
        os.umask(old)
    for name in ("s.parquet", "m.npz", "a.gif"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o666 & ~umask, name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gif", "m.npz", "s.parquet"]  # no temporary left


def test_replacing_a_file_keeps_its_permissions(data, tmp_path):
    path = tmp_path / "m.npz"
    save_model(load_model(data / "model.npz"), path)
    path.chmod(0o640)
    save_model(load_model(data / "model.npz"), path)
    assert path.stat().st_mode & 0o777 == 0o640


def test_one_atomic_writer_serves_every_file():
    """Models, tables and animations all go through qsr_kinematics.outputs.atomic_output."""
    writers = []
    for root in ("qsr_kinematics", "perception", "experiments"):
        for path in (REPO / root).rglob("*.py"):
            text = path.read_text()
            if "mkstemp" in text or "os.replace(" in text or ".replace(path)" in text:
                writers.append(path.relative_to(REPO).as_posix())
    assert writers == ["qsr_kinematics/outputs.py"]


def test_a_failed_write_leaves_nothing(tmp_path):
    from qsr_kinematics.outputs import atomic_output

    with pytest.raises(RuntimeError), atomic_output(tmp_path / "x.csv") as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("disk full")
    assert not list(tmp_path.iterdir())


def test_version(capsys):
    from importlib.metadata import version

    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out == f"qsrk {version('qsr-kinematics')}\n"


def test_subprocess_refusals_are_one_line_without_traceback(data, tmp_path):
    test = tmp_path / "test.csv"
    shutil.copy(data / "test.csv", test)
    before = digest(test)
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    cli = [sys.executable, "-m", "qsr_kinematics.cli"]
    r = subprocess.run([*cli, "filter", "--model", str(data / "model.npz"), "--tracks", str(test), "--out",
                        str(test)], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert digest(test) == before
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"\x00" * 64)
    r = subprocess.run([*cli, "show", str(junk)], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    r = subprocess.run([*cli, "--version"], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0 and r.stdout.startswith("qsrk ") and not r.stderr
