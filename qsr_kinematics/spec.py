"""The declarative model spec: hidden variables, their previous-slice parents, observation groups.

A spec is plain data (frozen dataclasses), serialisable to and from JSON. The joint hidden state is the tuple
of all variables, laid out as an array [n_1, ..., n_V] in declaration order (flattened in C order, K states).
The transition factorises over the spec's parent sets: p(z' | z) = prod_v p(z'_v | z_pa(v)).
Each observation group is a Gaussian over some metric columns given some of the variables.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field

from .calculi import METRICS, QDC_LABELS, QTC27, RCC5
from .errors import QSRKError

COVARIANCE_KINDS = ("full", "diag", "tied", "spherical")
INITIAL_KINDS = ("joint", "independent")
DEFAULT_MAX_JOINT_STATES = 20000
SPEC_FORMAT = 1


@dataclass(frozen=True)
class Variable:
    """A hidden variable: its labels, its parents in the previous time slice, its ground-truth column."""

    name: str
    labels: tuple[str, ...]
    parents: tuple[str, ...]
    label_column: str | None = None


@dataclass(frozen=True)
class ObservationGroup:
    """m_group(t) | given(t) ~ N(mean[given], cov[given]) over the listed metric columns."""

    name: str
    metrics: tuple[str, ...]
    given: tuple[str, ...]
    covariance: str = "full"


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
        _require_keys(v, where, ["name", "labels", "parents"], ["label_column"])
        variables.append(Variable(v["name"], _str_tuple(v["labels"], f"{where}.labels"),
                                  _str_tuple(v["parents"], f"{where}.parents"), v.get("label_column")))
    groups = []
    for i, g in enumerate(d["observations"]):
        where = f"spec.observations[{i}]"
        _require_keys(g, where, ["name", "metrics", "given"], ["covariance"])
        groups.append(ObservationGroup(g["name"], _str_tuple(g["metrics"], f"{where}.metrics"),
                                       _str_tuple(g["given"], f"{where}.given"), g.get("covariance", "full")))
    tzeros = []
    for i, z in enumerate(d.get("transition_zeros", ())):
        _require_keys(z, f"spec.transition_zeros[{i}]", ["variable", "to"], ["when"])
        tzeros.append(TransitionZero(z["variable"], z["to"], dict(z.get("when", {}))))
    szeros = []
    for i, z in enumerate(d.get("state_zeros", ())):
        _require_keys(z, f"spec.state_zeros[{i}]", ["state"], [])
        szeros.append(StateZero(dict(z["state"])))
    return ModelSpec(d["name"], tuple(variables), tuple(groups), d.get("initial", "joint"), tuple(tzeros),
                     tuple(szeros), int(d.get("max_joint_states", DEFAULT_MAX_JOINT_STATES)))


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
            if m in ("sequence", "t", "subject", "object") or m in columns:
                raise QSRKError(f"{where}.metrics: {m!r} is a key or label column, not a metric")
        for x in g.given:
            if x not in names:
                raise QSRKError(f"{where}.given: {x!r} is not a declared variable; declared: {names}")
        if len(set(g.given)) != len(g.given):
            raise QSRKError(f"{where}.given: a variable is listed twice in {list(g.given)}")
        if g.covariance not in COVARIANCE_KINDS:
            raise QSRKError(f"{where}.covariance: expected one of {list(COVARIANCE_KINDS)}, got {g.covariance!r}")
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


def qsrnet(metrics: Sequence[str] = METRICS, rcc_labels: Sequence[str] = RCC5, qtc_labels: Sequence[str] = QTC27,
           qdc_labels: Sequence[str] = QDC_LABELS, covariance: str = "full") -> ModelSpec:
    """The paper's kinematic DBN: R' | R, Q;  Q' | Q;  D' | D, Q;  m | R, Q, D (one Gaussian over m1..m5)."""
    return ModelSpec(
        name="qsrnet",
        variables=(
            Variable("R", tuple(rcc_labels), ("R", "Q"), "rcc"),
            Variable("Q", tuple(qtc_labels), ("Q",), "qtc"),
            Variable("D", tuple(qdc_labels), ("D", "Q"), "qdc"),
        ),
        observations=(ObservationGroup("metrics", tuple(metrics), ("R", "Q", "D"), covariance),),
        initial="joint",
    )


def independent_hmms(metrics: Sequence[str] = METRICS, rcc_labels: Sequence[str] = RCC5,
                     qtc_labels: Sequence[str] = QTC27, qdc_labels: Sequence[str] = QDC_LABELS,
                     covariance: str = "full") -> ModelSpec:
    """The paper's comparison model: three independent HMMs R, Q, D, each with its own Gaussian over m1..m5.

    Run by the same engine as one product model: its posterior factorises exactly into the three HMMs'
    posteriors and its log-likelihood is the sum of theirs (each HMM scores the metrics once).
    """
    return ModelSpec(
        name="independent",
        variables=(
            Variable("R", tuple(rcc_labels), ("R",), "rcc"),
            Variable("Q", tuple(qtc_labels), ("Q",), "qtc"),
            Variable("D", tuple(qdc_labels), ("D",), "qdc"),
        ),
        observations=(
            ObservationGroup("metrics_R", tuple(metrics), ("R",), covariance),
            ObservationGroup("metrics_Q", tuple(metrics), ("Q",), covariance),
            ObservationGroup("metrics_D", tuple(metrics), ("D",), covariance),
        ),
        initial="independent",
    )


PRESETS = {"qsrnet": qsrnet, "independent": independent_hmms}


def load_spec(name_or_path: str) -> ModelSpec:
    """A preset name (qsrnet, independent) or a path to a spec JSON file."""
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
