"""Deterministic baselines declared by a spec: how each variable's label follows from the table, without a model.

A variable's `baseline` (spec.Variable.baseline, JSON field "baseline") is one of
  threshold   one ThresholdRule: label = the rule's label of the interval the metric lies in;
  components  one ThresholdRule per symbol of a tuple label: label = ",".join(symbol_0, symbol_1, ...);
  map         a text column the table already has (e.g. rcc8 from `qsrk qsrlib`), relabelled by a mapping;
  builtin     a named heuristic of the calculi: "rcc5" = calculi.rcc_from_centre_distance on m1, m2, m4, m5,
              with one container per containment episode (PP or PPi decided once per run).
threshold and components take `"dead_zone": "fitted"`: each rule is a sign rule (boundaries -b, b) whose b
is replaced by the dead zone fitted to the data (calculi.dead_zone_from_rates, pooled over the rules' metrics,
at least b); |value| <= that zone is the middle symbol, the calculi's convention.

`baseline_labels(spec, data)` evaluates them, on a track table or on padded metric arrays; the `qsrk baseline`
command, pipeline.thresholds_predict and the "thresholds" initialisation of EM all call it.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from .calculi import RCC5, Thresholds, dead_zone_from_rates, rcc_from_centre_distance
from .errors import QSRKError, shown
from .rules import ThresholdRule, qdc_rule, qtc_rules

if TYPE_CHECKING:
    from .spec import ModelSpec

BASELINE_KINDS = ("threshold", "components", "map", "builtin")
BUILTIN_COLUMNS = {"rcc5": ("m1", "m2", "m4", "m5")}  # builtin name -> the metric columns it reads
BUILTIN_LABELS = {"rcc5": RCC5}
DEAD_ZONES = ("fitted",)


@dataclass(frozen=True)
class ThresholdBaseline:
    """label = rule.intervals[i][0] where the rule's metric lies in interval i."""

    rule: ThresholdRule
    dead_zone: str | None = None

    @property
    def columns(self) -> tuple[str, ...]:
        return (self.rule.metric,)

    def produced_labels(self) -> tuple[str, ...]:
        return tuple(iv[0] for iv in self.rule.intervals)

    def to_dict(self) -> dict:
        return {"kind": "threshold", **self.rule.to_dict(), **_dead_zone_dict(self.dead_zone)}


@dataclass(frozen=True)
class ComponentsBaseline:
    """label = ",".join(rules[c]'s symbol for c in order): rule c decides symbol c of a tuple label."""

    rules: tuple[ThresholdRule, ...]
    dead_zone: str | None = None

    @property
    def columns(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(r.metric for r in self.rules))

    def produced_labels(self) -> tuple[str, ...]:
        return tuple(",".join(s) for s in itertools.product(*[[iv[0] for iv in r.intervals] for r in self.rules]))

    def to_dict(self) -> dict:
        return {"kind": "components", "rules": [r.to_dict() for r in self.rules], **_dead_zone_dict(self.dead_zone)}


@dataclass(frozen=True)
class MapBaseline:
    """label = mapping[value] of a text column; a value that is already a label passes unchanged."""

    column: str
    mapping: tuple[tuple[str, str], ...]  # (value, label) pairs: hashable, unlike a dict

    @property
    def columns(self) -> tuple[str, ...]:
        return (self.column,)

    def produced_labels(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(lab for _, lab in self.mapping))

    def to_dict(self) -> dict:
        return {"kind": "map", "column": self.column, "mapping": dict(self.mapping)}


@dataclass(frozen=True)
class BuiltinBaseline:
    """A named heuristic of the calculi (BUILTIN_COLUMNS, see the module docstring)."""

    name: str

    @property
    def columns(self) -> tuple[str, ...]:
        return BUILTIN_COLUMNS.get(self.name, ())

    def produced_labels(self) -> tuple[str, ...]:
        return BUILTIN_LABELS.get(self.name, ())

    def to_dict(self) -> dict:
        return {"kind": "builtin", "name": self.name}


Baseline = ThresholdBaseline | ComponentsBaseline | MapBaseline | BuiltinBaseline


def _dead_zone_dict(dead_zone: str | None) -> dict:
    return {} if dead_zone is None else {"dead_zone": dead_zone}


# ---- JSON and validation ------------------------------------------------------------------------------------
def _check_fields(d: Mapping, where: str, allowed: Sequence[str]) -> None:
    unknown = sorted(set(d) - set(allowed))
    if unknown:
        raise QSRKError(f"{where}: unknown field(s) {unknown}; expected some of {list(allowed)}")


def baseline_from_dict(d: Mapping, where: str = "baseline") -> Baseline:
    """A Baseline from its JSON form (see the module docstring); QSRKError naming the field otherwise."""
    if not isinstance(d, Mapping):
        raise QSRKError(f"{where}: expected an object with a 'kind' of {list(BASELINE_KINDS)}, got {d!r}")
    kind = d.get("kind")
    if kind not in BASELINE_KINDS:
        raise QSRKError(f"{where}.kind: expected one of {list(BASELINE_KINDS)}, got {kind!r}")
    if kind == "threshold":
        _check_fields(d, where, ("kind", "metric", "boundaries", "intervals", "component", "dead_zone"))
        return ThresholdBaseline(ThresholdRule.from_dict(d, where), d.get("dead_zone"))
    if kind == "components":
        _check_fields(d, where, ("kind", "rules", "dead_zone"))
        rules = d.get("rules")
        if isinstance(rules, str) or not isinstance(rules, Sequence) or not rules:
            raise QSRKError(f"{where}.rules: expected a non-empty list of threshold rules, got {rules!r}")
        parsed = []
        for c, r in enumerate(rules):
            if isinstance(r, Mapping):
                _check_fields(r, f"{where}.rules[{c}]", ("metric", "boundaries", "intervals", "component"))
                r = {**r, "component": r.get("component", c)}
            parsed.append(ThresholdRule.from_dict(r, f"{where}.rules[{c}]"))
        return ComponentsBaseline(tuple(parsed), d.get("dead_zone"))
    if kind == "map":
        _check_fields(d, where, ("kind", "column", "mapping"))
        mapping = d.get("mapping")
        if not isinstance(mapping, Mapping) or not all(isinstance(k, str) and isinstance(v, str)
                                                       for k, v in mapping.items()):
            raise QSRKError(f"{where}.mapping: expected an object of value -> label strings, got {mapping!r}")
        return MapBaseline(d.get("column"), tuple(mapping.items()))
    _check_fields(d, where, ("kind", "name"))
    return BuiltinBaseline(d.get("name"))


def validate_baseline(baseline, where: str, labels: Sequence[str]) -> None:
    """Raise QSRKError (naming `where`, expected and actual) unless `baseline` is well formed for a variable
    with these labels: every label it can produce is one of them. Metric columns are checked against the
    table when it is evaluated (baseline_labels)."""
    if not isinstance(baseline, ThresholdBaseline | ComponentsBaseline | MapBaseline | BuiltinBaseline):
        raise QSRKError(f"{where}: expected a baseline of kind {list(BASELINE_KINDS)}, got {type(baseline).__name__}")
    if isinstance(baseline, BuiltinBaseline) and baseline.name not in BUILTIN_COLUMNS:
        raise QSRKError(f"{where}.name: expected one of {list(BUILTIN_COLUMNS)}, got {baseline.name!r}")
    if isinstance(baseline, MapBaseline):
        if not isinstance(baseline.column, str) or not baseline.column:
            raise QSRKError(f"{where}.column: expected a column name, got {baseline.column!r}")
        if not baseline.mapping:
            raise QSRKError(f"{where}.mapping: expected at least one value -> label, got none")
    rules = ((baseline.rule,) if isinstance(baseline, ThresholdBaseline)
             else baseline.rules if isinstance(baseline, ComponentsBaseline) else ())
    for c, rule in enumerate(rules):
        at = f"{where}.rules[{c}]" if isinstance(baseline, ComponentsBaseline) else where
        # the rule decides its own symbols: checked here against what it produces, not the variable's labels
        rule.validate(at, [iv[0] for iv in rule.intervals] if rule.component is None else [])
        if isinstance(baseline, ComponentsBaseline) and rule.component != c:
            raise QSRKError(f"{at}.component: expected {c} (rule c decides symbol c), got {rule.component!r}")
        if isinstance(baseline, ThresholdBaseline) and rule.component is not None:
            raise QSRKError(f"{at}.component: expected none for a threshold baseline (use kind 'components' for "
                            f"tuple labels), got {rule.component!r}")
        if baseline.dead_zone is not None:
            b = rule.boundaries
            if len(b) != 2 or b[0] != -b[1]:
                raise QSRKError(f"{at}.boundaries: expected [-b, b] for a fitted dead zone, got {shown(list(b))}")
    if isinstance(baseline, ThresholdBaseline | ComponentsBaseline) and baseline.dead_zone not in (None, *DEAD_ZONES):
        raise QSRKError(f"{where}.dead_zone: expected one of {list(DEAD_ZONES)} or none, got {baseline.dead_zone!r}")
    unknown = [lab for lab in baseline.produced_labels() if lab not in labels]
    if unknown:
        raise QSRKError(f"{where}: produces label(s) {unknown[:5]} that are not labels of the variable; expected "
                        f"labels from {list(labels)}")


# ---- evaluation ---------------------------------------------------------------------------------------------
def baseline_labels(spec: ModelSpec, data, variables: Sequence[str] | None = None,
                    columns: Sequence[str] | None = None, source: str = "tracks") -> dict[str, np.ndarray]:
    """The baseline label of each variable, "" where it is undefined (a NaN metric, an empty text cell).

    data: a track table (DataFrame) -> {variable name: [N] object array, one label per row}; or metrics
    [B, T, M] (float, NaN = missing or padding) whose columns are `columns` (default spec.metric_columns)
    -> {variable name: [B, T] object array}. variables: default every variable that declares a baseline;
    naming one without raises QSRKError. Rows are grouped into tracks (sequence, subject, object) in time
    order, which the builtin rcc5 needs; a fitted dead zone is fitted to all of `data`.
    """
    chosen = _chosen(spec, variables)
    if isinstance(data, pd.DataFrame):
        get, rows = _table_columns(spec, data, chosen, source)
    else:
        metrics = np.asarray(data, dtype=float)
        names = tuple(spec.metric_columns if columns is None else columns)
        if metrics.ndim != 3 or metrics.shape[-1] != len(names):
            raise QSRKError(f"metrics: expected shape [B, T, {len(names)}] (columns {list(names)}), got "
                            f"{list(metrics.shape)}")
        for var in chosen:
            missing = [c for c in var.baseline.columns if c not in names]
            if missing:
                raise QSRKError(f"variable {var.name!r}: its baseline reads column(s) {missing}; expected them "
                                f"among the metrics {list(names)}")

        def get(col):
            return metrics[..., names.index(col)]

        rows = None
    out = {}
    for var in chosen:
        lab = _evaluate(var.baseline, get, var.labels, f"variable {var.name!r} baseline", source)
        if rows is not None:
            flat = np.full(len(data), "", dtype=object)
            flat[rows[rows >= 0]] = lab[rows >= 0]
            lab = flat
        out[var.name] = lab
    return out


def effective_baseline(spec: ModelSpec, var) -> Baseline | None:
    """A variable's declared baseline, or the one its noisy-threshold observation groups imply: the rule of
    its one threshold group, or one rule per symbol when its threshold groups decide every component (the
    same rule is the model's observation and the baseline: rules.py)."""
    if var.baseline is not None:
        return var.baseline
    rules = [g.rule for g in spec.observations if g.kind == "threshold" and g.given == (var.name,)]
    whole = [r for r in rules if r.component is None]
    if len(whole) == 1:
        return ThresholdBaseline(whole[0])
    by_component = {r.component: r for r in rules if r.component is not None}
    n = len(var.labels[0].split(","))
    if rules and len(by_component) == n == len(rules) and set(by_component) == set(range(n)):
        return ComponentsBaseline(tuple(by_component[c] for c in range(n)))
    return None


def _with_effective(spec: ModelSpec, var):
    """The variable with its effective baseline in place of the declared one."""
    import dataclasses

    base = effective_baseline(spec, var)
    return var if base is var.baseline else dataclasses.replace(var, baseline=base)


def _chosen(spec: ModelSpec, variables: Sequence[str] | None):
    if variables is None:
        return [_with_effective(spec, v) for v in spec.variables if effective_baseline(spec, v) is not None]
    unknown = [n for n in variables if n not in spec.variable_names]
    if unknown:
        raise QSRKError(f"variables: {unknown} are not variables of spec {spec.name!r}; expected some of "
                        f"{list(spec.variable_names)}")
    missing = [n for n in variables if effective_baseline(spec, spec.variable(n)) is None]
    if missing:
        raise QSRKError(f"spec {spec.name!r}: variable(s) {missing} declare no baseline (field 'baseline') and "
                        "have no threshold observation groups to imply one; expected a baseline rule for each "
                        "(docs/spec.md)")
    return [_with_effective(spec, spec.variable(n)) for n in variables]


def _table_columns(spec: ModelSpec, df: pd.DataFrame, chosen, source: str):
    """(get(column) -> [B, T] array, rows [B, T] source row or -1) of a track table's needed columns."""
    from .tracks import tracks_to_batch

    text = {var.baseline.column for var in chosen if isinstance(var.baseline, MapBaseline)}
    needed = list(dict.fromkeys(c for var in chosen for c in var.baseline.columns))
    for var in chosen:
        missing = [c for c in var.baseline.columns if c not in df.columns]
        if missing:
            raise QSRKError(f"{source}: variable {var.name!r}: its baseline reads column(s) {missing}, which the "
                            f"table does not have (have {list(df.columns)})")
    numeric = [c for c in needed if c not in text]
    rows = tracks_to_batch(df, numeric, {}, source).rows  # checks the keys, times and numeric columns
    valid = rows >= 0

    def get(col):
        if col in text:
            values = df[col].astype(object).where(df[col].notna(), "").astype(str).to_numpy(dtype=object)
            out = np.full(rows.shape, "", dtype=object)
        else:  # float64 from the table itself: the batch's float32 would move values across a threshold
            values = pd.to_numeric(df[col]).to_numpy(dtype=float)
            out = np.full(rows.shape, np.nan)
        out[valid] = values[rows[valid]]
        return out

    return get, rows


def _evaluate(baseline: Baseline, get, labels: Sequence[str], where: str, source: str) -> np.ndarray:
    """[B, T] object array of labels ("" undefined) of one variable."""
    if isinstance(baseline, BuiltinBaseline):  # "rcc5", the only builtin
        m1, m2, m4, m5 = (get(c) for c in BUILTIN_COLUMNS["rcc5"])
        rcc = rcc_from_centre_distance(m1, m2, m4, m5)
        return one_container_per_episode(rcc, m4, m5)
    if isinstance(baseline, MapBaseline):
        mapping = dict(baseline.mapping)
        values = get(baseline.column)
        known = set(mapping) | set(labels) | {""}
        unknown = sorted(set(values.reshape(-1)) - known)
        if unknown:
            raise QSRKError(f"{source}: column {baseline.column!r} ({where}): values {unknown[:5]} are neither "
                            f"mapped nor labels; expected values from {sorted(known - {''})[:10]}")
        return np.vectorize(lambda s: mapping.get(s, s), otypes=[object])(values) if values.size else values
    rules = (baseline.rule,) if isinstance(baseline, ThresholdBaseline) else baseline.rules
    values = [get(r.metric) for r in rules]
    if baseline.dead_zone == "fitted":
        rules = _fitted_dead_zone(rules, values)
    # interval index per rule -> one code per step -> the joined label of the codes (no per-step strings)
    idx = [r.interval_index(v) for r, v in zip(rules, values, strict=True)]
    sizes = [len(r.intervals) for r in rules]
    code = np.ravel_multi_index([np.maximum(i, 0) for i in idx], sizes)
    table = np.array([",".join(s) for s in itertools.product(*[[iv[0] for iv in r.intervals] for r in rules])],
                     dtype=object)
    out = table[code]
    out[np.any([i < 0 for i in idx], axis=0)] = ""
    return out


def _fitted_dead_zone(rules: Sequence[ThresholdRule], values: Sequence[np.ndarray]) -> tuple[ThresholdRule, ...]:
    """Sign rules with boundaries (-z, z+) for z = max(the dead zone fitted to all `values`, the rule's b):
    left-closed intervals with z+ the next float above z make |value| <= z the middle symbol exactly."""
    fitted = dead_zone_from_rates(np.concatenate([np.ravel(v) for v in values]), floor=0.0)
    out = []
    for r in rules:
        z = max(fitted, r.boundaries[1])
        out.append(replace(r, boundaries=(-z, float(np.nextafter(z, np.inf)))))
    return tuple(out)


def one_container_per_episode(rcc: np.ndarray, m4: np.ndarray, m5: np.ndarray) -> np.ndarray:
    """RCC labels [B, T] (object array) with each run of consecutive PP / PPi steps of a track relabelled as a
    whole: PP when the subject's speed summed over the run, sum |m5|, is at least the object's, sum |m4|.

    Containment lasts, and one object is the container throughout; step by step the two speeds are equal
    (both noise) whenever neither object moves, so a per-step choice would flip at random within an episode.
    """
    inside = (rcc == "PP") | (rcc == "PPi")
    if not inside.any():
        return rcc
    starts = inside & ~np.pad(inside, ((0, 0), (1, 0)))[:, :-1]  # a run starts at t = 0 or after a gap
    run = np.cumsum(starts.reshape(-1)).reshape(rcc.shape) - 1
    lead = np.nan_to_num(np.abs(m5)) - np.nan_to_num(np.abs(m4))
    score = np.bincount(run[inside], weights=lead[inside], minlength=int(starts.sum()))
    out = rcc.copy()
    out[inside] = np.where(score[run[inside]] >= 0, "PP", "PPi")
    return out


# ---- the calculi's baselines --------------------------------------------------------------------------------
def preset_baselines(rcc_labels: Sequence[str], qtc_labels: Sequence[str], qdc_labels: Sequence[str]
                     ) -> tuple[Baseline | None, Baseline | None, Baseline | None]:
    """The baselines of the presets' R, Q, D (the rules EM's "thresholds" start has always used), each None
    where the preset's labels are not the calculus' (a rule may only produce the variable's labels):
    R builtin rcc5; Q the sign of m5, m4, m3 with a fitted dead zone (at least Thresholds.qtc_dead_zone);
    D the centre distance m2 binned at calculi.QDC_BOUNDARIES."""
    rcc = BuiltinBaseline("rcc5")
    qtc = ComponentsBaseline(qtc_rules(), "fitted")
    qdc = ThresholdBaseline(qdc_rule())
    return tuple(b if set(b.produced_labels()) <= set(labels) else None
                 for b, labels in ((rcc, rcc_labels), (qtc, qtc_labels), (qdc, qdc_labels)))


def thresholds_spec(thresholds: Thresholds | None = None) -> ModelSpec:
    """qsrnet() whose baselines are the calculi's fixed thresholds (calculi.threshold_labels): RCC DC / PO from
    m1 > contact_distance, QTC symbols |rate| <= qtc_dead_zone as "0", QDC from m2 (pipeline.thresholds_predict).

    The calculi count a value at the threshold as contact / still, the rules' intervals are left-closed: the
    boundary is the next float above the threshold, which gives the same labels for every float64 value."""
    from .spec import qsrnet

    th = thresholds or Thresholds()
    above = float(np.nextafter(th.contact_distance, np.inf))
    zone = float(th.qtc_dead_zone)
    rcc = ThresholdBaseline(ThresholdRule("m1", (above,), ("PO", "DC")))
    qtc = ComponentsBaseline(tuple(replace(r, boundaries=(-zone, float(np.nextafter(zone, np.inf))))
                                   for r in qtc_rules(zone)))
    qdc = ThresholdBaseline(qdc_rule("m2", th.qdc_boundaries, th.qdc_labels))
    spec = qsrnet(qdc_labels=th.qdc_labels)
    baselines = {"R": rcc, "Q": qtc, "D": qdc}
    return replace(spec, variables=tuple(replace(v, baseline=baselines[v.name]) for v in spec.variables))

