"""Object permanence for perceived tracks: carry a vanished object's last cloud forward while nothing that moves
touches it, and count the frames since each object was seen (docs/perception.md, "Occlusion").

A bottle inside a closed refrigerator stays where it was; a bottle that vanishes while the hand holds it may be
travelling with the hand, and a hand that vanishes behind the body while reaching keeps moving, so neither is
carried. Agents (objects of the classes in CarryOptions.agents, by default hand and human) move on their own, so
permanence says nothing about where they are: they are never carried (they still count as movers). Per other
declared object n and frame k, causally (frames <= k only):
- n seen at k (its cloud has >= min_points points): its own cloud. It is remembered, with whether it is disturbed
  now: n itself is moving, or a moving object touches it (some other object m is moving and
  min distance(n, m) <= contact_distance); "moving" is speed(k) > moving_speed, or unknown.
- n unseen at k: its remembered cloud is carried when n was not disturbed at its last seen frame, carrying has not
  been stopped since, and no moving object touches the remembered cloud at k. Otherwise n has no cloud (its pairs'
  metrics are NaN, as without carrying) and stays released until it is seen again: once a mover has touched it,
  it may have been taken away. Never seen yet: nothing to carry.
- n a part attached to a body (CarryOptions.attached, e.g. the hand of the human; off by default) and unseen at
  k: its last seen cloud moved by the body's centre displacement since then, c_body(k) - c_body(j) (j the part's
  last seen frame), while the body is seen at k and was seen at j; otherwise no cloud. A hand hidden behind the
  body or a refrigerator door goes where the body goes: its own motion relative to the body is lost, the body's
  is kept (the rule for agents below does not apply to it). Carried both ways (backward, offline), a part
  carried with its body from both sides is at the body's centre plus its offset from it interpolated in time
  between the last and the next sighting (perceive.metric_tracks), so a reach that ends elsewhere shows.
With CarryOptions.backward (offline: it reads later frames) the same rule also runs in reverse time
(`carry_backward`): an object that has no cloud at k, forward, is measured at its next seen cloud when, running the
video backwards, that cloud would be carried to k, i.e. it was not disturbed when next seen and nothing moving has
touched that place between k and then. An item inside a closed refrigerator from the first frame is where it is
first seen when the door opens (unless something moving reached it first).
speed_m(k) = |c_m(k) - c_m(k-1)| / (t_k - t_{k-1}), on the centres of the clouds used at k and k - 1 (seen or
carried: a carried object's speed is 0). Unknown (m had no cloud at k - 1: it has just reappeared, perhaps
reaching in) counts as moving, the cautious side: a wrong stop costs a NaN, a wrong carry invents a position.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping, Sequence
from typing import NamedTuple

import numpy as np

from qsr_kinematics.errors import QSRKError

from .metrics import CloudIndex


class CarryOptions(NamedTuple):
    """Carry-forward thresholds: the centre speed that counts as moving, the cloud distance that counts as touching.

    moving_speed: m/s; an object whose centre moves faster than this between consecutive frames is moving.
    contact_distance: metres; two clouds at most this far apart (min point distance) touch.
    Defaults from perceived SimKitchen clouds (shipped segmenter; 2 calibration videos, seed 2, set A, 240
    frames, not the evaluation videos; docs/perception.md): at 0.1 m/s, 1.2 % of the frames of objects at rest
    count as moving (perceived centre jitter, mostly partial occlusion) and 97 % of frames where an object moves
    faster than 0.1 m/s do. Perceived clouds of touching solids are 1.3 cm apart at the median (erosion and depth
    noise take their facing border pixels), so the calculi's 0.01 m finds no contact at all; 0.05 m finds 99 % of
    them but only 3 of the hand's 6 (they measured 1.2-7.5 cm: the hand's mask is the worst segmented); 0.08 m
    finds all, and calls 5.5 % of the pairs more than 5 cm apart touching (0.05 m: 4.6 %).
    A wrong "moving" or "touching" only costs a NaN (the object is not carried, as without the option); a missed
    one invents a position, so both lean to the cautious side.
    agents: classes of objects that move on their own and are never carried. On 4 SimKitchen videos (seed 0) a
      hand carried from a pause was 0.27-0.31 m (median per video) from where it really was, a passive object 3-8 cm.
    fixtures: classes of objects that stay in place (furniture, appliances): they never count as moving. A
      refrigerator's centroid shifts as its door opens, which would otherwise count as a mover touching every item
      inside it (on 4 SimKitchen videos, seed 0, every item first seen in the opened refrigerator touched it,
      0.015-0.06 m, at rest). They are carried like any other object.
    attached: (part class, body class) pairs: a part that vanishes while its body is seen is carried with the
      body (its last cloud moved by the body centre's displacement), agent or not; the pairs must name the
      part class and exactly one object of the body class (perceive.attached_objects says which is missing). On 4 perceived SimKitchen videos (seed 0, carried both ways) the
      hand attached to the human gave metrics to 86 % of the hand's unseen pair-steps (none before) and QTC
      there rose from 46 to 54 % for the visibility preset (docs/perception.md).
    backward: also carry each object's next seen cloud back in time over the frames where carrying forward gives
      it none, by the same rule run on the frames in reverse (`carry_backward`). Offline only: a frame's metrics
      then depend on later frames, so a table perceived with it is not what an online filter would have seen; and
      perceive_video keeps every frame's clouds in memory until the video's last frame.
    """

    moving_speed: float = 0.1
    contact_distance: float = 0.08
    agents: tuple[str, ...] = ("hand", "human")
    backward: bool = False
    fixtures: tuple[str, ...] = ("refrigerator", "dining_table")
    attached: tuple[tuple[str, str], ...] = ()


def check_carry_options(opt: CarryOptions) -> CarryOptions:
    for field in ("moving_speed", "contact_distance"):
        value = getattr(opt, field)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
            raise QSRKError(f"carry {field}: expected a finite number >= 0, got {value!r}")
    if not (isinstance(opt.attached, tuple) and all(
            isinstance(a, tuple) and len(a) == 2 and all(isinstance(x, str) for x in a) and a[0] != a[1]
            for a in opt.attached)):
        raise QSRKError(f"carry attached: expected a tuple of (part class, body class) pairs of two different "
                        f"names, got {opt.attached!r}")
    for field in ("agents", "fixtures"):
        value = getattr(opt, field)
        if not (isinstance(value, tuple) and all(isinstance(a, str) for a in value)):
            raise QSRKError(f"carry {field}: expected a tuple of class names, got {value!r}")
    if not isinstance(opt.backward, bool):
        raise QSRKError(f"carry backward: expected True or False, got {opt.backward!r}")
    return opt


class Memory(NamedTuple):
    """What is remembered of one object: its last seen cloud [N, 3], whether it was disturbed at that frame (it
    moved, or a moving object touched it), whether carrying it has stopped (until it is seen again), and for a
    part attached to a body, the body's centre [3] at that frame (None when the body was not seen there)."""

    cloud: np.ndarray
    disturbed: bool
    released: bool
    anchor: np.ndarray | None = None


class CarryState(NamedTuple):
    """Between frames: the memory per object ever seen, the centres [3] of the clouds used at the previous frame
    (seen or carried), and that frame's time (None before the first frame)."""

    memory: dict[str, Memory]
    centres: dict[str, np.ndarray]
    t: float | None


def initial_carry_state() -> CarryState:
    """The state before the first frame: nothing remembered."""
    return CarryState({}, {}, None)


def centre_speeds(state: CarryState, centres: Mapping[str, np.ndarray], t: float) -> dict[str, float]:
    """Speed (m/s) per object of `centres` between the previous frame and time t: |c(k) - c(k-1)| / dt, NaN
    when it had no cloud at the previous frame."""
    out = {}
    for name, c in centres.items():
        prev = state.centres.get(name)
        if prev is None or state.t is None:
            out[name] = float("nan")
        else:
            out[name] = float(np.linalg.norm(c - prev)) / (t - state.t)
    return out


def carry_step(state: CarryState, clouds: Mapping[str, np.ndarray], t: float, options: CarryOptions,
               agents: Collection[str] = (), fixtures: Collection[str] = (),
               attached: Mapping[str, str] | None = None,
               ) -> tuple[dict[str, np.ndarray], set[str], CarryState]:
    """One frame of carry-forward: the frame's seen clouds ({name: [N, 3]}, only objects seen at t) -> the clouds
    to measure (the seen ones plus the carried ones), the names carried, and the next state.

    agents: the names of the objects never carried (perceive_video passes those of the classes options.agents);
    fixtures: the names of the objects that never count as moving (those of the classes options.fixtures);
    attached: part name -> body name (those of the class pairs options.attached): an unseen part is carried at
    its last seen cloud moved with its body's centre since then, while the body is seen.
    Pure: `state` is not modified. t: the frame's time in seconds, after state.t."""
    if state.t is not None and not t > state.t:
        raise QSRKError(f"carry t: expected a time after the previous frame's {state.t}, got {t}")
    seen = dict(clouds)
    index = CloudIndex(seen)
    speeds = centre_speeds(state, {n: index.centroid(n) for n in seen}, t)
    # NaN speed (no previous cloud) counts as moving: `not speed <= limit` is True for NaN
    movers = [n for n, v in speeds.items() if not v <= options.moving_speed and n not in fixtures]

    def touched_by_mover(name: str, idx: CloudIndex) -> bool:
        return any(m != name and idx.min_distance(name, m) <= options.contact_distance for m in movers)

    attached = attached or {}

    def anchor(name: str) -> np.ndarray | None:
        body = attached.get(name)
        return index.centroid(body) if body in seen else None

    memory = {n: Memory(c, n in movers or touched_by_mover(n, index), False, anchor(n)) for n, c in seen.items()}
    out = dict(seen)
    carried = set()
    for name, mem in state.memory.items():
        if name in seen:
            continue
        if name in attached:
            memory[name] = mem
            if mem.anchor is not None and attached[name] in seen:
                out[name] = mem.cloud + (index.centroid(attached[name]) - mem.anchor)
                carried.add(name)
            continue
        if name in agents:
            continue
        if mem.released or mem.disturbed:
            memory[name] = mem._replace(released=True)
            continue
        with_it = CloudIndex({**seen, name: mem.cloud})
        if touched_by_mover(name, with_it):
            memory[name] = mem._replace(released=True)
            continue
        memory[name] = mem
        out[name] = mem.cloud
        carried.add(name)
    centres = {n: (index.centroid(n) if n in seen else out[n].mean(axis=0)) for n in out}
    return out, carried, CarryState(memory, centres, float(t))


def carry_backward(seen: Sequence[Mapping[str, np.ndarray]], times: Sequence[float], options: CarryOptions,
                   agents: Collection[str] = (), fixtures: Collection[str] = (),
                   attached: Mapping[str, str] | None = None,
                   ) -> list[dict[str, np.ndarray]]:
    """Object permanence in reverse time: per frame k, the clouds {name: [N, 3]} that `carry_step` carries to k
    when it runs over the frames last to first (at times -t, so speeds and contacts are the forward ones). An
    object carried back to k has its next seen cloud there. seen: each frame's seen clouds (as carry_step takes
    them), times: the frames' times [T], increasing."""
    if len(seen) != len(times):
        raise QSRKError(f"carry_backward: expected one time per frame ({len(seen)} frames), got {len(times)}")
    state = initial_carry_state()
    out: list[dict[str, np.ndarray]] = [{} for _ in seen]
    for k in range(len(seen) - 1, -1, -1):
        clouds, carried, state = carry_step(state, seen[k], -float(times[k]), options, agents, fixtures, attached)
        out[k] = {n: clouds[n] for n in carried}
    return out


def visibility(since_subject, since_object) -> np.ndarray:
    """A pair's visibility per step, the observed column of `qsrnet(visibility=True)` (spec.VISIBILITY_LABELS),
    from its since_seen_subject / since_seen_object columns [N]: "never_seen" while an object of the pair has
    not been seen yet (NaN), "unseen" while one is out of sight (> 0; carried or not), else "seen". Object [N]."""
    from qsr_kinematics.spec import VISIBILITY_LABELS

    seen_, unseen, never = VISIBILITY_LABELS
    s, o = np.asarray(since_subject, float), np.asarray(since_object, float)
    out = np.where(np.isnan(s) | np.isnan(o), never, np.where((s != 0) | (o != 0), unseen, seen_))
    return out.astype(object)


def last_seen_index(seen: np.ndarray) -> np.ndarray:
    """Per frame k, the last frame <= k where seen (bool [T]) is True, -1 before the first: int [T]."""
    seen = np.asarray(seen, dtype=bool)
    return np.maximum.accumulate(np.where(seen, np.arange(len(seen)), -1)) if len(seen) else np.zeros(0, int)


def next_seen_index(seen: np.ndarray) -> np.ndarray:
    """Per frame k, the first frame >= k where seen (bool [T]) is True, T after the last: int [T]."""
    seen = np.asarray(seen, dtype=bool)
    return len(seen) - 1 - last_seen_index(seen[::-1])[::-1]


def steps_since_seen(seen: np.ndarray) -> np.ndarray:
    """Frames since an object was last seen, float [T], from seen (bool [T]): 0 where seen, k after k unseen
    frames, NaN before its first sighting (never seen yet)."""
    last = last_seen_index(seen)
    out = (np.arange(len(last)) - last).astype(float)
    out[last < 0] = np.nan
    return out
