"""The declarative model spec: hidden variables, their previous-slice parents, observation groups.

A spec is plain data (frozen dataclasses), serialisable to and from JSON. The joint hidden state is the tuple
of all variables, laid out as an array [n_1, ..., n_V] in declaration order (flattened in C order, K states).
The transition factorises over the spec's parent sets: p(z' | z) = prod_v p(z'_v | z_pa(v)).
Each observation group is a density over some metric columns given some of the variables, of one kind:
"gaussian" (one Gaussian per configuration), "student_t" (a multivariate Student-t per configuration),
"mixture" (a K-component Gaussian mixture per configuration) or "threshold" (one metric given one variable
whose labels are intervals of it, rules.ThresholdRule; the noisy-threshold density of inference/kinds.py).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from .baseline import Baseline, baseline_from_dict, preset_baselines, validate_baseline
from .calculi import METRICS, QDC_BOUNDARIES, QDC_LABELS, QTC27, QTC_SYMBOLS, RCC5, Thresholds
from .errors import QSRKError
from .rules import ThresholdRule
from .tracks import ROW_COLUMNS

COVARIANCE_KINDS = ("full", "diag", "tied", "spherical")
OBSERVATION_KINDS = ("gaussian", "student_t", "mixture", "threshold")
INITIAL_KINDS = ("joint", "independent")
DEFAULT_MAX_JOINT_STATES = 20000
SPEC_FORMAT = 1


@dataclass(frozen=True)
class Variable:
    """A hidden variable: its labels, its parents in the previous time slice, its ground-truth column, and how
    its deterministic baseline is computed (None: it has none; see baseline.py and docs/spec.md).

    observed: the variable is a discrete column of the data, never hidden (e.g. whether a pair's metrics are
    seen or carried forward through an occlusion): every table a model reads must give its label_column, and
    inference clamps it at every step, so observation groups given it have parameters per value of it.
    """

    name: str
    labels: tuple[str, ...]
    parents: tuple[str, ...]
    label_column: str | None = None
    baseline: Baseline | None = None
    observed: bool = False


@dataclass(frozen=True)
class ObservationGroup:
    """m_group(t) | given(t) over the listed metric columns, a density of kind `kind` (see module docstring).

    covariance: the Gaussian / Student-t / mixture components' covariance kind. dof: student_t's degrees of
    freedom, fixed, or None to fit them. components: mixture's K. rule: threshold's intervals (its metric is
    the group's one metric, its variable the group's one given variable); fit_boundaries: threshold's
    boundaries are fitted too (else fixed at the rule's); outliers: threshold's noise is a two-scale mixture
    (a fitted share of the steps has a fitted, wider noise: perceived rates' segmentation glitches).
    """

    name: str
    metrics: tuple[str, ...]
    given: tuple[str, ...]
    covariance: str = "full"
    kind: str = "gaussian"
    dof: float | None = None
    components: int = 1
    rule: ThresholdRule | None = None
    fit_boundaries: bool = False
    outliers: bool = False

    def to_dict(self) -> dict:
        """The JSON form: only the fields of the group's kind (a Gaussian group reads as before kinds)."""
        d = {"name": self.name, "metrics": list(self.metrics), "given": list(self.given)}
        if self.kind != "threshold":
            d["covariance"] = self.covariance
        if self.kind != "gaussian":
            d["kind"] = self.kind
        if self.kind == "student_t":
            d["dof"] = self.dof
        if self.kind == "mixture":
            d["components"] = self.components
        if self.kind == "threshold":
            rule = self.rule.to_dict()
            d.update({k: rule[k] for k in ("boundaries", "intervals")})
            if self.rule.component is not None:
                d["component"] = self.rule.component
            d["fit_boundaries"] = self.fit_boundaries
            if self.outliers:  # written only when on: specs without it read as before
                d["outliers"] = True
        return d


def threshold_group(variable: Variable, metric: str, boundaries: Sequence[float] | None = None,
                    intervals: Sequence | None = None, component: int | None = None, name: str | None = None,
                    fit_boundaries: bool = False, outliers: bool = False) -> ObservationGroup:
    """A noisy-threshold group: `metric` given `variable`, whose labels (or label symbol `component`) are the
    intervals of `metric` cut at `boundaries`. Defaults from the calculi: QDC's boundaries for QDC labels;
    for a QTC symbol the dead zone [-0.05, 0.05] m/s with intervals "-", "0", "+"; intervals otherwise the
    variable's labels in order. outliers: the noise a two-scale mixture (ObservationGroup)."""
    if intervals is None:
        intervals = QTC_SYMBOLS if component is not None else variable.labels
    if boundaries is None:
        if component is not None and tuple(intervals) == QTC_SYMBOLS:
            boundaries = (-Thresholds.qtc_dead_zone, Thresholds.qtc_dead_zone)
        elif component is None and tuple(variable.labels) == QDC_LABELS:
            boundaries = QDC_BOUNDARIES
        else:
            raise QSRKError(f"threshold group for {variable.name} on {metric}: expected boundaries (no calculus "
                            f"default for labels {list(variable.labels)[:6]})")
    rule = ThresholdRule(metric, tuple(boundaries), tuple(intervals), component)
    suffix = f"{component}" if component is not None else ""
    return ObservationGroup(name or f"{variable.name}{suffix}_{metric}", (metric,), (variable.name,),
                            kind="threshold", rule=rule, fit_boundaries=fit_boundaries, outliers=outliers)


@dataclass(frozen=True)
class TransitionZero:
    """P(variable' = to | parents) = 0 for every parent assignment matching `when` (unnamed parents: any)."""

    variable: str
    to: str
    when: Mapping[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class StateZero:
    """Joint states whose labels match `state` are impossible (evidence applied at every step)."""

    state: Mapping[str, str]


@dataclass(frozen=True)
class ModelSpec:
    """A dynamic Bayesian network over qualitative relations; see docs/spec.md."""

    name: str
    variables: tuple[Variable, ...]
    observations: tuple[ObservationGroup, ...]
    initial: str = "joint"
    transition_zeros: tuple[TransitionZero, ...] = ()
    state_zeros: tuple[StateZero, ...] = ()
    max_joint_states: int = DEFAULT_MAX_JOINT_STATES

    def __post_init__(self):
        validate_spec(self)

    # -- derived, static facts ------------------------------------------------------------------------------
    @property
    def variable_names(self) -> tuple[str, ...]:
        return tuple(v.name for v in self.variables)

    @property
    def sizes(self) -> tuple[int, ...]:
        return tuple(len(v.labels) for v in self.variables)

    @property
    def num_states(self) -> int:
        return math.prod(self.sizes)

    @property
    def metric_columns(self) -> tuple[str, ...]:
        """All metric columns the spec observes, in order of first mention."""
        seen: dict[str, None] = {}
        for g in self.observations:
            for m in g.metrics:
                seen.setdefault(m, None)
        return tuple(seen)

    @property
    def label_sets(self) -> dict[str, tuple[str, ...]]:
        """label column -> labels, for the variables that name a column (in variable order)."""
        return {v.label_column: v.labels for v in self.variables if v.label_column}

    def index(self, name: str) -> int:
        return self.variable_names.index(name)

    def variable(self, name: str) -> Variable:
        return self.variables[self.index(name)]

    # -- JSON -------------------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = asdict(self)
        d["observations"] = [g.to_dict() for g in self.observations]
        for v, var in zip(d["variables"], self.variables, strict=True):
            if not var.observed:
                del v["observed"]
            if var.baseline is None:  # absent, not null: specs without baselines keep their JSON
                del v["baseline"]
            else:
                v["baseline"] = var.baseline.to_dict()
        d["format"] = SPEC_FORMAT
        return d

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent)

    @classmethod
    def from_dict(cls, d: Mapping) -> ModelSpec:
        return spec_from_dict(d)

    @classmethod
    def from_json(cls, text: str) -> ModelSpec:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise QSRKError(f"spec: not valid JSON: {exc}") from exc
        return spec_from_dict(d)


def _require_keys(d: Mapping, where: str, required: Sequence[str], optional: Sequence[str]) -> None:
    if not isinstance(d, Mapping):
        raise QSRKError(f"{where}: expected an object, got {type(d).__name__}")
    for k in required:
        if k not in d:
            raise QSRKError(f"{where}: missing field {k!r}")
    unknown = set(d) - set(required) - set(optional)
    if unknown:
        raise QSRKError(f"{where}: unknown field(s) {sorted(unknown)}; expected {list(required) + list(optional)}")


def _str_tuple(value, where: str) -> tuple[str, ...]:
    if isinstance(value, str) or not isinstance(value, Sequence):
        raise QSRKError(f"{where}: expected a list of strings, got {value!r}")
    if not all(isinstance(x, str) for x in value):
        raise QSRKError(f"{where}: expected a list of strings, got {list(value)!r}")
    return tuple(value)


def spec_from_dict(d: Mapping) -> ModelSpec:
    """Build and validate a ModelSpec from its JSON form (see docs/spec.md)."""
    _require_keys(d, "spec", ["name", "variables", "observations"],
                  ["initial", "transition_zeros", "state_zeros", "max_joint_states", "format"])
    if d.get("format", SPEC_FORMAT) != SPEC_FORMAT:
        raise QSRKError(f"spec.format: expected {SPEC_FORMAT}, got {d.get('format')!r}")
    variables = []
    for i, v in enumerate(d["variables"]):
        where = f"spec.variables[{i}]"
        _require_keys(v, where, ["name", "labels", "parents"], ["label_column", "baseline", "observed"])
        baseline = v.get("baseline")
        observed = v.get("observed", False)
        if not isinstance(observed, bool):
            raise QSRKError(f"{where}.observed: expected true or false, got {observed!r}")
        variables.append(Variable(v["name"], _str_tuple(v["labels"], f"{where}.labels"),
                                  _str_tuple(v["parents"], f"{where}.parents"), v.get("label_column"),
                                  None if baseline is None else baseline_from_dict(baseline, f"{where}.baseline"),
                                  observed))
    groups = [_group_from_dict(g, f"spec.observations[{i}]", variables) for i, g in enumerate(d["observations"])]
    tzeros = []
    for i, z in enumerate(d.get("transition_zeros", ())):
        _require_keys(z, f"spec.transition_zeros[{i}]", ["variable", "to"], ["when"])
        tzeros.append(TransitionZero(z["variable"], z["to"], dict(z.get("when", {}))))
    szeros = []
    for i, z in enumerate(d.get("state_zeros", ())):
        _require_keys(z, f"spec.state_zeros[{i}]", ["state"], [])
        szeros.append(StateZero(dict(z["state"])))
    max_states = d.get("max_joint_states", DEFAULT_MAX_JOINT_STATES)
    if isinstance(max_states, bool) or not isinstance(max_states, int) or max_states < 1:
        raise QSRKError(f"spec.max_joint_states: expected a positive whole number, got {max_states!r}")
    return ModelSpec(d["name"], tuple(variables), tuple(groups), d.get("initial", "joint"), tuple(tzeros),
                     tuple(szeros), max_states)


def _single(g: Mapping, field: str, plural: str, where: str, what: str):
    """g[field], or the one entry of the list g[plural] (the general groups' spelling of the same field)."""
    value = g.get(field, None)
    if value is None:
        values = _str_tuple(g.get(plural, ()), f"{where}.{plural}")
        if len(values) != 1:
            raise QSRKError(f"{where}.{field}: {what}, got {list(values)}")
        value = values[0]
    return value


def _group_from_dict(g: Mapping, where: str, variables: Sequence[Variable]) -> ObservationGroup:
    """One observation group from JSON. A threshold group may be written {"kind": "threshold", "metric": m,
    "variable": v, "boundaries": [...], "intervals": [...], "component": c} (see threshold_group's defaults)."""
    if not isinstance(g, Mapping):
        raise QSRKError(f"{where}: expected an object, got {type(g).__name__}")
    kind = g.get("kind", "gaussian")
    if kind not in OBSERVATION_KINDS:
        raise QSRKError(f"{where}.kind: expected one of {list(OBSERVATION_KINDS)}, got {kind!r}")
    if kind == "threshold":
        _require_keys(g, where, ["kind"], ["name", "metric", "metrics", "variable", "given", "boundaries",
                                           "intervals", "component", "fit_boundaries", "outliers"])
        metric = _single(g, "metric", "metrics", where, "a threshold group observes one metric")
        var = _single(g, "variable", "given", where, "a threshold group is given one variable")
        named = [v for v in variables if v.name == var]
        if not named:
            raise QSRKError(f"{where}.variable: {var!r} is not a declared variable; declared: "
                            f"{[v.name for v in variables]}")
        if not isinstance(metric, str):
            raise QSRKError(f"{where}.metric: expected a metric column name, got {metric!r}")
        b = g.get("boundaries")
        if b is not None and (isinstance(b, str) or not isinstance(b, Sequence) or not all(
                isinstance(x, int | float) and not isinstance(x, bool) for x in b)):
            raise QSRKError(f"{where}.boundaries: expected a list of numbers, got {b!r}")
        iv = g.get("intervals")
        if iv is not None and (isinstance(iv, str) or not isinstance(iv, Sequence)):
            raise QSRKError(f"{where}.intervals: expected a list of labels, got {iv!r}")
        fb, outliers = g.get("fit_boundaries", False), g.get("outliers", False)
        for key, value in (("fit_boundaries", fb), ("outliers", outliers)):
            if not isinstance(value, bool):
                raise QSRKError(f"{where}.{key}: expected true or false, got {value!r}")
        try:
            return threshold_group(named[0], metric, b, iv, g.get("component"), g.get("name"), fb, outliers)
        except QSRKError as exc:
            raise QSRKError(f"{where}: {exc}") from None
    _require_keys(g, where, ["name", "metrics", "given"], ["covariance", "kind", "dof", "components"])
    dof = g.get("dof")
    if dof is not None and (isinstance(dof, bool) or not isinstance(dof, int | float)):
        raise QSRKError(f"{where}.dof: expected a number > 0 or null (fitted), got {dof!r}")
    components = g.get("components", 1)
    if isinstance(components, bool) or not isinstance(components, int):
        raise QSRKError(f"{where}.components: expected an integer >= 1, got {components!r}")
    return ObservationGroup(g["name"], _str_tuple(g["metrics"], f"{where}.metrics"),
                            _str_tuple(g["given"], f"{where}.given"), g.get("covariance", "full"), kind,
                            None if dof is None else float(dof), components)


def validate_spec(spec: ModelSpec) -> None:
    """Raise QSRKError naming the field, the expected and the actual value for any inconsistency.

    The network has only previous-slice edges (z_t -> z_{t+1}), so the unrolled graph is acyclic by
    construction; a parent of the form "X@t" (same-slice edge) is rejected.
    """
    if not spec.variables:
        raise QSRKError("spec.variables: expected at least one variable, got none")
    names = [v.name for v in spec.variables]
    for i, v in enumerate(spec.variables):
        where = f"spec.variables[{i}] ({v.name!r})"
        if not isinstance(v.name, str) or not v.name:
            raise QSRKError(f"spec.variables[{i}].name: expected a non-empty string, got {v.name!r}")
        if names.count(v.name) > 1:
            raise QSRKError(f"spec.variables: variable {v.name!r} declared {names.count(v.name)} times")
        if not v.labels:
            raise QSRKError(f"{where}.labels: expected at least one label, got an empty list")
        if len(set(v.labels)) != len(v.labels):
            dup = sorted({x for x in v.labels if v.labels.count(x) > 1})
            raise QSRKError(f"{where}.labels: duplicate label(s) {dup}")
        if "" in v.labels:
            raise QSRKError(f"{where}.labels: the empty string is reserved for 'unlabelled'")
        for p in v.parents:
            if "@" in p:
                raise QSRKError(f"{where}.parents: {p!r} is a same-slice edge; only previous-slice parents "
                                "(plain variable names) are supported, which keeps the network acyclic")
            if p not in names:
                raise QSRKError(f"{where}.parents: parent {p!r} is not a declared variable; declared: {names}")
        if len(set(v.parents)) != len(v.parents):
            raise QSRKError(f"{where}.parents: a parent is listed twice in {list(v.parents)}")
        if v.label_column is not None and (not isinstance(v.label_column, str) or not v.label_column
                                           or v.label_column in ROW_COLUMNS):
            raise QSRKError(f"{where}.label_column: expected a column name other than the row key columns "
                            f"{list(ROW_COLUMNS)}, got {v.label_column!r}")
        if v.observed and not v.label_column:
            raise QSRKError(f"{where}.label_column: an observed variable reads its values from a column; expected "
                            "a column name, got none")
        if v.baseline is not None:
            validate_baseline(v.baseline, f"{where}.baseline", v.labels)
    columns = [v.label_column for v in spec.variables if v.label_column]
    for c in set(columns):
        if columns.count(c) > 1:
            raise QSRKError(f"spec.variables: label column {c!r} is named by {columns.count(c)} variables")
    k = math.prod(len(v.labels) for v in spec.variables)
    if k > spec.max_joint_states:
        raise QSRKError(f"spec: the joint state space has {k} states, above max_joint_states = "
                        f"{spec.max_joint_states}; reduce the labels or raise the limit")
    if spec.initial not in INITIAL_KINDS:
        raise QSRKError(f"spec.initial: expected one of {list(INITIAL_KINDS)}, got {spec.initial!r}")
    if not spec.observations:
        raise QSRKError("spec.observations: expected at least one observation group, got none")
    gnames = [g.name for g in spec.observations]
    for i, g in enumerate(spec.observations):
        where = f"spec.observations[{i}] ({g.name!r})"
        if not isinstance(g.name, str) or not g.name:
            raise QSRKError(f"spec.observations[{i}].name: expected a non-empty string, got {g.name!r}")
        if gnames.count(g.name) > 1:
            raise QSRKError(f"spec.observations: group name {g.name!r} used {gnames.count(g.name)} times")
        if not g.metrics:
            raise QSRKError(f"{where}.metrics: expected at least one metric column, got none")
        for m in set(g.metrics):
            if g.metrics.count(m) > 1:
                raise QSRKError(f"{where}.metrics: metric {m!r} named {g.metrics.count(m)} times")
        for m in g.metrics:
            if m in ROW_COLUMNS or m in columns:
                raise QSRKError(f"{where}.metrics: {m!r} is a key or label column, not a metric")
        for x in g.given:
            if x not in names:
                raise QSRKError(f"{where}.given: {x!r} is not a declared variable; declared: {names}")
        if len(set(g.given)) != len(g.given):
            raise QSRKError(f"{where}.given: a variable is listed twice in {list(g.given)}")
        if g.covariance not in COVARIANCE_KINDS:
            raise QSRKError(f"{where}.covariance: expected one of {list(COVARIANCE_KINDS)}, got {g.covariance!r}")
        if g.kind not in OBSERVATION_KINDS:
            raise QSRKError(f"{where}.kind: expected one of {list(OBSERVATION_KINDS)}, got {g.kind!r}")
        if g.kind == "student_t" and g.dof is not None and not (math.isfinite(g.dof) and g.dof > 0):
            raise QSRKError(f"{where}.dof: expected a number > 0 or null (fitted), got {g.dof!r}")
        if g.kind == "mixture" and not (isinstance(g.components, int) and g.components >= 1):
            raise QSRKError(f"{where}.components: expected an integer >= 1, got {g.components!r}")
        if g.kind == "threshold":
            if len(g.metrics) != 1 or len(g.given) != 1:
                raise QSRKError(f"{where}: a threshold group observes one metric given one variable, got metrics "
                                f"{list(g.metrics)} given {list(g.given)}")
            if g.rule is None or g.rule.metric != g.metrics[0]:
                raise QSRKError(f"{where}.rule: expected a ThresholdRule on {g.metrics[0]!r}, got {g.rule!r}")
            if not g.rule.boundaries:
                raise QSRKError(f"{where}.boundaries: expected at least one boundary, got none")
            if g.given[0] in names:
                g.rule.validate(where, spec.variables[names.index(g.given[0])].labels)
        elif g.rule is not None:
            raise QSRKError(f"{where}.rule: only threshold groups have a rule (kind {g.kind!r})")
        if len(g.metrics) > 16:
            raise QSRKError(f"{where}.metrics: at most 16 metrics per group (missingness patterns), got "
                            f"{len(g.metrics)}")
    for i, z in enumerate(spec.transition_zeros):
        where = f"spec.transition_zeros[{i}]"
        if z.variable not in names:
            raise QSRKError(f"{where}.variable: {z.variable!r} is not a declared variable; declared: {names}")
        var = spec.variables[names.index(z.variable)]
        if z.to not in var.labels:
            raise QSRKError(f"{where}.to: {z.to!r} is not a label of {var.name}; labels: {list(var.labels)}")
        for p, lab in z.when.items():
            if p not in var.parents:
                raise QSRKError(f"{where}.when: {p!r} is not a parent of {var.name}; parents: {list(var.parents)}")
            plabels = spec.variables[names.index(p)].labels
            if lab not in plabels:
                raise QSRKError(f"{where}.when[{p!r}]: {lab!r} is not a label of {p}; labels: {list(plabels)}")
    for i, z in enumerate(spec.state_zeros):
        where = f"spec.state_zeros[{i}].state"
        if not z.state:
            raise QSRKError(f"{where}: expected at least one variable, got none")
        for p, lab in z.state.items():
            if p not in names:
                raise QSRKError(f"{where}: {p!r} is not a declared variable; declared: {names}")
            plabels = spec.variables[names.index(p)].labels
            if lab not in plabels:
                raise QSRKError(f"{where}[{p!r}]: {lab!r} is not a label of {p}; labels: {list(plabels)}")
    _check_zeros_leave_a_path(spec)


# ---- structural zeros ---------------------------------------------------------------------------------------
def transition_zero_masks(spec: ModelSpec) -> tuple[np.ndarray, ...]:
    """Per variable, a {0,1} float32 mask shaped like its CPT: 0 where the spec declares a transition zero.

    Shapes [*parent sizes, n_v], as the CPTs (params.transition_shape)."""
    masks = []
    for var in spec.variables:
        masks.append(np.ones(tuple(len(spec.variable(p).labels) for p in var.parents) + (len(var.labels),),
                             dtype=np.float32))
    for z in spec.transition_zeros:
        v = spec.index(z.variable)
        var = spec.variables[v]
        index = tuple(spec.variable(p).labels.index(z.when[p]) if p in z.when else slice(None) for p in var.parents)
        masks[v][index + (var.labels.index(z.to),)] = 0.0
    return tuple(masks)


def state_zero_mask(spec: ModelSpec) -> np.ndarray:
    """[n_1, ..., n_V] {0,1} float32 mask: 0 for the joint states the spec declares impossible."""
    mask = np.ones(spec.sizes, dtype=np.float32)
    for z in spec.state_zeros:
        index = tuple(spec.variables[v].labels.index(z.state[name]) if name in z.state else slice(None)
                      for v, name in enumerate(spec.variable_names))
        mask[index] = 0.0
    return mask


def initial_zero_masks(spec: ModelSpec) -> tuple[np.ndarray, ...]:
    """{0,1} float32 masks shaped like the initial tables: 0 where the state zeros forbid every state.

    joint: the state-zero mask itself; independent: per variable, 0 for a value all of whose joint states are
    declared impossible (e.g. a state zero naming that variable alone).
    """
    mask = state_zero_mask(spec)
    if spec.initial == "joint":
        return (mask,)
    axes = range(len(spec.variables))
    return tuple(mask.max(axis=tuple(u for u in axes if u != v)) for v in axes)


def _assignment(spec: ModelSpec, names: Sequence[str], index: Sequence[int]) -> str:
    return ", ".join(f"{n}={spec.variable(n).labels[i]}" for n, i in zip(names, index, strict=True))


def _check_zeros_leave_a_path(spec: ModelSpec) -> None:
    """Reject structural zeros that leave a sequence no possible continuation (the engine would divide 0 by 0).

    1. A CPT row whose every child value is a transition zero.
    2. State zeros that forbid every joint state (the initial distribution too has no support then).
    3. An allowed joint state z from which every successor the transition zeros allow is a state zero (a dead
       end: any sequence through z has probability 0 one step later). No allowed state being a dead end means
       every allowed state has an allowed successor, itself no dead end, so paths of any length exist.
    Check 3 counts allowed successors exactly without the K x K matrix (K up to max_joint_states): the count is
    one backward step of the chain with the {0,1} transition masks as CPTs and the state-zero mask as the
    message, succ(z) = sum_z' mask(z') prod_v M_v(z'_v | z_pa(v)), which np.einsum contracts factor by factor
    (cost about K times the largest variable's size per factor, as in the engine's factored transitions).
    """
    masks = transition_zero_masks(spec)
    for v, m in enumerate(masks):
        empty = np.argwhere(m.sum(-1) == 0)
        if len(empty):
            var = spec.variables[v]
            row = tuple(int(i) for i in empty[0])
            when = dict(zip(var.parents, (spec.variable(p).labels[i] for p, i in zip(var.parents, row,
                                                                                      strict=True)), strict=True))
            zeros = [i for i, z in enumerate(spec.transition_zeros)
                     if z.variable == var.name and all(when[p] == lab for p, lab in z.when.items())]
            given = f"when {_assignment(spec, var.parents, row)}" if var.parents else "(no parents)"
            raise QSRKError(f"spec.transition_zeros{zeros}: every value of {var.name}' {list(var.labels)} is declared "
                            f"impossible {given}; expected at least one allowed value per CPT row")
    if not spec.state_zeros:
        return
    allowed = state_zero_mask(spec)
    if not allowed.any():
        raise QSRKError(f"spec.state_zeros: all {spec.num_states} joint states are declared impossible; expected at "
                        "least one allowed state (the initial distribution has no support)")
    if not spec.transition_zeros:
        return  # every allowed state can move to every allowed state
    nvar = len(spec.variables)  # axes: z_v is v, z'_v is nvar + v
    operands = [allowed.astype(np.float64), list(range(nvar, 2 * nvar))]
    for v, var in enumerate(spec.variables):
        operands += [masks[v].astype(np.float64), [spec.index(p) for p in var.parents] + [nvar + v]]
    used = sorted({spec.index(p) for var in spec.variables for p in var.parents})
    succ = np.einsum(*operands, used, optimize="greedy")
    succ = np.expand_dims(succ, [u for u in range(nvar) if u not in used]) if used else np.reshape(succ, (1,) * nvar)
    dead = np.argwhere((allowed > 0) & (np.broadcast_to(succ, spec.sizes) == 0))
    if len(dead):
        z = tuple(int(i) for i in dead[0])
        options = []
        for v, var in enumerate(spec.variables):
            row = masks[v][tuple(z[spec.index(p)] for p in var.parents)]
            options.append([lab for lab, ok in zip(var.labels, row, strict=True) if ok])
        blocking = [i for i, sz in enumerate(spec.state_zeros)
                    if all(lab in options[spec.index(n)] for n, lab in sz.state.items())]
        allowed_next = "; ".join(f"{var.name}' in {o}" if len(o) < len(var.labels) else f"{var.name}' any"
                                 for var, o in zip(spec.variables, options, strict=True))
        raise QSRKError(f"spec.state_zeros{blocking} + spec.transition_zeros: the allowed joint state "
                        f"({_assignment(spec, spec.variable_names, z)}) has no allowed successor: the transition "
                        f"zeros leave {allowed_next}, and the state zeros forbid every such state; expected every "
                        "allowed state to have an allowed successor")


OBSERVATION_PRESETS = ("gaussian", "calculi")
VISIBILITY_LABELS = ("seen", "unseen", "never_seen")  # perception.visibility: the column of qsrnet(visibility=True)


def qsrnet(metrics: Sequence[str] = METRICS, rcc_labels: Sequence[str] = RCC5, qtc_labels: Sequence[str] = QTC27,
           qdc_labels: Sequence[str] = QDC_LABELS, covariance: str = "full", observations: str = "gaussian",
           contact_kind: str = "student_t", contact_metrics: Sequence[str] = ("m2",),
           contact_dof: float | None = 5.0, visibility: bool = False, outliers: bool = False) -> ModelSpec:
    """The paper's kinematic DBN: R' | R, Q;  Q' | Q;  D' | D, Q.

    observations "gaussian" (the paper's): m | R, Q, D, one Gaussian over m1..m5 per joint state.
    observations "calculi": observation models that know the calculi (docs/spec.md): D a noisy threshold of
    m2 at QDC's boundaries; each QTC symbol a noisy threshold of its rate (q1 <- m5, q2 <- m4, q3 <- m3) with
    the 0.05 m/s dead zone; R a noisy threshold of m1 at the contact distance (DC above, every contact
    relation below) and a `contact_kind` (Student-t or Gaussian) density of `contact_metrics` given (R, D):
    by default m2, how deep one centre lies in the other (EQ, PP, PPi against PO), its spread depending on D.
    With perceived metrics, contact_metrics=("m1", ..., "m5") (who moves, and m1's outliers in a Student-t)
    is the better choice (docs/spec.md: measured). contact_dof: the Student-t's degrees of freedom, fixed (5)
    or None (fitted per configuration under a Gamma(2, 0.1) prior: on the perceived protocol about the same
    accuracy at 3.5 x the fit's time, docs/learning.md). The contact group rescores metrics the thresholds score,
    so the groups are a product of experts over those, not a generative model of them (filtering, smoothing
    and fitting are unaffected; `sample` refuses such a spec). outliers: the threshold groups' noise a
    two-scale mixture (perceived metrics: most steps are precise, a few are segmentation glitches).
    visibility: a fourth variable V, observed (the table's "visibility" column, perception.visibility: seen,
    unseen, never_seen), V' | V, R, D: that a pair is out of sight is evidence about its relations (an item
    never seen yet is in a closed fridge, far from the table), through the initial joint p(R, Q, D, V) and the
    transitions of V; 3 x the joint states (docs/spec.md: measured). With observations "calculi" the contact
    group is given V too, so metrics measured on a carried cloud (V unseen) have their own fitted density.
    Baselines (EM's "thresholds" start; baseline.preset_baselines): RCC-5 builtin rcc5, QTC the signs of m5, m4,
    m3 with a fitted dead zone, QDC from m2; a variable whose labels are not the calculus' gets none."""
    if observations not in OBSERVATION_PRESETS:
        raise QSRKError(f"observations: expected one of {list(OBSERVATION_PRESETS)}, got {observations!r}")
    rcc, qtc, qdc = preset_baselines(rcc_labels, qtc_labels, qdc_labels)
    variables = (Variable("R", tuple(rcc_labels), ("R", "Q"), "rcc", rcc),
                 Variable("Q", tuple(qtc_labels), ("Q",), "qtc", qtc),
                 Variable("D", tuple(qdc_labels), ("D", "Q"), "qdc", qdc))
    name = "qsrnet" if observations == "gaussian" else "qsrnet-calculi"
    if visibility:
        variables += (Variable("V", VISIBILITY_LABELS, ("V", "R", "D"), "visibility", observed=True),)
        name += "-visibility"
    if observations == "gaussian":
        return ModelSpec(name, variables, (ObservationGroup("metrics", tuple(metrics), ("R", "Q", "D"),
                                                            covariance),), initial="joint")
    groups = []
    touching = tuple(lab for lab in rcc_labels if lab != "DC")
    if "DC" in rcc_labels and touching:  # RCC's own rule: in contact when m1 <= the contact distance
        groups.append(threshold_group(variables[0], "m1", (Thresholds.contact_distance,), (touching, ("DC",)),
                                      outliers=outliers))
    # m2 alone by default: with the rates too (who moves), RCC on SimKitchen's exact metrics fell from 94.3 to
    # 87.4 % (held-out set A), while on perceived metrics they raise it from 75.6 to 83.8 % (docs/spec.md)
    # with V, carried metrics (perception's carry: V = unseen with metrics) get their own contact density: on
    # the perceived protocol carried both ways RCC rose from 88.25 to 89.66 % (docs/spec.md)
    contact_given = ("R", "D", "V") if visibility else ("R", "D")
    groups.append(ObservationGroup("contact", tuple(contact_metrics), contact_given, covariance, contact_kind,
                                   dof=contact_dof if contact_kind == "student_t" else None))
    groups += [threshold_group(variables[1], rate, component=c, outliers=outliers)
               for c, rate in enumerate(("m5", "m4", "m3"))]
    groups.append(threshold_group(variables[2], "m2", QDC_BOUNDARIES[: len(qdc_labels) - 1]
                                  if tuple(qdc_labels) == QDC_LABELS else None, outliers=outliers))
    return ModelSpec(name, variables, tuple(groups), initial="joint")


def independent_hmms(metrics: Sequence[str] = METRICS, rcc_labels: Sequence[str] = RCC5,
                     qtc_labels: Sequence[str] = QTC27, qdc_labels: Sequence[str] = QDC_LABELS,
                     covariance: str = "full") -> ModelSpec:
    """The paper's comparison model: three independent HMMs R, Q, D, each with its own Gaussian over m1..m5.

    Run by the same engine as one product model: its posterior factorises exactly into the three HMMs'
    posteriors and its log-likelihood is the sum of theirs (each HMM scores the metrics once). Baselines as
    in qsrnet.
    """
    rcc, qtc, qdc = preset_baselines(rcc_labels, qtc_labels, qdc_labels)
    return ModelSpec(
        name="independent",
        variables=(
            Variable("R", tuple(rcc_labels), ("R",), "rcc", rcc),
            Variable("Q", tuple(qtc_labels), ("Q",), "qtc", qtc),
            Variable("D", tuple(qdc_labels), ("D",), "qdc", qdc),
        ),
        observations=(
            ObservationGroup("metrics_R", tuple(metrics), ("R",), covariance),
            ObservationGroup("metrics_Q", tuple(metrics), ("Q",), covariance),
            ObservationGroup("metrics_D", tuple(metrics), ("D",), covariance),
        ),
        initial="independent",
    )


PRESETS = {"qsrnet": qsrnet, "independent": independent_hmms,
           "qsrnet-calculi": lambda: qsrnet(observations="calculi"),
           # for perceived tables: the visibility column, the rates in the contact group and two-scale
           # threshold noise (docs/spec.md)
           "qsrnet-calculi-visibility": lambda: qsrnet(observations="calculi", visibility=True,
                                                       contact_metrics=METRICS, outliers=True)}


def load_spec(name_or_path: str) -> ModelSpec:
    """A preset name (PRESETS: qsrnet, qsrnet-calculi, qsrnet-calculi-visibility, independent) or a path to a
    spec JSON file."""
    if name_or_path in PRESETS:
        return PRESETS[name_or_path]()
    import pathlib

    p = pathlib.Path(name_or_path)
    if not p.exists():
        raise QSRKError(f"--spec: {name_or_path!r} is neither a preset {list(PRESETS)} nor an existing file")
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise QSRKError(f"{p}: cannot read spec: {exc}") from exc
    try:
        return ModelSpec.from_json(text)
    except QSRKError as exc:
        raise QSRKError(f"{p}: {exc}") from exc
    except (TypeError, ValueError, KeyError, AttributeError) as exc:  # a field of the wrong JSON type
        raise QSRKError(f"{p}: not a valid model spec ({type(exc).__name__}: {exc})") from None
