"""The random activity script of one video and the continuous trajectories it implies.

A planner keeps the symbolic state (where the human stands, what the hand holds, whether the door is open,
which slot holds each object) and repeatedly draws one of the currently valid activities:
  approach(refrigerator | dining_table)  the human walks to a standing spot along the walkways,
  open / close(refrigerator)            at the refrigerator, hand empty; the hand rides the handle,
  pick(item)                             hand empty, item within reach from here, door open if it is inside,
  place(item, slot)                      slot free and big enough, within reach, door open if inside.
Each activity appends minimum-jerk segments (random durations, so speeds vary) to the channels; pauses of
random length follow, so every pair also sees exact rest (QTC "0"). A held item is rigidly attached to the
hand: its pose is hand(t) + Rz(dpsi(t)) offset, dpsi = torso yaw change since the grasp.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

import numpy as np

from qsr_kinematics.errors import QSRKError

from . import scene as S
from .geometry import solid_distance
from .motion import Channel, wrap_angle

DOOR_GRIP_Z = 1.05


@dataclass
class Activity:
    name: str  # approach | open | close | pick | place
    target: str  # refrigerator | dining_table | an item name
    t0: float
    t1: float
    source: str = ""  # pick: the slot left; place: the slot filled; approach: the spot reached

    def to_dict(self) -> dict:
        return {"activity": self.name, "target": self.target, "t_start": round(self.t0, 4),
                "t_end": round(self.t1, 4), "where": self.source}


@dataclass
class Script:
    """The channels of one video: torso (x, y, yaw), hand centre (x, y, z), door angle, item poses
    (x, y, z, yaw); plus the activity list and the shapes of the object set."""

    torso: Channel
    hand: Channel
    door: Channel
    items: dict[str, Channel]
    parts: dict[str, list]
    activities: list[Activity] = field(default_factory=list)
    object_set: str = "A"


# --- geometry helpers ----------------------------------------------------------------------------------------
def door_axes(angle: float) -> tuple[np.ndarray, np.ndarray]:
    """u (along the door, hinge to free edge) and n (out of the outer face), both [2], at an opening angle."""
    return np.array([-np.cos(angle), -np.sin(angle)]), np.array([np.sin(angle), -np.cos(angle)])


def door_grip(angle) -> np.ndarray:
    """Hand centre [N, 3] touching the handle bar's outer face at opening angles [N]."""
    angle = np.atleast_1d(np.asarray(angle, dtype=float))
    u = np.stack([-np.cos(angle), -np.sin(angle)], axis=-1)
    n = np.stack([np.sin(angle), -np.cos(angle)], axis=-1)
    xy = np.asarray(S.HINGE) + S.HANDLE_A * u + (S.HANDLE_B + S.HAND_R) * n
    return np.concatenate([xy, np.full((len(angle), 1), DOOR_GRIP_Z)], axis=1)


def door_edge_path(angle: float, outward_first: bool) -> np.ndarray:
    """Two hand waypoints [2, 3] that pass around the door's free edge (outer side, then inner side)."""
    u, n = door_axes(angle)
    h = np.asarray(S.HINGE)
    outer = np.r_[h + 0.74 * u + 0.10 * n, DOOR_GRIP_Z - 0.05]
    inner = np.r_[h + 0.72 * u - 0.10 * n, DOOR_GRIP_Z - 0.10]
    return np.stack([outer, inner] if outward_first else [inner, outer])


def shoulder(spot: S.Spot) -> np.ndarray:
    return S.human_to_world(spot.x, spot.y, spot.yaw, S.SHOULDER)[0]


def reachable(spot: S.Spot, points) -> bool:
    """Whether every hand centre in points [N, 3] is within the arm's reach of the spot's shoulder."""
    d = np.linalg.norm(np.atleast_2d(points) - shoulder(spot), axis=1)
    return bool(np.all(d <= S.REACH))


def grasp_point(parts, pose, approach) -> np.ndarray:
    """Hand centre [3] touching the item (surface distance 0) when it comes along the horizontal unit
    vector approach [2]: on the line through the item's axis, found by bisection on the exact distance."""
    x, y, z, yaw = pose
    hgt = S.height(parts)
    gz = z + float(np.clip(0.45 * hgt, S.HAND_R + 0.015, 0.10))  # clear of the support by > contact
    item = S.solid(parts, x, y, z, yaw)
    lo, hi = 0.0, 0.5  # offsets along -approach: lo overlaps, hi is clear

    def dist(s):
        hand = S.solid(S.HAND_GT, x - approach[0] * s, y - approach[1] * s, gz, 0.0)
        return float(solid_distance(hand, item))

    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if dist(mid) > 0.0 else (mid, hi)
    return np.array([x - approach[0] * hi, y - approach[1] * hi, gz])


def fits(parts, slot: S.Slot) -> bool:
    return S.footprint(parts) <= slot.radius + 1e-9 and S.height(parts) <= slot.clearance + 1e-9


def walk_path(a: str, b: str) -> list[str]:
    """Shortest walkway route between two spots (Dijkstra on the tiny graph), both ends included."""
    nbr: dict[str, list[str]] = {k: [] for k in S.SPOTS}
    for p, q in S.WALKWAYS:
        nbr[p].append(q)
        nbr[q].append(p)
    dist, prev, heap = {a: 0.0}, {}, [(0.0, a)]
    while heap:
        d, k = heapq.heappop(heap)
        if k == b:
            break
        for q in nbr[k]:
            nd = d + float(np.hypot(S.SPOTS[k].x - S.SPOTS[q].x, S.SPOTS[k].y - S.SPOTS[q].y))
            if nd < dist.get(q, np.inf):
                dist[q], prev[q] = nd, k
                heapq.heappush(heap, (nd, q))
    route = [b]
    while route[-1] != a:
        route.append(prev[route[-1]])
    return route[::-1]


# --- the planner ---------------------------------------------------------------------------------------------
class Planner:
    """Builds a Script by drawing valid activities until the clock passes the duration."""

    def __init__(self, rng: np.random.Generator, object_set: str, duration: float):
        self.rng, self.duration = rng, float(duration)
        self.parts = S.object_parts(object_set)
        self.object_set = object_set
        start = "home" if rng.random() < 0.5 else str(rng.choice(["refrigerator", "table_left", "table_right"]))
        sp = S.SPOTS[start]
        self.spot = start
        self.torso = Channel([sp.x, sp.y, sp.yaw])
        self.hand = Channel(S.human_to_world(sp.x, sp.y, sp.yaw, S.HAND_REST)[0])
        self.door_angle = 0.0 if rng.random() < 0.75 else float(rng.uniform(np.radians(60), np.radians(72)))
        self.door = Channel([self.door_angle])
        self.holding: str | None = None
        self.picked_from = ""
        self.attach_seg: list | None = None
        self.loc: dict[str, str] = {}
        self.items: dict[str, Channel] = {}
        free = list(S.SLOTS)
        for name in S.ITEMS:
            ok = [s for s in free if fits(self.parts[name], s)]
            slot = ok[int(rng.integers(len(ok)))]
            free.remove(slot)
            self.loc[name] = slot.name
            yaw = float(rng.uniform(-np.pi, np.pi))
            self.items[name] = Channel([slot.x, slot.y, slot.z, yaw])
        self.t = 0.0
        self.activities: list[Activity] = []

    # durations: a base time scaled by a random speed factor (slow and fast performers)
    def _dur(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(lo, hi))

    @property
    def here(self) -> S.Spot:
        return S.SPOTS[self.spot]

    def _rest(self) -> tuple[float, float, float]:
        return S.HAND_CARRY if self.holding else S.HAND_REST

    def _body_point(self, t: float, local) -> np.ndarray:
        x, y, yaw = self.torso.at(t)
        return S.human_to_world(x, y, yaw, local)[0]

    def _approach_dir(self) -> np.ndarray:
        return np.array([np.cos(self.here.yaw), np.sin(self.here.yaw)])

    def _slot(self, name: str) -> S.Slot:
        return next(s for s in S.SLOTS if s.name == name)

    def _door_ok(self, slot: S.Slot) -> bool:
        return slot.place != "refrigerator" or self.door_angle > np.radians(45)

    # -- validity ----------------------------------------------------------------------------------------------
    def _pick_plan(self, name: str):
        slot = self._slot(self.loc[name])
        if self.holding or slot.place != self.here.place or not self._door_ok(slot):
            return None
        pose = self.items[name].at(self.t)
        grasp = grasp_point(self.parts[name], pose, self._approach_dir())
        return (slot, pose, grasp) if reachable(self.here, grasp) else None

    def _place_plan(self, slot: S.Slot):
        name = self.holding
        if (name is None or slot.name in self.loc.values() or slot.place != self.here.place
                or not self._door_ok(slot) or not fits(self.parts[name], slot)):
            return None
        pose_now = self.items[name].at(self.t)
        hand_now = self.hand.at(self.t)
        target = np.array([slot.x, slot.y, slot.z])
        hand_target = target - (pose_now[:3] - hand_now)
        return (slot, np.r_[target, pose_now[3]], hand_target) if reachable(self.here, hand_target) else None

    def valid(self) -> list[tuple[str, object, float]]:
        """(activity, argument, weight) of every activity valid in the current state."""
        out: list[tuple[str, object, float]] = []
        for name in S.ITEMS:
            plan = self._pick_plan(name) if self.loc.get(name) else None
            if plan:
                out.append(("pick", (name, plan), 3.0))
        origin = self._slot(self.picked_from).place if self.holding else ""
        if self.holding:
            for slot in S.SLOTS:
                plan = self._place_plan(slot)
                if plan:  # putting it straight back is allowed but unlikely; carrying it elsewhere is likely
                    w = 0.3 if slot.name == self.picked_from else (1.0 if slot.place == origin else 3.0)
                    out.append(("place", plan, w))
        at_fridge = self.spot == "refrigerator" and not self.holding
        if at_fridge and self.door_angle == 0.0:
            out.append(("open", None, 2.5))
        if at_fridge and self.door_angle > 0.0:
            out.append(("close", None, 1.5))
        busy = sum(w for _, _, w in out)
        last = self.activities[-1].name if self.activities else ""
        for spot in ("refrigerator", "table_left", "table_right"):
            if spot == self.spot or (spot == "refrigerator" and self.holding and self.door_angle == 0.0):
                continue  # with the hand full the door cannot be opened: nowhere to put the item there
            w = 1.0 + (2.0 if busy == 0 else 0.0) + (3.0 if origin and S.SPOTS[spot].place != origin else 0.0)
            if S.SPOTS[spot].place == self.here.place:
                w *= 0.4  # moving along the table is a short approach
            out.append(("approach", spot, w * (0.3 if last == "approach" else 1.0)))
        return out

    # -- activities --------------------------------------------------------------------------------------------
    def approach(self, spot: str) -> None:
        route = walk_path(self.spot, spot)
        pts = np.array([[S.SPOTS[k].x, S.SPOTS[k].y] for k in route])
        length = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
        t0, t1 = self.t, self.t + max(1.0, length / self._dur(0.45, 0.95))
        torso0 = self.torso.at(t0)
        yaw1 = torso0[2] + float(wrap_angle(S.SPOTS[spot].yaw - torso0[2]))
        xy = Channel(torso0[:2])
        xy.path(t0, t1, pts[1:])
        yaw = Channel(torso0[2:])
        yaw.move(t0, t1, [yaw1])
        self.torso.add(t0, t1, lambda t: np.concatenate([xy(t), yaw(t)], axis=1))
        local = self._rest()
        self.hand.add(t0, t1, lambda t: self._body_world(t, local))
        self.activities.append(Activity("approach", S.SPOTS[spot].place, t0, t1, spot))
        self.spot, self.t = spot, t1

    def _body_world(self, t, local) -> np.ndarray:
        x, y, yaw = self.torso(t).T
        return S.human_to_world(x, y, yaw, local)

    def _hand_moves(self, moves) -> float:
        """Chain hand moves [(target [3] or polyline [K, 3], duration)], returns the end time."""
        t = self.t
        for target, dur in moves:
            target = np.asarray(target, dtype=float)
            if target.ndim == 2:
                self.hand.path(t, t + dur, target)
            else:
                self.hand.move(t, t + dur, target)
            t += dur
        return t

    def open_close(self, opening: bool) -> None:
        t0 = self.t
        a0 = self.door_angle
        a1 = float(self.rng.uniform(np.radians(60), np.radians(72))) if opening else 0.0
        grip0 = door_grip(a0)[0]
        u, n = door_axes(a0)
        pre = grip0 + 0.08 * np.r_[n, 0.0]
        rest = self._body_point(t0, S.HAND_REST)
        if opening:
            reach = [(pre, self._dur(0.5, 0.9)), (grip0, self._dur(0.25, 0.45))]
        else:  # around the free edge to the handle, which faces away from the human when open
            reach = [(np.vstack([door_edge_path(a0, False), pre]), self._dur(0.9, 1.4)),
                     (grip0, self._dur(0.25, 0.45))]
        self.t = self._hand_moves(reach) + self._dur(0.1, 0.3)
        ts, te = self.t, self.t + self._dur(1.0, 1.8)
        self.door.move(ts, te, [a1])
        self.hand.add(ts, te, lambda t: door_grip(self.door(t)[:, 0]))
        self.t = te + self._dur(0.05, 0.25)
        u1, n1 = door_axes(a1)
        out = door_grip(a1)[0] + 0.08 * np.r_[n1, 0.0]
        if opening:
            back = [(np.vstack([out, door_edge_path(a1, True), rest]), self._dur(0.9, 1.4))]
        else:
            back = [(np.vstack([out, rest]), self._dur(0.6, 1.0))]
        self.t = self._hand_moves(back)
        self.door_angle = a1
        self.activities.append(Activity("open" if opening else "close", "refrigerator", t0, self.t))

    def pick(self, name: str, plan) -> None:
        slot, pose, grasp = plan
        t0 = self.t
        a = np.r_[self._approach_dir(), 0.0]
        inside = slot.place == "refrigerator"
        pre = grasp - a * (0.34 if inside else 0.12) + np.r_[0, 0, 0.0 if inside else 0.04]
        lift = grasp + np.r_[0, 0, 0.025 if inside else S.CLEAR_Z - pose[2]]  # up first, clear of the others
        t = self._hand_moves([(pre, self._dur(0.6, 1.1)), (grasp, self._dur(0.3, 0.6))])
        t_grasp = t
        t += self._dur(0.15, 0.4)
        yaw_grasp = self.torso.at(t_grasp)[2]
        offset = pose[:3] - grasp
        item_yaw = pose[3]

        def carried(tt):
            dpsi = self.torso(tt)[:, 2] - yaw_grasp
            c, s = np.cos(dpsi), np.sin(dpsi)
            off = np.stack([c * offset[0] - s * offset[1], s * offset[0] + c * offset[1],
                            np.full_like(dpsi, offset[2])], axis=1)
            return np.concatenate([self.hand(tt) + off, (item_yaw + dpsi)[:, None]], axis=1)

        self.attach_seg = self.items[name].add(t_grasp, np.inf, carried)
        self.t = t
        moves = [(lift, self._dur(0.3, 0.6) if inside else self._dur(0.5, 0.9))]
        if inside:
            moves.append((lift - a * 0.34, self._dur(0.4, 0.8)))
        self.holding, self.picked_from = name, slot.name
        del self.loc[name]
        moves.append((self._body_point(t, S.HAND_CARRY), self._dur(0.5, 1.0)))
        self.t = self._hand_moves(moves)
        self.activities.append(Activity("pick", name, t0, self.t, slot.name))

    def place(self, plan) -> None:
        slot, target, hand_target = plan
        name = self.holding
        t0 = self.t
        a = np.r_[self._approach_dir(), 0.0]
        inside = slot.place == "refrigerator"
        if inside:  # in front of the slot, in, down
            moves = [(hand_target - a * 0.34 + np.r_[0, 0, 0.025], self._dur(0.6, 1.1)),
                     (hand_target + np.r_[0, 0, 0.025], self._dur(0.4, 0.7)), (hand_target, self._dur(0.25, 0.4))]
        else:  # over the slot, clear of the other items, then straight down
            moves = [(hand_target + np.r_[0, 0, S.CLEAR_Z + 0.01 - slot.z], self._dur(0.6, 1.1)),
                     (hand_target, self._dur(0.5, 0.9))]
        t_rel = self._hand_moves(moves)
        self.attach_seg[1] = t_rel  # from here the item rests where the hand left it
        rest_pose = np.array(target, dtype=float)
        self.items[name].add(t_rel, t_rel + 1.0, lambda tt: np.broadcast_to(rest_pose, (len(tt), 4)))
        self.t = t_rel + self._dur(0.15, 0.35)
        back = [(hand_target - a * (0.34 if inside else 0.10) + np.r_[0, 0, 0.03], self._dur(0.3, 0.6))]
        self.holding, self.attach_seg = None, None
        self.loc[name] = slot.name
        back.append((self._body_point(self.t, S.HAND_REST), self._dur(0.5, 0.9)))
        self.t = self._hand_moves(back)
        self.activities.append(Activity("place", name, t0, self.t, slot.name))

    def pause(self) -> None:
        long = self.rng.random() < 0.15
        self.t += self._dur(1.5, 3.0) if long else self._dur(0.2, 1.3)

    def run(self) -> Script:
        self.pause()
        while self.t < self.duration:
            options = self.valid()
            w = np.array([o[2] for o in options])
            name, arg, _ = options[int(self.rng.choice(len(options), p=w / w.sum()))]
            if name == "approach":
                self.approach(arg)
            elif name in ("open", "close"):
                self.open_close(name == "open")
            elif name == "pick":
                self.pick(*arg)
            else:
                self.place(arg)
            self.pause()
        return Script(self.torso, self.hand, self.door, self.items, self.parts, self.activities, self.object_set)


def plan_video(rng: np.random.Generator, object_set: str = "A", duration: float = 30.0) -> Script:
    """A random, physically valid activity script of about `duration` seconds (see module docstring)."""
    if not duration > 0:
        raise QSRKError(f"duration: expected seconds > 0, got {duration}")
    return Planner(rng, object_set, duration).run()


class States(dict):
    """Sampled channels at times t [T]: torso [T, 3], hand [T, 3], door [T], item name -> [T, 4]."""


def sample(script: Script, t: np.ndarray) -> States:
    """All channels evaluated at the frame times t [T]."""
    st = States()
    st["t"] = np.asarray(t, dtype=float)
    st["torso"] = script.torso(t)
    st["hand"] = script.hand(t)
    st["door"] = script.door(t)[:, 0]
    for name, ch in script.items.items():
        st[name] = ch(t)
    return st
