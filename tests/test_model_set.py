"""Model sets (one model per value of a column): each member is the fit of its rows alone, each track is
predicted by its member, the file round-trips bit for bit, every command that takes a model takes a set, and
the online filter over a set equals the batch filter of each pair's member."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from qsr_kinematics.cli import main
from qsr_kinematics.errors import QSRKError
from qsr_kinematics.inference import OnlineFilter, OnlineFilterSet
from qsr_kinematics.learning import fit
from qsr_kinematics.model_io import Model, load_model, save_model
from qsr_kinematics.model_set import ModelSet, describe_set, fit_by, split_by
from qsr_kinematics.pipeline import predict, sample_tracks
from qsr_kinematics.sampling import random_params
from qsr_kinematics.spec import independent_hmms, qsrnet

METRICS = ["m1", "m2", "m3", "m4", "m5"]


@pytest.fixture(scope="module")
def table():
    """Two kinds of pair drawn from two different models, their rows interleaved (sorted by time, not pair)."""
    hand = sample_tracks(Model(qsrnet(), random_params(qsrnet(), 3)), 8, 30, seed=1, subject="hand")
    human = sample_tracks(Model(qsrnet(), random_params(qsrnet(), 4)), 6, 30, seed=2, subject="human")
    both = pd.concat([hand, human], ignore_index=True)
    return both.sort_values(["t", "sequence", "subject"], kind="stable").reset_index(drop=True)


@pytest.fixture(scope="module")
def model_set(table):
    return fit_by(qsrnet(), table, "subject")


def test_each_member_is_the_fit_of_its_rows_alone(table, model_set):
    assert model_set.by == "subject" and sorted(model_set.models) == ["hand", "human"]
    assert {value: member.info["sequences"] for value, member in model_set.models.items()} == {"hand": 8, "human": 6}
    for value, member in model_set.models.items():
        alone = fit(qsrnet(), table[table.subject == value])
        for got, want in zip(jax_leaves(member.params), jax_leaves(alone.params), strict=True):
            np.testing.assert_array_equal(got, want)


def jax_leaves(params):
    import jax

    return [np.asarray(x) for x in jax.tree.leaves(params)]


@pytest.mark.parametrize("mode", ["filter", "smooth", "viterbi"])
def test_each_track_is_predicted_by_its_member_in_the_tables_row_order(table, model_set, mode):
    got = predict(model_set, table, mode)
    assert got[["sequence", "t", "subject", "object"]].equals(table[["sequence", "t", "subject", "object"]])
    for value, member in model_set.models.items():
        rows = table.subject == value
        want = predict(member, table[rows], mode).reset_index(drop=True)
        pd.testing.assert_frame_equal(got[rows.to_numpy()].reset_index(drop=True), want)
    # any index: repeated labels (a concatenation without ignore_index) route by position all the same
    repeated = table.set_axis(np.zeros(len(table), int))
    pd.testing.assert_frame_equal(predict(model_set, repeated, mode), got)
    # the two members differ, so routing matters: the hand's model on the human's rows gives other marginals
    if mode == "filter":
        rows = table.subject == "human"
        other = predict(model_set.models["hand"], table[rows], mode).reset_index(drop=True)
        assert np.abs(other["p(rcc=DC)"].to_numpy() - got[rows.to_numpy()]["p(rcc=DC)"].to_numpy()).max() > 1e-3


def test_a_set_file_round_trips_bit_for_bit(table, model_set, tmp_path):
    path = tmp_path / "set.npz"
    save_model(model_set, path)
    back = load_model(path)
    assert isinstance(back, ModelSet) and back.by == "subject" and list(back.models) == list(model_set.models)
    assert back.info == model_set.info
    for value in model_set.models:
        assert back.models[value].spec == model_set.models[value].spec
        assert back.models[value].info == json.loads(json.dumps(model_set.models[value].info))
        for got, want in zip(jax_leaves(back.models[value].params), jax_leaves(model_set.models[value].params),
                             strict=True):
            assert got.dtype == want.dtype
            np.testing.assert_array_equal(got, want)
    pd.testing.assert_frame_equal(predict(back, table, "filter"), predict(model_set, table, "filter"))


def test_a_damaged_member_is_named(model_set, tmp_path):
    path = tmp_path / "set.npz"
    save_model(model_set, path)
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    data["member.1.transitions.1"] = data["member.1.transitions.1"] * 2.0  # rows no longer sum to 1
    np.savez(tmp_path / "bad.npz", **data)
    with pytest.raises(QSRKError, match="subject human"):
        load_model(tmp_path / "bad.npz")
    twice = dict(data, set=np.array(json.dumps({"by": "subject", "values": ["hand", "hand"]})))
    np.savez(tmp_path / "twice.npz", **twice)
    with pytest.raises(QSRKError, match="distinct text"):  # one value twice would drop a member in silence
        load_model(tmp_path / "twice.npz")
    del data["member.0.spec"]
    np.savez(tmp_path / "bad2.npz", **data)
    with pytest.raises(QSRKError, match="member.0.spec"):
        load_model(tmp_path / "bad2.npz")


def test_bad_columns_and_sets_are_refused_with_the_field_named(table, model_set):
    with pytest.raises(QSRKError, match="no such column"):
        fit_by(qsrnet(), table, "camera")
    with pytest.raises(QSRKError, match="expected a track table"):
        fit_by(qsrnet(), table.to_numpy(), "subject")
    with pytest.raises(QSRKError, match="empty cell in row 3"):
        split_by(table.assign(kind=["a", "b", "a", ""] + ["a"] * (len(table) - 4)), "kind")
    # a value that changes within a track would split its past between two models
    mixed = table.assign(kind=np.where(table.t < 2.0, "early", "late"))
    with pytest.raises(QSRKError, match="one value per track"):
        fit_by(qsrnet(), mixed, "kind")
    with pytest.raises(QSRKError, match=r"no model for \['robot'\]"):
        predict(model_set, table.assign(subject=np.where(table.subject == "hand", "robot", table.subject)))
    with pytest.raises(QSRKError, match="not 't', nor 'sequence'"):
        ModelSet("t", dict(model_set.models))
    with pytest.raises(QSRKError, match="a different spec"):
        ModelSet("subject", {"hand": model_set.models["hand"],
                             "human": Model(independent_hmms(), random_params(independent_hmms(), 0))})
    with pytest.raises(QSRKError, match="expected a Model"):
        ModelSet("subject", {"hand": "model.npz"})


def test_a_set_is_described_member_by_member(model_set):
    from qsr_kinematics.learning import describe_model

    text = describe_model(model_set, top=1)
    assert text.startswith("model set: one qsrnet model per value of column 'subject' (2 models: hand, human)")
    for value, member in model_set.models.items():
        assert f"[subject = {value}]\n" + describe_model(member, top=1) in text


def test_a_set_samples_each_members_pairs_under_its_value(model_set):
    by_subject = sample_tracks(model_set, 3, 10, seed=5)
    assert sorted(by_subject.subject.unique()) == ["hand", "human"] and len(by_subject) == 2 * 3 * 10
    refit = fit_by(qsrnet(), by_subject, "subject")
    assert sorted(refit.models) == ["hand", "human"]
    # a column that is not part of the track key: sequence names carry the value, one value per track
    other = ModelSet("camera", {"cam0": model_set.models["hand"], "cam1": model_set.models["human"]})
    sampled = sample_tracks(other, 2, 5, seed=0)
    groups = split_by(sampled, "camera")
    assert sorted(groups) == ["cam0", "cam1"]
    assert all(s.startswith("cam0/") for s in groups["cam0"].sequence)


def test_the_online_set_filter_equals_each_members_batch_filter(table, model_set):
    pairs = table[["sequence", "subject", "object"]].drop_duplicates().reset_index(drop=True)
    online = OnlineFilterSet(model_set, pairs.subject)
    batch = predict(model_set, table, "filter")
    times = np.sort(table.t.unique())
    worst = 0.0  # every pair has a row at every time here, so the comparison is step for step
    for t in times:
        rows = table[table.t == t].merge(pairs.reset_index(), on=["sequence", "subject", "object"])
        x = np.full((len(pairs), len(METRICS)), np.nan, np.float32)
        x[rows["index"].to_numpy()] = rows[METRICS].to_numpy(np.float32)
        out = online.step(x)
        want = batch[batch.t == t].merge(pairs.reset_index(), on=["sequence", "subject", "object"])
        got = out.marginals["R"][want["index"].to_numpy()]
        worst = max(worst, float(np.abs(got - want[[f"p(rcc={r})" for r in qsrnet().variables[0].labels]]
                                        .to_numpy()).max()))
        assert list(out.labels["rcc"][want["index"].to_numpy()]) == list(want["rcc"])
    assert worst < 1e-4, worst
    online.reset([0])
    first = online.step(np.zeros((len(pairs), len(METRICS)), np.float32))
    assert first.marginals["R"].shape == (len(pairs), 5)
    with pytest.raises(QSRKError, match="OnlineFilterSet"):
        OnlineFilter(model_set, 3)
    with pytest.raises(QSRKError, match=r"\['robot'\] unknown"):
        OnlineFilterSet(model_set, ["hand", "robot"])


def test_every_command_that_takes_a_model_takes_a_set(table, tmp_path, capsys):
    tracks, model = tmp_path / "tracks.csv", tmp_path / "set.npz"
    table.to_csv(tracks, index=False)
    assert main(["fit", "--spec", "qsrnet", "--tracks", str(tracks), "--by", "subject", "--out", str(model)]) == 0
    assert "per subject, 2 models" in capsys.readouterr().out
    loaded = load_model(model)
    assert isinstance(loaded, ModelSet)
    from_path = fit_by(qsrnet(), tracks, "subject")  # a path is read as the CLI reads it
    for value in loaded.models:
        for got, want in zip(jax_leaves(from_path.models[value].params), jax_leaves(loaded.models[value].params),
                             strict=True):
            np.testing.assert_array_equal(got, want)
    for mode in ("filter", "smooth", "viterbi"):
        out = tmp_path / f"{mode}.csv"
        assert main([mode, "--model", str(model), "--tracks", str(tracks), "--out", str(out)]) == 0
        want = predict(loaded, table, mode)
        got = pd.read_csv(out, keep_default_na=False)
        assert list(got["rcc"]) == list(want["rcc"]) and list(got["qtc"]) == list(want["qtc"])
    assert main(["show", str(model), "--top", "1"]) == 0
    shown = capsys.readouterr().out
    assert "one qsrnet model per value of column 'subject'" in shown and "[subject = human]" in shown
    sampled = tmp_path / "sampled.csv"
    assert main(["sample", "--model", str(model), "--sequences", "2", "--steps", "4", "--out", str(sampled)]) == 0
    assert sorted(pd.read_csv(sampled).subject.unique()) == ["hand", "human"]
    # a refused --by writes nothing
    capsys.readouterr()
    assert main(["fit", "--spec", "qsrnet", "--tracks", str(tracks), "--by", "camera", "--out",
                 str(tmp_path / "none.npz")]) == 2
    err = capsys.readouterr().err
    assert "no such column" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "none.npz").exists()
    # a column with one value: a set of one model, said so (it is a plain fit under another name)
    hands = tmp_path / "hands.csv"
    table[table.subject == "hand"].to_csv(hands, index=False)
    assert main(["fit", "--spec", "qsrnet", "--tracks", str(hands), "--by", "subject", "--out",
                 str(tmp_path / "one.npz")]) == 0
    out, err = capsys.readouterr()
    assert "per subject, 1 model (hand: 8 tracks" in out
    assert "column 'subject' has one value" in err
    assert "(1 model: hand)" in describe_set(load_model(tmp_path / "one.npz"), lambda m: "")


def test_em_per_value_from_the_cli_and_refusals(table, tmp_path, capsys):
    """--by with --method em: each member is EM on its rows (the same as fit_by with those options); --by
    does not join a multi-process run."""
    tracks, model = tmp_path / "tracks.csv", tmp_path / "em_set.npz"
    table.to_csv(tracks, index=False)
    assert main(["fit", "--spec", "qsrnet", "--tracks", str(tracks), "--by", "subject", "--method", "em",
                 "--max-iters", "2", "--no-progress", "--out", str(model)]) == 0
    got = load_model(model)
    want = fit_by(qsrnet(), pd.read_csv(tracks, keep_default_na=False, na_values=[""]), "subject", "em",
                  max_iters=2, progress=False, init="thresholds")
    for value in ("hand", "human"):
        assert got.models[value].info["method"] == "em"
        for a, b in zip(jax_leaves(got.models[value].params), jax_leaves(want.models[value].params), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    capsys.readouterr()
    assert main(["fit", "--spec", "qsrnet", "--tracks", str(tracks), "--by", "subject", "--method", "em",
                 "--coordinator", "localhost:1", "--num-processes", "2", "--process-id", "0",
                 "--out", str(tmp_path / "none.npz")]) == 2
    assert "does not take --coordinator" in capsys.readouterr().err and not (tmp_path / "none.npz").exists()
