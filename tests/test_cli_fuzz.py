"""Fuzzing the track readers and every CLI command with random corruptions of valid tables, specs, model files
and video folders: each run either succeeds and writes what loads everywhere, or exits with status 2 and one
stderr line - never a traceback, never a changed input, never an output left behind after a refusal."""

from __future__ import annotations

import copy
import hashlib
import io
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from qsr_kinematics.calculi import QDC_LABELS, RCC5
from qsr_kinematics.cli import main
from qsr_kinematics.errors import QSRKError
from qsr_kinematics.model_io import Model, load_model
from qsr_kinematics.pipeline import sample_tracks
from qsr_kinematics.sampling import random_params
from qsr_kinematics.spec import ModelSpec, ObservationGroup, Variable, qsrnet
from qsr_kinematics.tracks import read_tracks, read_tracks_loose, write_tracks

# QSRK_FUZZ_EXAMPLES=500 QSRK_FUZZ_RANDOM=1 for a longer hunt; the suite's run is small and reproducible
FUZZ = settings(max_examples=int(os.environ.get("QSRK_FUZZ_EXAMPLES", 12)),
                derandomize=not os.environ.get("QSRK_FUZZ_RANDOM"), deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
COLUMNS = ["sequence", "t", "subject", "object", "m1", "m2", "m3", "m4", "m5", "rcc", "qtc", "qdc"]
CELLS = ["", "nan", "inf", "-inf", "1e30", "-1e300", "1e400", "abc", "DC", "0,0,0", "  ", "None", "0x10",
         "True", '"', "9" * 40, "-0.0", "1e15", "1e-320", "close", "seq0000", "\x00"]
JSON_VALUES = [None, 0, -1, 1.5, 1e308, True, "", "x", "full", [], ["a", "a"], [1, 2], {}, {"a": 1}]


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def tiny_spec() -> ModelSpec:
    """R (RCC-5) and D (QDC), 25 joint states: fitted by counting on the qsrnet tables, fast to compile."""
    return ModelSpec("tiny", (Variable("R", RCC5, ("R",), "rcc"), Variable("D", QDC_LABELS, ("D", "R"), "qdc")),
                     (ObservationGroup("g", ("m1", "m2", "m3", "m4", "m5"), ("R", "D"), "full"),))


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """Valid inputs: train.csv / test.csv (qsrnet labels), tiny.npz (a tiny fitted model), qsrnet.npz, pred.csv
    (qsrnet filter of test.csv), tiny.json (a spec file), train_two.csv / test_two.csv (the same with subjects
    hand and human), tiny_set.npz (tiny.json fitted per subject) and a 4-frame video folder."""
    from experiments.simkitchen.dataset import generate_dataset

    d = tmp_path_factory.mktemp("fuzz")
    truth = Model(qsrnet(), random_params(qsrnet(), 0))
    write_tracks(sample_tracks(truth, 6, 12, seed=1), d / "train.csv")
    write_tracks(sample_tracks(truth, 2, 12, seed=2), d / "test.csv")
    (d / "tiny.json").write_text(tiny_spec().to_json())
    assert main(["fit", "--spec", str(d / "tiny.json"), "--tracks", str(d / "train.csv"), "--out",
                 str(d / "tiny.npz")]) == 0
    assert main(["fit", "--spec", "qsrnet", "--tracks", str(d / "train.csv"), "--out", str(d / "qsrnet.npz")]) == 0
    for name in ("train", "test"):  # two pair classes, for a model set (one model per subject)
        table = read_tracks(d / f"{name}.csv")
        table["subject"] = np.where(table["sequence"].str[-1].astype(int) % 2 == 0, "hand", "human")
        write_tracks(table, d / f"{name}_two.csv")
    assert main(["fit", "--spec", str(d / "tiny.json"), "--tracks", str(d / "train_two.csv"), "--by", "subject",
                 "--out", str(d / "tiny_set.npz")]) == 0
    assert main(["filter", "--model", str(d / "qsrnet.npz"), "--tracks", str(d / "test.csv"),
                 "--out", str(d / "pred.csv")]) == 0
    summary = generate_dataset(d / "sk", videos=1, seed=3, fps=2.0, duration=2.0, width=96, height=72,
                               progress=False, workers=1)
    (d / "video").symlink_to(d / "sk" / summary["names"][0])
    return d


def check_run(capsys, argv: list, inputs: list[Path], outputs: dict[Path, str]) -> int:
    """Run `qsrk argv` in process: exit 0 with every output written and loadable, or exit 2 with one stderr
    line and no output; inputs byte for byte unchanged either way. outputs: path -> "model" | "table" | "file"."""
    before = {p: digest(p) for p in inputs if p.is_file()}
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert code in (0, 2), (code, err)
    assert {p: digest(p) for p in inputs if p.is_file()} == before, "an input changed"
    if code == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"qsrk {argv[0]}: error: "), err
        assert "Traceback" not in err
        assert not [p for p in outputs if p.exists()], "output written despite the error"
    else:
        for path, kind in outputs.items():
            assert path.is_file(), path
            if kind == "model":
                load_model(path)
            elif kind == "table":
                read_tracks_loose(path)
    return code


# ---- corruptions ------------------------------------------------------------------------------------------
@st.composite
def corrupted_table(draw, text: str) -> bytes:
    """A valid CSV table's text with one to three random corruptions, as the bytes of a file."""
    df = pd.read_csv(io.StringIO(text), dtype=str, keep_default_na=False)
    raw = None
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["cell", "cell", "cell", "drop_column", "rename_column", "duplicate_row",
                                     "swap_rows", "header_only", "truncate", "bytes", "flip"]))
        col = draw(st.sampled_from(list(df.columns) or COLUMNS))
        i = j = 0
        if len(df):
            i, j = draw(st.integers(0, len(df) - 1)), draw(st.integers(0, len(df) - 1))
        if kind == "cell" and len(df) and col in df:
            df.loc[df.index[i], col] = draw(st.sampled_from(CELLS))
        elif kind == "drop_column" and col in df:
            df = df.drop(columns=col)
        elif kind == "rename_column" and col in df:
            df = df.rename(columns={col: draw(st.sampled_from(["", "m9", "M1", col + " ", "t"]))})
        elif kind == "duplicate_row" and len(df):
            df = pd.concat([df, df.iloc[[i]]], ignore_index=True)
        elif kind == "swap_rows" and len(df):
            rows = df.to_numpy(copy=True)
            rows[[i, j]] = rows[[j, i]]
            df = pd.DataFrame(rows, columns=df.columns)
        elif kind == "header_only":
            df = df.iloc[:0]
        elif kind in ("truncate", "bytes", "flip"):
            raw = df.to_csv(index=False).encode() if raw is None else raw
            at = draw(st.integers(0, max(len(raw) - 1, 0)))
            if kind == "truncate":
                raw = raw[:at]
            elif kind == "bytes":
                raw = raw[:at] + draw(st.binary(min_size=1, max_size=8)) + raw[at:]
            else:
                raw = raw[:at] + bytes([raw[at] ^ 0xFF]) + raw[at + 1:] if raw else raw
            continue
        raw = None
    return raw if raw is not None else df.to_csv(index=False).encode()


def as_parquet(csv_bytes: bytes) -> bytes | None:
    """The same table as Parquet bytes (pandas' own reading of the CSV), or None where pandas cannot."""
    try:
        df = pd.read_csv(io.BytesIO(csv_bytes), dtype={"sequence": str, "subject": str, "object": str})
        buf = io.BytesIO()
        df.to_parquet(buf, index=False)
        return buf.getvalue()
    except Exception:
        return None


def mutate_json(draw, value):
    """value (parsed JSON) with one random field replaced by another JSON value, or deleted."""
    value = copy.deepcopy(value)
    paths = []

    def walk(x, p):
        paths.append(p)
        if isinstance(x, dict):
            for k, v in x.items():
                walk(v, (*p, k))
        elif isinstance(x, list):
            for i, v in enumerate(x):
                walk(v, (*p, i))

    walk(value, ())
    path = draw(st.sampled_from(paths[1:]))
    parent = value
    for k in path[:-1]:
        parent = parent[k]
    if draw(st.booleans()):
        del parent[path[-1]]
    else:
        parent[path[-1]] = draw(st.sampled_from(JSON_VALUES))
    return value


@st.composite
def corrupted_json(draw, text: str) -> bytes:
    if draw(st.integers(0, 3)) == 0:  # text-level damage
        raw = text.encode()
        at = draw(st.integers(0, len(raw) - 1))
        return raw[:at] if draw(st.booleans()) else raw[:at] + draw(st.binary(min_size=1, max_size=4)) + raw[at:]
    return json.dumps(mutate_json(draw, json.loads(text))).encode()


@st.composite
def corrupted_model(draw, path: Path) -> bytes:
    """The bytes of a damaged model file: raw damage, or a valid archive with one entry changed or deleted."""
    raw = path.read_bytes()
    kind = draw(st.sampled_from(["truncate", "flip", "garbage", "array", "array", "array", "spec", "entry",
                                 "format", "info", "set"]))
    if kind == "truncate":
        return raw[:draw(st.integers(0, len(raw) - 1))]
    if kind == "flip":
        at = draw(st.integers(0, len(raw) - 1))
        return raw[:at] + bytes([raw[at] ^ draw(st.integers(1, 255))]) + raw[at + 1:]
    if kind == "garbage":
        return draw(st.binary(min_size=0, max_size=64))
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    if kind == "entry":
        arrays.pop(draw(st.sampled_from(sorted(arrays))))
    elif kind == "spec":  # a model's spec, or one member's in a set's file
        key = draw(st.sampled_from(sorted(k for k in arrays if k.endswith("spec"))))
        arrays[key] = np.array(draw(corrupted_json(str(arrays[key]))).decode("utf-8", "replace"))
    elif kind == "set":
        text = str(arrays["set"]) if "set" in arrays else '{"by": "subject", "values": ["hand"]}'
        arrays["set"] = np.array(draw(corrupted_json(text)).decode("utf-8", "replace"))
    elif kind in ("format", "info"):
        arrays[kind] = draw(st.sampled_from([np.array(2), np.array("x"), np.array("[1, 2]"), np.zeros(3),
                                             np.array([object()], dtype=object)]))
    else:
        key = draw(st.sampled_from(sorted(k for k, a in arrays.items() if a.dtype.kind == "f")))
        a = arrays[key]
        arrays[key] = draw(st.sampled_from([
            lambda: a * 2, lambda: -a, lambda: np.full_like(a, np.nan), lambda: np.full_like(a, np.inf),
            lambda: a[..., :1], lambda: a[None], lambda: np.array("x"), lambda: np.array([object()], dtype=object),
            lambda: np.zeros(0), lambda: np.array(2), lambda: a.astype(np.complex64), lambda: a.astype(np.float16),
            lambda: np.zeros_like(a),
        ]))()
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


# ---- the track readers ------------------------------------------------------------------------------------
@FUZZ
@given(data=st.data())
def test_track_readers_raise_only_qsrk_errors(base, data):
    raw = data.draw(corrupted_table((base / "train.csv").read_text()))
    with tempfile.TemporaryDirectory() as tmp:
        for path in (write(Path(tmp) / "t.csv", raw), as_parquet(raw) and write(Path(tmp) / "t.parquet",
                                                                                   as_parquet(raw))):
            if not path:
                continue
            for reader in (read_tracks, read_tracks_loose):
                try:
                    reader(path)
                except QSRKError as exc:
                    assert "\n" not in str(exc)


# ---- commands on damaged tables ---------------------------------------------------------------------------
@FUZZ
@given(data=st.data(), parquet=st.booleans())
def test_fit_and_filter_on_damaged_tables(base, capsys, data, parquet):
    raw = data.draw(corrupted_table((base / "train.csv").read_text()))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        pq = as_parquet(raw) if parquet else None
        table = write(tmp / "t.parquet", pq) if pq else write(tmp / "t.csv", raw)
        model = tmp / "m.npz"
        if check_run(capsys, ["fit", "--spec", "qsrnet", "--tracks", table, "--out", model], [table],
                     {model: "model"}) == 0:
            # every artefact a command saves loads in every other command
            assert check_run(capsys, ["show", model], [model], {}) == 0
            assert check_run(capsys, ["filter", "--model", model, "--tracks", base / "test.csv", "--out",
                                      tmp / "p.csv"], [model], {tmp / "p.csv": "table"}) == 0
        check_run(capsys, ["viterbi", "--model", base / "tiny.npz", "--tracks", table, "--out", tmp / "v.csv"],
                  [table], {tmp / "v.csv": "table"})


@FUZZ
@given(data=st.data(), which=st.sampled_from(["--pred", "--truth"]))
def test_evaluate_on_damaged_tables(base, capsys, data, which):
    source = base / ("pred.csv" if which == "--pred" else "test.csv")
    raw = data.draw(corrupted_table(source.read_text()))
    with tempfile.TemporaryDirectory() as tmp:
        damaged = write(Path(tmp) / "t.csv", raw)
        pred, truth = (damaged, base / "test.csv") if which == "--pred" else (base / "pred.csv", damaged)
        check_run(capsys, ["evaluate", "--pred", pred, "--truth", truth], [pred, truth], {})


# ---- commands on damaged model files and specs ------------------------------------------------------------
@FUZZ
@given(data=st.data(), command=st.sampled_from(["show", "filter", "sample"]), which=st.sampled_from(["", "_set"]))
def test_commands_on_damaged_model_files(base, capsys, data, command, which):
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        model = write(tmp / "m.npz", data.draw(corrupted_model(base / f"tiny{which}.npz")))
        out = tmp / "o.csv"
        tracks = base / ("test_two.csv" if which else "test.csv")
        argv = {"show": ["show", model],
                "filter": ["filter", "--model", model, "--tracks", tracks, "--out", out],
                "sample": ["sample", "--model", model, "--sequences", 2, "--steps", 3, "--out", out]}[command]
        check_run(capsys, argv, [model], {} if command == "show" else {out: "table"})


@FUZZ
@given(data=st.data(), command=st.sampled_from(["fit", "sample"]))
def test_commands_on_damaged_specs(base, capsys, data, command):
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        spec = write(tmp / "spec.json", data.draw(corrupted_json((base / "tiny.json").read_text())))
        model = tmp / "m.npz"
        argv = (["fit", "--spec", spec, "--tracks", base / "train.csv", "--out", model] if command == "fit" else
                ["sample", "--spec", spec, "--sequences", 2, "--steps", 3, "--out", tmp / "o.csv",
                 "--save-model", model])
        outputs = {model: "model"} if command == "fit" else {model: "model", tmp / "o.csv": "table"}
        if check_run(capsys, argv, [spec, base / "train.csv"], outputs) == 0:
            assert check_run(capsys, ["show", model], [model], {}) == 0


# ---- commands on damaged video folders --------------------------------------------------------------------
@FUZZ
@given(data=st.data(), name=st.sampled_from(["camera.json", "objects.json", "tracks.parquet", "frame"]),
       command=st.sampled_from(["perceive", "overlay"]))
def test_perceive_and_overlay_on_damaged_video_folders(base, capsys, data, name, command):
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        video = tmp / "video"
        shutil.copytree(base / "video", video)
        if name == "frame":
            frame = sorted((video / data.draw(st.sampled_from(["rgb", "depth", "masks"]))).iterdir())[0]
            raw = frame.read_bytes()
            at = data.draw(st.integers(0, len(raw) - 1))
            frame.write_bytes(raw[:at] if data.draw(st.booleans()) else raw[:at] + b"\xff" + raw[at + 1:])
        elif name == "tracks.parquet":
            csv = read_tracks(video / name).to_csv(index=False)
            damaged = as_parquet(data.draw(corrupted_table(csv)))
            (video / name).write_bytes(damaged if damaged else b"PAR1 not really")
        else:
            write(video / name, data.draw(corrupted_json((video / name).read_text())))
        files = [p for p in video.rglob("*") if p.is_file()]
        out = tmp / ("t.parquet" if command == "perceive" else "o.gif")
        argv = ([command, video, "--masks", "--out", out] + (["--no-progress"] if command == "perceive" else
                                                               ["--max-frames", 2]))
        check_run(capsys, argv, files, {out: "table" if command == "perceive" else "file"})


@FUZZ
@given(data=st.data())
def test_overlay_with_damaged_relation_tables(base, capsys, data):
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        csv = read_tracks(base / "video" / "tracks.parquet").to_csv(index=False)
        table = write(tmp / "r.csv", data.draw(corrupted_table(csv)))
        out = tmp / "o.gif"
        check_run(capsys, ["overlay", base / "video", "--masks", "--tracks", table, "--out", out,
                           "--max-frames", 2], [table], {out: "file"})



@FUZZ
@given(data=st.data(), calculus=st.sampled_from(["rcc5", "qtcbs"]), layout=st.sampled_from(["csv", "json"]))
def test_qsrlib_on_damaged_traces(capsys, data, calculus, layout):
    from qsr_kinematics.qsrlib.trace import load_trace, to_records

    source = Path(__file__).parent / "data" / "qsrlib" / "data1.csv"
    lines = source.read_text().splitlines(keepends=True)[:20]  # a short trace: the corruptions are the point
    with tempfile.TemporaryDirectory() as tmp:
        if layout == "csv":
            trace = write(Path(tmp) / "trace.csv", data.draw(corrupted_table("".join(lines))))
        else:
            valid = write(Path(tmp) / "valid.csv", "".join(lines).encode())
            text = json.dumps(to_records(load_trace(valid)))
            trace = write(Path(tmp) / "trace.json", data.draw(corrupted_json(text)))
        check_run(capsys, ["qsrlib", trace, "--calculus", calculus], [trace], {})
