"""Spec-declared baselines: rule evaluation, `qsrk baseline`, the thresholds and kmeans starts of EM."""

import json

import numpy as np
import pandas as pd
import pytest

from qsr_kinematics.baseline import (
    BuiltinBaseline,
    ComponentsBaseline,
    MapBaseline,
    ThresholdBaseline,
    baseline_labels,
    one_container_per_episode,
)
from qsr_kinematics.calculi import (
    Thresholds,
    dead_zone_from_rates,
    rcc_from_centre_distance,
    threshold_labels,
)
from qsr_kinematics.cli import main
from qsr_kinematics.errors import QSRKError
from qsr_kinematics.learning import fit
from qsr_kinematics.learning.fit import initial_params, threshold_pseudo_labels
from qsr_kinematics.learning.kmeans import kmeans_pseudo_labels
from qsr_kinematics.pipeline import baseline_predict, thresholds_predict
from qsr_kinematics.rules import ThresholdRule
from qsr_kinematics.sampling import random_params, sample
from qsr_kinematics.spec import ModelSpec, independent_hmms, qsrnet

# ---- a custom vocabulary in pixels: RCC {DC, PO, PP} from the gap m1 (negative = overlap depth), a
# one-symbol QTC {-, 0, +} from the rate m3, no QDC; m7 the share of the subject covered by the object
RCC_RULE = {"kind": "threshold", "metric": "m1", "boundaries": [-20.0, 2.0], "intervals": ["PP", "PO", "DC"]}
QTC_RULE = {"kind": "threshold", "metric": "m3", "boundaries": [-4.0, 4.0], "intervals": ["-", "0", "+"]}


def box_spec(rules: bool = True) -> ModelSpec:
    variables = [{"name": "R", "labels": ["DC", "PO", "PP"], "parents": ["R"], "label_column": "rcc"},
                 {"name": "Q", "labels": ["-", "0", "+"], "parents": ["Q"], "label_column": "qtc"}]
    if rules:
        variables[0]["baseline"], variables[1]["baseline"] = RCC_RULE, QTC_RULE
    return ModelSpec.from_dict({"name": "boxes", "variables": variables, "initial": "independent",
                                "observations": [{"name": "contact", "metrics": ["m1", "m7"], "given": ["R"]},
                                                 {"name": "motion", "metrics": ["m3"], "given": ["Q"]}]})


def box_table(sequences: int = 6, steps: int = 80, seed: int = 0) -> pd.DataFrame:
    """Sticky Markov chains of R and Q with pixel-scale metrics: m1 ~ N(60, 15) / N(-8, 4) / N(-45, 8) for
    DC / PO / PP, m7 ~ 0 / 0.3 / 0.95 (+ noise), m3 ~ N(-12, 3) / N(0, 1.5) / N(12, 3) px/s for - / 0 / +."""
    rng = np.random.default_rng(seed)
    rows = []
    for s in range(sequences):
        r, q = rng.integers(3), rng.integers(3)
        for k in range(steps):
            r = r if rng.random() < 0.93 else rng.integers(3)
            q = q if rng.random() < 0.9 else rng.integers(3)
            rows.append({"sequence": f"s{s}", "t": 0.1 * k, "subject": "hand", "object": "cup",
                         "m1": rng.normal((60, -8, -45)[r], (15, 4, 8)[r]),
                         "m7": float(np.clip(rng.normal((0.0, 0.3, 0.95)[r], 0.04), 0, 1)),
                         "m3": rng.normal((-12, 0, 12)[q], (3, 1.5, 3)[q]),
                         "rcc": ("DC", "PO", "PP")[r], "qtc": "-0+"[q]})
    return pd.DataFrame(rows)


def hand_coded(df: pd.DataFrame) -> dict[str, np.ndarray]:
    m1, m3 = df["m1"].to_numpy(), df["m3"].to_numpy()
    rcc = np.where(m1 < -20, "PP", np.where(m1 < 2, "PO", "DC")).astype(object)
    qtc = np.where(m3 < -4, "-", np.where(m3 < 4, "0", "+")).astype(object)
    rcc[np.isnan(m1)] = ""
    qtc[np.isnan(m3)] = ""
    return {"rcc": rcc, "qtc": qtc}


def test_qsrk_baseline_is_the_hand_coded_rule_and_evaluates(tmp_path, capsys):
    df = box_table()
    df.loc[3, "m1"] = np.nan  # undefined: no label
    df.loc[4, "m1"], df.loc[5, "m3"] = 2.0, -4.0  # at a boundary: the upper interval (left-closed)
    tracks, spec_file, out = tmp_path / "t.csv", tmp_path / "spec.json", tmp_path / "pred.csv"
    df.drop(columns=["rcc", "qtc"]).to_csv(tracks, index=False)  # no m2, m4, m5: not needed
    df.to_csv(tmp_path / "truth.csv", index=False)
    spec_file.write_text(box_spec().to_json())
    assert main(["baseline", "--spec", str(spec_file), "--tracks", str(tracks), "--out", str(out)]) == 0
    pred = pd.read_csv(out, keep_default_na=False)
    assert list(pred.columns) == ["sequence", "t", "subject", "object", "rcc", "qtc"]
    expected = hand_coded(df)
    for col in ("rcc", "qtc"):
        assert pred[col].tolist() == expected[col].tolist()
    assert pred["rcc"][3] == "" and pred["rcc"][4] == "DC" and pred["qtc"][5] == "0"
    capsys.readouterr()
    assert main(["evaluate", "--pred", str(out), "--truth", str(tmp_path / "truth.csv"), "--missing", "wrong",
                 "--json"]) == 0
    scores = json.loads(capsys.readouterr().out)
    assert scores["rcc"] > 85 and scores["qtc"] > 85  # the rules sit between the classes' means


def test_qsrk_baseline_refuses_variables_without_a_rule(tmp_path, capsys):
    spec = json.loads(box_spec().to_json())
    del spec["variables"][1]["baseline"]
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    box_table(2, 10).to_csv(tmp_path / "t.csv", index=False)
    args = ["baseline", "--spec", str(tmp_path / "spec.json"), "--tracks", str(tmp_path / "t.csv"), "--out",
            str(tmp_path / "p.csv")]
    assert main(args) == 2
    assert "['Q'] declare no baseline" in capsys.readouterr().err and not (tmp_path / "p.csv").exists()
    assert main(args + ["--skip-undeclared"]) == 0
    assert list(pd.read_csv(tmp_path / "p.csv").columns) == ["sequence", "t", "subject", "object", "rcc"]
    assert main(["baseline", "--spec", str(tmp_path / "spec.json"), "--tracks", str(tmp_path / "t.csv"),
                 "--out", str(tmp_path / "t.csv")]) == 2  # the input itself: refused before any work
    assert "which is the input --tracks" in capsys.readouterr().err


def test_baseline_reports_a_column_the_table_lacks():
    with pytest.raises(QSRKError, match=r"variable 'R': its baseline reads column\(s\) \['m1'\]"):
        baseline_predict(box_spec(), box_table(1, 5).drop(columns=["m1"]))


def test_em_from_the_rules_of_a_custom_vocabulary():
    spec, df = box_spec(), box_table()
    unlabelled = df.drop(columns=["rcc", "qtc"])
    batch_labels = threshold_pseudo_labels(spec, unlabelled[["m1", "m7", "m3"]].to_numpy()[None])
    rules = hand_coded(df)
    assert [spec.variables[0].labels[i] for i in batch_labels[0, :, 0]] == rules["rcc"].tolist()
    assert [spec.variables[1].labels[i] for i in batch_labels[0, :, 1]] == rules["qtc"].tolist()
    model, hist = fit(spec, unlabelled, method="em", init="thresholds", max_iters=8, progress=False,
                      history=True)
    assert hist["log_likelihood"][-1] >= hist["log_likelihood"][0]
    mean_m1 = np.asarray(model.params.observations[0].mean)[:, 0]
    assert mean_m1[2] < mean_m1[1] < mean_m1[0]  # PP < PO < DC: the rules' labels kept their meaning


def test_em_from_kmeans_without_rules_improves_the_likelihood():
    spec, df = box_spec(rules=False), box_table().drop(columns=["rcc", "qtc"])
    metrics = df[["m1", "m7", "m3"]].to_numpy()[None]
    km = kmeans_pseudo_labels(spec, metrics, seed=0)
    assert np.array_equal(threshold_pseudo_labels(spec, metrics, seed=0), km)  # no rules: thresholds = kmeans
    assert np.array_equal(kmeans_pseudo_labels(spec, metrics, seed=0), km)  # seeded
    # clusters named by their mean first metric: label 0 the smallest m1 (the overlap), 2 the largest (apart)
    for v, col in ((0, 0), (1, 2)):
        means = [metrics[0, km[0, :, v] == i, col].mean() for i in range(3)]
        assert means[0] < means[1] < means[2]
    _, hist = fit(spec, df, method="em", init="kmeans", max_iters=10, progress=False, history=True)
    assert hist["log_likelihood"][-1] > hist["log_likelihood"][0]


def test_kmeans_start_overridden_by_true_labels():
    spec, df = box_spec(rules=False), box_table(3, 40)
    from qsr_kinematics.learning.em import Chunk
    from qsr_kinematics.tracks import tracks_to_batch

    batch = tracks_to_batch(df, spec.metric_columns, spec.label_sets)
    start = initial_params(spec, Chunk(batch.metrics, batch.lengths, batch.labels), "kmeans")
    mean_m1 = np.asarray(start.observations[0].mean)[:, 0]
    assert mean_m1[2] < mean_m1[1] < mean_m1[0]  # DC, PO, PP from the true labels, not cluster order


# ---- the presets reproduce the former hard-wired init and thresholds baseline -----------------------------
def former_threshold_pseudo_labels(spec, metrics):
    """The code of learning.fit.threshold_pseudo_labels before spec-declared baselines (frozen here)."""
    cols = spec.metric_columns
    need = ("m1", "m2", "m3", "m4", "m5")
    m = np.asarray(metrics, dtype=float)
    b, t_len = m.shape[:2]
    flat = m.reshape(-1, m.shape[-1])[:, [cols.index(x) for x in need]]
    th = threshold_labels(flat, Thresholds(qtc_dead_zone=dead_zone_from_rates(flat[:, 2:5])))
    th["rcc"] = rcc_from_centre_distance(flat[:, 0], flat[:, 1], flat[:, 3], flat[:, 4])
    th["rcc"] = one_container_per_episode(th["rcc"].reshape(b, t_len), flat[:, 3].reshape(b, t_len),
                                          flat[:, 4].reshape(b, t_len)).reshape(-1)
    out = np.full((b, t_len, len(spec.variables)), -1, np.int32)
    for v, var in enumerate(spec.variables):
        lookup = {name: i for i, name in enumerate(var.labels)}
        out[..., v] = np.array([lookup.get(s, -1) for s in th[var.label_column]], np.int32).reshape(b, t_len)
    return out


@pytest.mark.parametrize("preset", [qsrnet, independent_hmms])
def test_presets_start_em_exactly_as_before(preset):
    spec = preset()
    _, metrics, _ = sample(qsrnet(), random_params(qsrnet(), 0), 40, 60, seed=1)
    metrics = np.asarray(metrics, np.float32)  # as EM's batches hold them
    metrics[3, 45:] = np.nan  # a shorter (padded) track
    metrics[5, 10, 2] = np.nan
    new = threshold_pseudo_labels(spec, metrics)
    old = former_threshold_pseudo_labels(spec, metrics)
    assert np.array_equal(new, old)
    assert {spec.variables[0].labels[i] for i in new[..., 0].reshape(-1) if i >= 0} == set(spec.variables[0].labels)


def test_thresholds_predict_is_the_calculi_baseline_at_the_thresholds_too():
    rng = np.random.default_rng(0)
    n = 400
    df = pd.DataFrame({"sequence": "a", "t": np.arange(n) * 0.1, "subject": "s", "object": "o",
                       "m1": rng.normal(0.02, 0.02, n), "m2": rng.uniform(0, 2.5, n),
                       "m3": rng.normal(0, 0.08, n), "m4": rng.normal(0, 0.08, n), "m5": rng.normal(0, 0.08, n)})
    df.loc[0, "m1"], df.loc[1, "m3"], df.loc[2, "m4"], df.loc[3, "m2"], df.loc[4, "m5"] = 0.01, 0.05, -0.05, 1.0, np.nan
    pred = thresholds_predict(df)
    ref = threshold_labels(df[["m1", "m2", "m3", "m4", "m5"]].to_numpy())
    for col in ("rcc", "qtc", "qdc"):
        assert pred[col].tolist() == ref[col].tolist(), col


# ---- JSON and validation --------------------------------------------------------------------------------------
def test_every_kind_round_trips_through_json():
    spec = ModelSpec.from_dict({
        "name": "kinds",
        "variables": [
            {"name": "R", "labels": ["DC", "PO", "EQ", "PP", "PPi"], "parents": ["R"], "label_column": "rcc",
             "baseline": {"kind": "builtin", "name": "rcc5"}},
            {"name": "Q", "labels": ["-,-", "-,0", "-,+", "0,-", "0,0", "0,+", "+,-", "+,0", "+,+"], "parents": [],
             "baseline": {"kind": "components", "dead_zone": "fitted", "rules": [
                 {"metric": "m5", "boundaries": [-0.1, 0.1], "intervals": ["-", "0", "+"]},
                 {"metric": "m4", "boundaries": [-0.1, 0.1], "intervals": ["-", "0", "+"]}]}},
            {"name": "C", "labels": ["dc", "po", "pp"], "parents": ["C"], "label_column": "rcc3",
             "baseline": {"kind": "map", "column": "rcc8", "mapping": {"ec": "dc", "tpp": "pp", "ntpp": "pp"}}},
            {"name": "D", "labels": ["near", "far"], "parents": ["D"],
             "baseline": {"kind": "threshold", "metric": "m2", "boundaries": [1.0], "intervals": ["near", "far"]}},
        ],
        "observations": [{"name": "g", "metrics": ["m1", "m2", "m4", "m5"], "given": ["R", "Q", "D"]}]})
    assert isinstance(spec.variables[0].baseline, BuiltinBaseline)
    assert isinstance(spec.variables[1].baseline, ComponentsBaseline)
    assert isinstance(spec.variables[2].baseline, MapBaseline)
    assert isinstance(spec.variables[3].baseline, ThresholdBaseline)
    assert ModelSpec.from_json(spec.to_json()) == spec
    assert "baseline" not in json.loads(box_spec(rules=False).to_json())["variables"][0]
    for preset in (qsrnet(), independent_hmms()):
        assert ModelSpec.from_json(preset.to_json()) == preset

    # map: values already labels pass, mapped values change, empty cells stay unlabelled
    df = pd.DataFrame({"sequence": "a", "t": [0.0, 0.1, 0.2, 0.3], "subject": "s", "object": "o",
                       "rcc8": ["dc", "ec", "ntpp", None], "m2": [0.5, 1.0, 2.0, np.nan]})
    out = baseline_labels(spec, df, ["C", "D"])
    assert out["C"].tolist() == ["dc", "dc", "pp", ""] and out["D"].tolist() == ["near", "far", "far", ""]
    with pytest.raises(QSRKError, match=r"column 'rcc8' .* values \['po!'\] are neither mapped nor labels"):
        baseline_labels(spec, df.assign(rcc8=["po!", "dc", "dc", "dc"]), ["C"])
    with pytest.raises(QSRKError, match=r"variable\(s\) \['X'\]|not variables"):
        baseline_labels(spec, df, ["X"])


def test_fitted_dead_zone_pools_the_rules_metrics_and_keeps_the_floor():
    rules = [ThresholdRule(m, (-0.1, 0.1), ("-", "0", "+"), c) for c, m in enumerate(("m5", "m4"))]
    spec = ModelSpec.from_dict({"name": "q", "variables": [
        {"name": "Q", "labels": [f"{a},{b}" for a in "-0+" for b in "-0+"], "parents": [],
         "baseline": ComponentsBaseline(tuple(rules), "fitted").to_dict()}],
        "observations": [{"name": "g", "metrics": ["m4", "m5"], "given": ["Q"]}]})
    m5 = np.array([0.0, 0.02, -0.01, 2.0, -2.1, 0.0])
    m4 = np.array([0.01, 0.0, 0.0, 0.0, 1.0, 2.0])
    zone = dead_zone_from_rates(np.concatenate([m5, m4]))
    assert zone > 0.1
    labels = baseline_labels(spec, np.stack([m4, m5], -1)[None], columns=["m4", "m5"])["Q"][0]
    assert labels.tolist() == ["0,0", "0,0", "0,0", "+,0", "-,+", "0,+"]
    tiny = baseline_labels(spec, 0.01 * np.stack([m4, m5], -1)[None], columns=["m4", "m5"])["Q"][0]
    assert tiny.tolist() == ["0,0"] * 6  # the fitted zone is at least the declared 0.1


def _bare(rule: dict) -> dict:
    """A threshold baseline as a rule of a components baseline (no 'kind')."""
    return {k: v for k, v in rule.items() if k != "kind"}


def _spec_with(baseline, labels=("DC", "PO", "PP")):
    return {"name": "bad", "variables": [{"name": "R", "labels": list(labels), "parents": ["R"],
                                          "baseline": baseline}],
            "observations": [{"name": "g", "metrics": ["m1"], "given": ["R"]}]}


@pytest.mark.parametrize("baseline,message", [
    ({"kind": "rule"}, r"variables\[0\]\.baseline\.kind: expected one of \['threshold', 'components', 'map', "
                       r"'builtin'\], got 'rule'"),
    ("m1 > 2", r"variables\[0\]\.baseline: expected an object"),
    ({**RCC_RULE, "intervals": ["PP", "PO", "EC"]}, r"baseline: produces label\(s\) \['EC'\] that are not labels"),
    ({**RCC_RULE, "boundaries": [2.0, -20.0]}, r"baseline\.boundaries: expected strictly increasing"),
    ({**RCC_RULE, "intervals": ["PO", "DC"]}, r"baseline\.intervals: expected 3 intervals for 2 boundaries, got 2"),
    ({**RCC_RULE, "threshold": 3}, r"baseline: unknown field\(s\) \['threshold'\]"),
    ({**RCC_RULE, "dead_zone": "fitted"}, r"baseline\.boundaries: expected \[-b, b\] for a fitted dead zone"),
    ({**RCC_RULE, "boundaries": [-2.0, 2.0], "dead_zone": "auto"}, r"baseline\.dead_zone: expected one of "
                                                                    r"\['fitted'\] or none, got 'auto'"),
    ({"kind": "builtin", "name": "rcc8"}, r"baseline\.name: expected one of \['rcc5'\], got 'rcc8'"),
    ({"kind": "builtin", "name": "rcc5"}, r"produces label\(s\) \['EQ', 'PPi'\] that are not labels"),
    ({"kind": "map", "column": "rcc8", "mapping": {"ec": 1}}, r"baseline\.mapping: expected an object of value"),
    ({"kind": "map", "column": "rcc8", "mapping": {"ec": "EC"}}, r"produces label\(s\) \['EC'\]"),
    ({"kind": "components", "rules": []}, r"baseline\.rules: expected a non-empty list"),
    ({"kind": "components", "rules": [{**_bare(RCC_RULE), "component": 1}]},
     r"baseline\.rules\[0\]\.component: expected 0 \(rule c decides symbol c\), got 1"),
])
def test_validation_names_the_field_expected_and_actual(baseline, message):
    with pytest.raises(QSRKError, match=message):
        ModelSpec.from_dict(_spec_with(baseline))


def test_components_produce_tuple_labels_of_the_variable():
    two = {"kind": "components", "rules": [_bare(QTC_RULE) | {"metric": m} for m in ("m5", "m4")]}
    with pytest.raises(QSRKError, match=r"produces label\(s\) \['-,-', '-,0'"):
        ModelSpec.from_dict(_spec_with(two, labels=("-", "0", "+")))
