"""Which objects to track and which ordered pairs to measure: the paper's Table I by default, or a pairs file.

A pairs file (JSON or YAML) names the objects (each with the segmenter class it is detected as; several objects
may share a class, e.g. two cups) and the ordered (subject, object) pairs:

    objects:                 # optional; default: one object per class named in the pairs, named as the class
      hand: hand
      cup_left: cup
      cup_right: cup
    pairs:
      - [hand, cup_left]
      - [hand, cup_right]
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from qsr_kinematics.errors import QSRKError

# Table I of the paper, in its order (row by row), with its subject / object orientation.
PAPER_PAIRS: tuple[tuple[str, str], ...] = (
    ("human", "refrigerator"), ("human", "dining_table"), ("human", "bottle"), ("human", "bowl"),
    ("human", "apple"), ("human", "cracker"), ("hand", "refrigerator"), ("hand", "dining_table"),
    ("hand", "bottle"), ("hand", "bowl"), ("hand", "apple"), ("hand", "cracker"),
    ("refrigerator", "bottle"), ("refrigerator", "bowl"), ("refrigerator", "apple"), ("refrigerator", "cracker"),
    ("dining_table", "bottle"), ("dining_table", "bowl"), ("dining_table", "apple"), ("dining_table", "cracker"),
)


@dataclass(frozen=True)
class PairSet:
    """objects: name -> class (insertion order = track order); pairs: ordered (subject, object) names."""

    objects: dict[str, str]
    pairs: tuple[tuple[str, str], ...]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.objects)


def pair_set(pairs=PAPER_PAIRS, objects: dict[str, str] | None = None, classes=None,
             source: str = "pairs") -> PairSet:
    """Validate pairs (and objects); `classes` (the segmenter's or the mask folder's names) checks that every
    object can be detected. Errors name `source`, the field, the expected and the actual value."""
    pairs = [tuple(p) if isinstance(p, (list, tuple)) else p for p in pairs]
    for i, p in enumerate(pairs):
        if not (isinstance(p, tuple) and len(p) == 2 and all(isinstance(x, str) and x for x in p)):
            raise QSRKError(f"{source}: pairs[{i}]: expected [subject, object] (two names), got {p!r}")
        if p[0] == p[1]:
            raise QSRKError(f"{source}: pairs[{i}]: subject and object must differ, got {list(p)}")
    if len(set(pairs)) != len(pairs):
        dup = next(p for p in pairs if pairs.count(p) > 1)
        raise QSRKError(f"{source}: pairs: expected distinct pairs, got {list(dup)} twice")
    if not pairs:
        raise QSRKError(f"{source}: pairs: expected at least one pair, got none")
    named = list(dict.fromkeys(x for p in pairs for x in p))
    if objects is None:
        objects = {n: n for n in named}
    else:
        if not isinstance(objects, dict) or not all(isinstance(k, str) and isinstance(v, str)
                                                    for k, v in objects.items()):
            raise QSRKError(f"{source}: objects: expected a mapping name -> class, got {objects!r}")
        unknown = [n for n in named if n not in objects]
        if unknown:
            raise QSRKError(f"{source}: pairs name unknown object(s) {unknown}; the objects are {list(objects)}")
        objects = {n: objects[n] for n in objects if n in named}
    if classes is not None:
        classes = list(classes)
        bad = sorted({c for c in objects.values() if c not in classes})
        if bad:
            raise QSRKError(f"{source}: unknown object class(es) {bad}: the segmenter / masks know {classes}")
    return PairSet(dict(objects), tuple(pairs))


def load_pairs(path, classes=None) -> PairSet:
    """Read a JSON or YAML pairs file (see the module docstring)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise QSRKError(f"{path}: pairs file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise QSRKError(f"{path}: cannot read the pairs file: {err}") from None
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except Exception as err:  # yaml.YAMLError / json.JSONDecodeError: both mean "not parseable"
        raise QSRKError(f"{path}: cannot parse the pairs file: {err}") from None
    if isinstance(data, list):
        data = {"pairs": data}
    if not isinstance(data, dict) or "pairs" not in data:
        raise QSRKError(f"{path}: expected an object with 'pairs' (and optional 'objects'), got {type(data).__name__}")
    extra = sorted(set(data) - {"pairs", "objects"})
    if extra:
        raise QSRKError(f"{path}: unknown field(s) {extra}; expected 'pairs' and optional 'objects'")
    return pair_set(data["pairs"], data.get("objects"), classes, source=str(path))
