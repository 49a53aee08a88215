"""fit (every method) / streaming / sharding / CLI fit --method em and show / experiments smoke."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pandas as pd
import pytest
from specs import small_dbn

from qsr_kinematics.cli import main
from qsr_kinematics.errors import QSRKError
from qsr_kinematics.learning import describe_model, fit
from qsr_kinematics.learning.em import EMOptions, array_source, fit_em
from qsr_kinematics.learning.streaming import iter_track_frames, parquet_source, tracks_contiguous
from qsr_kinematics.model_io import Model, load_model
from qsr_kinematics.pipeline import sample_tracks
from qsr_kinematics.sampling import random_params
from qsr_kinematics.spec import qsrnet
from qsr_kinematics.tracks import write_tracks

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _tracks(spec, n=6, t=8, seed=0):
    return sample_tracks(Model(spec, random_params(spec, seed)), n, t, seed=seed + 1)


def test_streaming_equals_in_memory(tmp_path):
    spec = small_dbn("full")
    df = _tracks(spec, n=7, t=9)
    df = df.drop(columns=["rcc", "qtc", "qdc"])
    path = tmp_path / "tracks.parquet"
    write_tracks(df, path)
    order = list(dict.fromkeys(df["sequence"]))
    for rows in (1, 4, 9, 10, 23, 1000):  # record batches ending inside tracks, on their ends, past them all
        frames = list(iter_track_frames(path, list(df.columns), tracks_per_chunk=3, rows_per_read=rows))
        assert [list(dict.fromkeys(f["sequence"])) for f in frames] == [order[:3], order[3:6], order[6:]], rows
        pd.testing.assert_frame_equal(pd.concat(frames, ignore_index=True), df.reset_index(drop=True),
                                      check_dtype=False)
    init = random_params(spec, 4)
    opt = EMOptions(max_iters=4, tol=0.0, progress=False)
    streamed, h1 = fit_em(spec, parquet_source(spec, path, tracks_per_chunk=3, rows_per_read=10), init, opt)
    from qsr_kinematics.pipeline import batch_for

    batch = batch_for(spec, df)
    memory, h2 = fit_em(spec, array_source(batch.metrics, batch.lengths), init, opt)
    np.testing.assert_allclose(h1["log_posterior"], h2["log_posterior"], rtol=1e-5)
    for a, b in zip(streamed.transitions, memory.transitions, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-4)
    np.testing.assert_allclose(streamed.observations[0].cov, memory.observations[0].cov, atol=1e-4)


def test_a_fit_from_parquet_equals_the_fit_of_the_same_table_in_memory(tmp_path):
    # the thresholds start is made from the first chunk: it must hold the same tracks streamed or not
    spec = small_dbn("full")
    df = _tracks(spec, n=9, t=11, seed=3).drop(columns=["rcc", "qtc", "qdc"])
    path = tmp_path / "tracks.parquet"
    write_tracks(df, path)
    first_streamed = next(iter(parquet_source(spec, path, tracks_per_chunk=4, rows_per_read=7)()))
    from qsr_kinematics.pipeline import batch_for

    batch = batch_for(spec, df)
    first_memory = next(iter(array_source(batch.metrics, batch.lengths, None, 4)()))
    n = first_memory.metrics.shape[1]  # the streamed chunk may be padded further (NaN steps)
    np.testing.assert_array_equal(first_streamed.lengths, first_memory.lengths)
    np.testing.assert_array_equal(first_streamed.metrics[:, :n], first_memory.metrics)
    assert np.isnan(first_streamed.metrics[:, n:]).all()


def test_streaming_rejects_a_header_only_table(tmp_path):
    spec = small_dbn("full")
    path = tmp_path / "empty.parquet"
    write_tracks(_tracks(spec, n=2, t=3).iloc[:0], path)
    with pytest.raises(QSRKError, match="no rows|header without data"):
        list(parquet_source(spec, path, tracks_per_chunk=2)())


def test_streaming_rejects_split_tracks(tmp_path):
    spec = small_dbn("full")
    df = _tracks(spec, n=3, t=4)
    df = pd.concat([df.iloc[:2], df.iloc[4:], df.iloc[2:4]], ignore_index=True)  # seq0000 split
    path = tmp_path / "bad.parquet"
    write_tracks(df, path)
    with pytest.raises(QSRKError, match=r"row 11: track .*seq0000.* continues here after other tracks' rows"):
        list(parquet_source(spec, path, tracks_per_chunk=2, rows_per_read=3)())


def test_fit_reads_an_interleaved_parquet_table_whole(tmp_path):
    """Tables written frame by frame (qsrk perceive, qsrk simulate) interleave their tracks' rows; EM refused
    them from Parquet (not contiguous) and took them from CSV. fit now streams only a track-contiguous file
    (tracks_contiguous) and reads the others whole: the same fit as the table in memory."""
    spec = small_dbn("full")
    df = _tracks(spec, n=4, t=6, seed=5)
    interleaved = df.sort_values(["t", "sequence"], kind="stable").reset_index(drop=True)
    write_tracks(df, tmp_path / "tracks.parquet")
    write_tracks(interleaved, tmp_path / "frames.parquet")
    assert tracks_contiguous(tmp_path / "tracks.parquet", rows_per_read=5)
    assert not tracks_contiguous(tmp_path / "frames.parquet", rows_per_read=5)
    hide = interleaved.assign(rcc="", qtc="", qdc="")
    options = dict(init="thresholds", max_iters=2, tol=0.0, progress=False)
    from_file = fit(spec, tmp_path / "frames.parquet", "em", **options)
    in_memory = fit(spec, interleaved, "em", **options)
    for a, b in zip(jax.tree.leaves(from_file.params), jax.tree.leaves(in_memory.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    write_tracks(hide, tmp_path / "hidden.parquet")
    fit(spec, tmp_path / "hidden.parquet", "em", **options)  # unlabelled, interleaved: fits
    supervised = fit(spec, tmp_path / "frames.parquet")
    np.testing.assert_array_equal(supervised.params.transitions[0], fit(spec, df).params.transitions[0])


SHARD_SCRIPT = textwrap.dedent("""
    import json, sys
    sys.path.insert(0, "tests")
    import jax, numpy as np
    from specs import small_dbn
    from qsr_kinematics.learning.em import EMOptions, array_source, fit_em
    from qsr_kinematics.sampling import random_params, sample
    spec = small_dbn("full")
    _, m, _ = sample(spec, random_params(spec, 0), 5, 9, seed=1)  # 5: padded to 6 for two devices
    src = array_source(m, np.array([9, 3, 9, 2, 9], np.int32), batch_size=5)
    out = {}
    for shard in (True, False):
        p, h = fit_em(spec, src, random_params(spec, 2), EMOptions(max_iters=3, tol=0.0, progress=False,
                                                                   shard=shard))
        out[shard] = (p, h["log_posterior"])
    diff = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
               for a, b in zip(jax.tree.leaves(out[True][0]), jax.tree.leaves(out[False][0])))
    print(json.dumps({"devices": jax.device_count(), "max_param_diff": diff,
                      "lp": [out[True][1], out[False][1]]}))
""")


def test_two_devices_give_the_same_parameters_as_one():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", OPENBLAS_NUM_THREADS="1",
               PYTHONPATH=ROOT)
    out = subprocess.run([sys.executable, "-c", SHARD_SCRIPT], capture_output=True, text=True, env=env, cwd=ROOT,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["devices"] == 2
    assert res["max_param_diff"] < 1e-4
    np.testing.assert_allclose(res["lp"][0], res["lp"][1], rtol=1e-5)


def test_fit_methods_and_restarts():
    spec = small_dbn("diag")
    df = _tracks(spec, n=5, t=8)
    model, hist = fit(spec, df.drop(columns=["rcc"]), method="em", init="random", restarts=2, max_iters=3,
                      progress=False, history=True)
    assert len(hist["restarts"]) == 2 and hist["best_restart"] in (0, 1)
    best = max(h["log_posterior"][-1] for h in hist["restarts"])
    assert hist["log_posterior"][-1] == best
    assert model.info["method"] == "em" and model.info["sequences"] == 5
    sup = fit(spec, df)  # the default stays supervised counting
    assert sup.info["method"] == "supervised"
    with pytest.raises(QSRKError, match="method"):
        fit(spec, df, method="magic")
    with pytest.raises(QSRKError, match="init"):
        fit(spec, df, method="em", init="nope", progress=False)
    with pytest.raises(QSRKError, match="label column"):
        fit(spec, df.drop(columns=["rcc"]))


def test_a_list_of_inits_runs_one_start_each_then_random_ones(capsys, tmp_path):
    """init=[...]: one EM run per init in order, then random starts up to `restarts`; the best log-posterior is
    kept; each run's start is the named init's (the same history as a fit from it alone). The default runs
    ["thresholds", "labels"] on semi-supervised data only (default_init). The CLI reads --init a,b as a list."""
    from qsr_kinematics import cli
    from qsr_kinematics.learning.em import Chunk
    from qsr_kinematics.learning.fit import INITS, default_init, start_list

    assert cli.INITS == INITS  # spelt out in the CLI, which starts without jax
    assert start_list("labels", 1) == ["labels"]
    assert start_list(("thresholds", "labels"), 3) == ["thresholds", "labels", "random"]
    assert start_list(["kmeans", "labels"], 1) == ["kmeans", "labels"]
    params = random_params(small_dbn("diag"), 0)
    assert start_list(params, 2) == [params, "random"]  # a Params (a NamedTuple) is one start
    with pytest.raises(QSRKError, match="non-empty"):
        start_list([], 1)
    with pytest.raises(QSRKError, match="'nope'"):
        start_list(["labels", "nope"], 1)
    lab = np.zeros((2, 4, 3), np.int32)
    lab[1, 3] = -1  # padding beyond length 3: not a step
    assert default_init(Chunk(None, np.array([4, 3]), None)) == "thresholds"
    assert default_init(Chunk(None, np.array([4, 3]), lab)) == "thresholds"  # every step labelled
    first_frame = lab.copy()
    first_frame[:, 0, 1] = -1  # one variable unlabelled on the first frames only: still labelled everywhere
    assert default_init(Chunk(None, np.array([4, 3]), first_frame)) == "thresholds"
    never = lab.copy()
    never[..., 0] = -1  # a variable never labelled: no labels start
    never[0, 1] = -1
    assert default_init(Chunk(None, np.array([4, 3]), never)) == "thresholds"
    semi = lab.copy()
    semi[0, 1] = -1  # one step labelled in no variable
    assert default_init(Chunk(None, np.array([4, 3]), semi)) == ["thresholds", "labels"]
    spec = small_dbn("diag")
    df = _tracks(spec, n=6, t=10)
    partial = df.copy()
    hidden = np.random.default_rng(0).random(len(df)) < 0.7
    for v in spec.variables:
        partial[v.label_column] = partial[v.label_column].where(~hidden)
    opts = dict(method="em", max_iters=3, progress=False, history=True)
    _, hist = fit(spec, partial, init=["thresholds", "labels"], restarts=3, **opts)
    assert len(hist["restarts"]) == 3
    scores = [h["log_posterior"][-1] for h in hist["restarts"]]
    assert hist["best_restart"] == int(np.argmax(scores)) and hist["log_posterior"][-1] == max(scores)
    for r, init in enumerate(["thresholds", "labels"]):
        _, alone = fit(spec, partial, init=init, **opts)
        np.testing.assert_allclose(hist["restarts"][r]["log_posterior"], alone["log_posterior"], rtol=1e-6)
    _, default = fit(spec, partial, **opts)  # semi-supervised: the default runs both informed starts
    assert len(default["restarts"]) == 2
    informed = hist["restarts"][int(np.argmax(scores[:2]))]  # the better of the list's two informed starts
    np.testing.assert_allclose(default["log_posterior"], informed["log_posterior"], rtol=1e-6)
    _, unlabelled = fit(spec, df.drop(columns=[v.label_column for v in spec.variables]), **opts)
    assert len(unlabelled["restarts"]) == 1
    tracks = tmp_path / "partial.csv"
    write_tracks(partial, tracks)
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(spec.to_json())
    out = tmp_path / "m.npz"
    assert cli.main(["fit", "--spec", str(spec_file), "--tracks", str(tracks), "--out", str(out),
                     "--method", "em", "--init", "thresholds,labels", "--max-iters", "3", "--no-progress"]) == 0
    assert out.exists()
    with pytest.raises(SystemExit):
        cli.main(["fit", "--spec", "qsrnet", "--tracks", str(tracks), "--out", str(tmp_path / "n.npz"),
                  "--method", "em", "--init", "thresholds,nope"])
    assert "'nope'" in capsys.readouterr().err


def test_semi_supervised_labels_clamp_in_em():
    """Labels present on some rows clamp their variables: under the EM fit the smoothed marginal of a clamped
    variable is one-hot on its label, and clamping every variable at every step scores log p(m, z), equal to the
    path's probability computed by hand."""
    import reference as ref

    from qsr_kinematics.inference import engine_for
    from qsr_kinematics.tracks import tracks_to_batch

    spec = small_dbn("full")
    df = _tracks(spec, n=6, t=10)
    full = tracks_to_batch(df, spec.metric_columns, spec.label_sets)
    rng = np.random.default_rng(0)
    df.loc[rng.random(len(df)) < 0.7, ["rcc", "qtc", "qdc"]] = ""
    model, hist = fit(spec, df, method="em", init="labels", max_iters=5, progress=False, history=True)
    assert np.all(np.diff(hist["log_posterior"]) >= -1e-3)
    batch = tracks_to_batch(df, spec.metric_columns, spec.label_sets)
    engine = engine_for(spec)
    marginals = engine.smooth(model.params, batch.metrics, batch.lengths, batch.labels).marginals
    clamped = 0
    for v, marg in enumerate(marginals[name] for name in spec.variable_names):
        lab = batch.labels[..., v]
        on = lab >= 0
        clamped += on.sum()
        np.testing.assert_allclose(np.take_along_axis(np.asarray(marg), np.maximum(lab, 0)[..., None], -1)[on],
                                   1.0, atol=1e-6)
    assert clamped > 0.2 * batch.labels.size
    # every step clamped: log p(m, z) of the true path, from the tables and scipy's Gaussian densities
    loglik = np.asarray(engine.log_likelihood(model.params, full.metrics, full.lengths, full.labels))
    states, _, _ = ref.dense_model(spec, model.params)
    index = {z: i for i, z in enumerate(states)}
    parents = [[spec.index(p) for p in var.parents] for var in spec.variables]
    for b in range(len(full.lengths)):
        n = full.lengths[b]
        z = [tuple(int(i) for i in full.labels[b, t]) for t in range(n)]
        by_hand = np.log(np.asarray(model.params.initial[0], np.float64)[z[0]])
        for prev, nxt in zip(z, z[1:], strict=False):
            by_hand += sum(np.log(float(model.params.transitions[v][tuple(prev[u] for u in parents[v]) + (nxt[v],)]))
                           for v in range(len(spec.variables)))
        emissions = ref.emission_loglik(spec, model.params, states, full.metrics[b, :n].astype(np.float64))
        by_hand += sum(emissions[t, index[z[t]]] for t in range(n))
        assert loglik[b] == pytest.approx(by_hand, rel=1e-5, abs=1e-3)


def test_cli_fit_em_show_and_errors(tmp_path, capsys):
    spec = qsrnet()
    df = _tracks(spec, n=4, t=12)
    tracks = tmp_path / "t.csv"
    write_tracks(df.drop(columns=["rcc", "qtc", "qdc"]), tracks)
    out = tmp_path / "m.npz"
    assert main(["fit", "--spec", "qsrnet", "--tracks", str(tracks), "--out", str(out), "--method", "em",
                 "--max-iters", "2", "--no-progress", "--init", "thresholds"]) == 0
    model = load_model(out)
    assert model.info["method"] == "em"
    capsys.readouterr()
    assert main(["show", str(out), "--top", "2"]) == 0
    text = capsys.readouterr().out
    assert "top transitions of R" in text and "P(R' = " in text and "| R = " in text
    assert describe_model(model).count("P(Q' = ") == 5
    # bad inputs: one line on stderr, exit 2, and no model file written
    bad = tmp_path / "bad.csv"
    d2 = df.copy()
    d2["rcc"] = "XX"
    write_tracks(d2, bad)
    out2 = tmp_path / "none.npz"
    assert main(["fit", "--spec", "qsrnet", "--tracks", str(bad), "--out", str(out2), "--method", "em",
                 "--no-progress"]) == 2
    assert "unknown label 'XX'" in capsys.readouterr().err
    d3 = df.drop(columns=["rcc", "qtc", "qdc"])
    d3["m2"] = np.nan
    write_tracks(d3, bad)
    assert main(["fit", "--spec", "qsrnet", "--tracks", str(bad), "--out", str(out2), "--method", "em",
                 "--no-progress"]) == 2
    assert "'m2'" in capsys.readouterr().err
    assert main(["fit", "--spec", "qsrnet", "--tracks", str(tracks), "--out", str(out2), "--restarts", "2"]) == 2
    assert not out2.exists()


def test_em_recovery_smoke():
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=ROOT)
    out = subprocess.run([sys.executable, "experiments/em_recovery.py", "--smoke"], capture_output=True, text=True,
                         env=env, cwd=ROOT, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["em_log_posterior_monotone"]
    assert set(res["em_accuracy"]) == {"R", "Q", "D"}
