"""Threshold rules: a label (or one symbol of a tuple label, e.g. one QTC symbol) as an interval of one metric.

A rule cuts the real line at increasing `boundaries` b_1 < ... < b_n into n + 1 intervals
    I_0 = (-inf, b_1),  I_i = [b_i, b_i+1),  I_n = [b_n, inf)
and names, per interval, the labels it stands for (`intervals[i]`, the first being what the rule assigns).
With `component` c, labels are tuples written "s_0,s_1,..." and the rule decides the symbol s_c.

The same rule serves three uses: the deterministic baseline of a variable (`assign`), the noisy-threshold
observation model of the variable (observation group kind "threshold", whose p(m | label) is built on the
label's interval, see inference/kinds.py), and rule-based pseudo-labels that start EM.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .calculi import QDC_BOUNDARIES, QDC_LABELS, QTC_SYMBOLS, Thresholds
from .errors import QSRKError, shown


@dataclass(frozen=True)
class ThresholdRule:
    """intervals[i] (labels, or symbols of component `component`) where the metric lies in interval i."""

    metric: str
    boundaries: tuple[float, ...]
    intervals: tuple[tuple[str, ...], ...]
    component: int | None = None

    def __post_init__(self):
        b = tuple(float(x) for x in self.boundaries)
        ints = tuple((x,) if isinstance(x, str) else tuple(x) for x in self.intervals)
        object.__setattr__(self, "boundaries", b)
        object.__setattr__(self, "intervals", ints)

    def validate(self, where: str, labels: Sequence[str]) -> None:
        """Raise QSRKError (naming `where`) unless the rule fits a variable with these labels: increasing
        finite boundaries, one interval more than boundaries, every label (or its component) in one interval."""
        b = np.asarray(self.boundaries, dtype=float)
        if not isinstance(self.metric, str) or not self.metric:
            raise QSRKError(f"{where}.metric: expected a metric column name, got {self.metric!r}")
        if not np.all(np.isfinite(b)) or np.any(np.diff(b) <= 0):
            raise QSRKError(f"{where}.boundaries: expected strictly increasing finite numbers, got {shown(list(b))}")
        if len(self.intervals) != len(b) + 1:
            raise QSRKError(f"{where}.intervals: expected {len(b) + 1} intervals for {len(b)} boundaries, got "
                            f"{len(self.intervals)}")
        flat = [s for iv in self.intervals for s in iv]
        if not all(isinstance(s, str) for s in flat) or any(len(iv) == 0 for iv in self.intervals):
            raise QSRKError(f"{where}.intervals: expected a non-empty label (or list of labels) per interval, got "
                            f"{[list(iv) for iv in self.intervals]}")
        dup = sorted({s for s in flat if flat.count(s) > 1})
        if dup:
            raise QSRKError(f"{where}.intervals: {dup} named in more than one interval")
        if self.component is not None and (isinstance(self.component, bool) or not isinstance(self.component, int)
                                           or self.component < 0):
            raise QSRKError(f"{where}.component: expected an integer >= 0 or null, got {self.component!r}")
        for lab in labels:
            key = self.key(lab, where)
            if key not in flat:
                raise QSRKError(f"{where}.intervals: label {lab!r}" + (f" (component {self.component}: {key!r})"
                                if self.component is not None else "") + f" is in no interval of "
                                f"{[list(iv) for iv in self.intervals]}")

    def key(self, label: str, where: str = "rule") -> str:
        """The label itself, or its symbol of `component`."""
        if self.component is None:
            return label
        parts = label.split(",")
        if self.component >= len(parts):
            raise QSRKError(f"{where}.component: {self.component} but label {label!r} has {len(parts)} "
                            "comma-separated symbols")
        return parts[self.component]

    def interval_of_labels(self, labels: Sequence[str]) -> np.ndarray:
        """[n_labels] int: the interval of each label (validated labels)."""
        where = {s: i for i, iv in enumerate(self.intervals) for s in iv}
        return np.array([where[self.key(lab)] for lab in labels], dtype=np.int32)

    def interval_index(self, values) -> np.ndarray:
        """values [...] -> interval index [...] (int; -1 where NaN)."""
        v = np.asarray(values, dtype=float)
        idx = np.searchsorted(np.asarray(self.boundaries), v, side="right").astype(np.int64)
        return np.where(np.isnan(v), -1, idx)

    def assign(self, values) -> np.ndarray:
        """values [...] -> the rule's symbol per value (object array; "" where NaN): intervals[i][0]."""
        idx = self.interval_index(values)
        first = np.array([iv[0] for iv in self.intervals] + [""], dtype=object)
        return first[np.where(idx < 0, len(self.intervals), idx)]

    def to_dict(self) -> dict:
        d = {"metric": self.metric, "boundaries": list(self.boundaries),
             "intervals": [iv[0] if len(iv) == 1 else list(iv) for iv in self.intervals]}
        if self.component is not None:
            d["component"] = self.component
        return d

    @classmethod
    def from_dict(cls, d: Mapping, where: str = "rule") -> ThresholdRule:
        if not isinstance(d, Mapping):
            raise QSRKError(f"{where}: expected an object, got {type(d).__name__}")
        for k in ("metric", "boundaries", "intervals"):
            if k not in d:
                raise QSRKError(f"{where}: missing field {k!r}")
        b = d["boundaries"]
        if isinstance(b, str) or not isinstance(b, Sequence) or not all(
                isinstance(x, int | float) and not isinstance(x, bool) for x in b):
            raise QSRKError(f"{where}.boundaries: expected a list of numbers, got {shown(b)}")
        iv = d["intervals"]
        if isinstance(iv, str) or not isinstance(iv, Sequence):
            raise QSRKError(f"{where}.intervals: expected a list, got {iv!r}")
        return cls(d["metric"], tuple(b), tuple(iv), d.get("component"))


def qdc_rule(metric: str = "m2", boundaries: Sequence[float] = QDC_BOUNDARIES,
             labels: Sequence[str] = QDC_LABELS) -> ThresholdRule:
    """QDC: the centre distance binned at `boundaries` (calculi.qdc_from_distance)."""
    return ThresholdRule(metric, tuple(boundaries), tuple(labels))


QTC_RATE_METRICS = ("m5", "m4", "m3")  # QTC symbol c is the sign of this rate (calculi.qtc_from_rates)


def qtc_rules(dead_zone: float = Thresholds.qtc_dead_zone,
              metrics: Sequence[str] = QTC_RATE_METRICS) -> tuple[ThresholdRule, ...]:
    """QTC: symbol c the sign of rate metrics[c] with a dead zone, "-" below -dead_zone, "+" above it."""
    return tuple(ThresholdRule(m, (-float(dead_zone), float(dead_zone)), QTC_SYMBOLS, c)
                 for c, m in enumerate(metrics))
