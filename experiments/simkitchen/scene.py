"""The kitchen: camera, layout, object sets (shapes as parts), instances, slots and standing spots.

World frame: x to the right of the camera, y away from it, z up; metres, floor at z = 0.
An object is a rigid set of parts in its own frame (origin at its bottom centre, z up, yaw about z); its pose at
T frames is (x, y, z, yaw), each [T]. Parts are analytic primitives: "box" (hx, hy), vertical "cyl" (r,),
"ball" (r,), "cup" (r_out, r_in, floor): a cylinder with a cavity open at the top.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from qsr_kinematics.errors import QSRKError

from .geometry import Ball, Prism


class Part(NamedTuple):
    """A primitive in its object's frame: z in [z0, z1], centred at (dx, dy); material names a colour/pattern."""

    kind: str
    dims: tuple
    z0: float
    z1: float
    material: str
    dx: float = 0.0
    dy: float = 0.0


@dataclass(frozen=True)
class Camera:
    """Pinhole camera. R_wc [3, 3]: columns are the camera axes (x right, y down, z forward) in the world;
    C [3]: its centre. A camera point p_c maps to the world as p_w = R_wc p_c + C."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    R_wc: np.ndarray = field(repr=False)
    C: np.ndarray = field(repr=False)
    depth_scale: float = 1000.0  # depth PNG units per metre (uint16 millimetres)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def to_dict(self) -> dict:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R_wc, self.C
        return {
            "width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy, "cx": self.cx,
            "cy": self.cy, "K": self.K.tolist(), "camera_to_world": T.tolist(),
            "world_to_camera": np.linalg.inv(T).tolist(), "depth_scale": self.depth_scale,
            "depth_unit": "uint16 PNG, value / depth_scale = z in metres along the optical axis; 0 = no reading",
            "convention": "OpenCV camera axes (x right, y down, z forward); world x right, y away, z up",
        }


CAMERA_EYE = (0.45, -0.95, 2.05)
CAMERA_TARGET = (0.38, 2.05, 0.85)
# The calibrated cameras, (eye, target) each: 0 is the front camera of every video; 1, high in the front-left
# corner, is the second camera of two-camera videos (issue #10's occlusion table). The door hinges on the right,
# so 1 sees into the open fridge; it sees the hand where the body hides it from 0 (true masks, 8 set-A videos:
# the hand is seen in 84 % of frames by either camera, 75 % by camera 0), but nothing sees into the closed fridge.
CAMERA_POSES = ((CAMERA_EYE, CAMERA_TARGET), ((-1.50, -0.60, 2.40), (0.60, 2.30, 0.90)))


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """R_wc [3, 3] of a camera at eye looking at target: z = forward, x = forward x up (right), y = z x x (down)."""
    eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def camera(width: int = 640, height: int = 480, index: int = 0) -> Camera:
    """Camera `index` of CAMERA_POSES: 640 x 480 gives fx = fy = 525, cx = 319.5, cy = 239.5; other sizes scale
    fx, fy with width / 640 (same field of view) and put the principal point at the image centre."""
    if not 0 <= index < len(CAMERA_POSES):
        raise QSRKError(f"camera: expected an index in [0, {len(CAMERA_POSES) - 1}], got {index!r}")
    eye, target = CAMERA_POSES[index]
    s = width / 640.0
    return Camera(width, height, 525.0 * s, 525.0 * s, (width - 1) / 2.0, (height - 1) / 2.0,
                  look_at(eye, target), np.asarray(eye, dtype=float))


def default_camera(width: int = 640, height: int = 480) -> Camera:
    """The front camera (`camera(width, height, 0)`), the only one of one-camera videos."""
    return camera(width, height, 0)


# --- instances ------------------------------------------------------------------------------------------------
# Mask ids. "human" is the torso only (the solid of the pairs); the head, neck, legs and arms are "body".
INSTANCES = {
    "refrigerator": 1, "dining_table": 2, "bottle": 3, "bowl": 4, "apple": 5, "cracker": 6,
    "human": 7, "hand": 8, "body": 9,
}
CLASSES = {
    "refrigerator": "refrigerator", "dining_table": "dining_table", "bottle": "bottle", "bowl": "bowl",
    "apple": "apple", "cracker": "cracker", "human": "person_torso", "hand": "person_hand", "body": "person_other",
}
ITEMS = ("bottle", "bowl", "apple", "cracker")
OBJECT_SETS = ("A", "B")

# --- furniture (world frame) -------------------------------------------------------------------------------
FRIDGE_X = (0.90, 1.50)
FRIDGE_Y = (2.30, 2.95)
FRIDGE_H = 1.75
WALL = 0.04
SHELVES = (0.88, 1.24)  # top surfaces of the two shelves
HINGE = (1.50, 2.30)  # door hinge (vertical axis), right front edge of the body
DOOR_W, DOOR_T = 0.60, 0.04
HANDLE_A, HANDLE_B = 0.54, 0.085  # handle bar: distance from the hinge along the door, outer face offset
TABLE_X = (-0.70, 0.25)
TABLE_Y = (1.35, 2.05)
TABLE_TOP = 0.76
CLEAR_Z = 1.05  # a carried item's bottom above this clears every item standing on the table


def _box(x0, x1, y0, y1, z0, z1, material) -> Part:
    return Part("box", ((x1 - x0) / 2, (y1 - y0) / 2), z0, z1, material, (x0 + x1) / 2, (y0 + y1) / 2)


def fridge_body_render() -> list[Part]:
    """The body as the camera sees it: side, back, top and bottom walls and two shelves (world frame)."""
    (x0, x1), (y0, y1), h, w = FRIDGE_X, FRIDGE_Y, FRIDGE_H, WALL
    parts = [
        _box(x0, x0 + w, y0, y1, 0.0, h, "fridge"), _box(x1 - w, x1, y0, y1, 0.0, h, "fridge"),
        _box(x0, x1, y1 - w, y1, 0.0, h, "fridge_in"), _box(x0, x1, y0, y1, h - w, h, "fridge"),
        _box(x0, x1, y0, y1, 0.0, 0.10, "fridge"),
    ]
    parts += [_box(x0 + w, x1 - w, y0 + 0.02, y1 - w, s - 0.02, s, "shelf") for s in SHELVES]
    return parts


FRIDGE_BODY_GT = [_box(*FRIDGE_X, *FRIDGE_Y, 0.0, FRIDGE_H, "fridge")]  # its region includes the interior

# Door frame: origin at the hinge, local x along the door (towards the free edge), local y out of its outer face.
DOOR_PARTS = [
    Part("box", (DOOR_W / 2, DOOR_T / 2), 0.01, FRIDGE_H, "fridge", DOOR_W / 2, DOOR_T / 2),
    Part("box", (0.02, 0.01), 0.85, 1.25, "handle", HANDLE_A, HANDLE_B - 0.01),
]


def door_yaw(angle) -> np.ndarray:
    """Door-frame yaw [T] from the opening angle [T] (0 = closed): local x = (-cos a, -sin a)."""
    return np.pi + np.asarray(angle, dtype=float)


def table_parts() -> list[Part]:
    (x0, x1), (y0, y1), top, leg, ins = TABLE_X, TABLE_Y, TABLE_TOP, 0.05, 0.04
    parts = [_box(x0, x1, y0, y1, top - 0.04, top, "wood")]
    for lx in (x0 + ins, x1 - ins - leg):
        for ly in (y0 + ins, y1 - ins - leg):
            parts.append(_box(lx, lx + leg, ly, ly + leg, 0.0, top - 0.04, "wood_leg"))
    return parts


def room_parts() -> list[Part]:
    """Background (mask id 0): floor, walls, a counter with a sink, a window."""
    return [
        _box(-2.2, 2.4, -2.0, 3.2, -0.05, 0.0, "floor"),
        _box(-2.2, 2.4, 3.0, 3.1, 0.0, 2.6, "wall"),
        _box(-1.7, -1.6, -2.0, 3.2, 0.0, 2.6, "wall2"),
        _box(1.85, 1.95, -2.0, 3.2, 0.0, 2.6, "wall2"),
        _box(-1.6, -1.0, 0.9, 3.0, 0.0, 0.88, "counter"),
        _box(-1.62, -0.98, 0.88, 3.0, 0.88, 0.92, "worktop"),
        _box(-1.6, -0.5, 2.98, 3.0, 1.25, 1.95, "window"),
        _box(-1.6, -1.02, 2.55, 3.0, 1.40, 2.05, "cupboard"),
        _box(-0.05, 0.55, 2.99, 3.0, 1.05, 1.65, "picture"),
    ]


# --- the human -----------------------------------------------------------------------------------------------
# Human frame: origin on the floor under the torso centre, local x forward, local y to the left.
TORSO_HALF = (0.11, 0.18)
TORSO_Z = (0.85, 1.40)
SHOULDER = (0.0, -0.205, 1.36)  # right (active) shoulder
LEFT_SHOULDER = (0.0, 0.205, 1.36)
UPPER_ARM, FOREARM = 0.32, 0.40  # shoulder-elbow, elbow-hand centre
REACH = UPPER_ARM + FOREARM
HAND_R = 0.045
HAND_REST = (0.06, -0.24, 0.84)  # hand centre of the hanging right arm (human frame), above table height
HAND_CARRY = (0.22, -0.06, 1.15)  # hand centre while carrying: the item clears those on the table

TORSO_GT = [Part("box", TORSO_HALF, TORSO_Z[0], TORSO_Z[1], "shirt")]
HAND_GT = [Part("ball", (HAND_R,), -HAND_R, HAND_R, "skin")]
BODY_PARTS = [
    Part("cyl", (0.075,), 0.0, 0.85, "pants", 0.0, 0.095),
    Part("cyl", (0.075,), 0.0, 0.85, "pants", 0.0, -0.095),
    Part("cyl", (0.05,), 1.40, 1.46, "skin"),
    Part("ball", (0.105,), 1.45, 1.66, "skin"),
]

# --- small objects (frame origin at the bottom centre) -----------------------------------------------------
SETS = {
    "A": {
        "bottle": [Part("cyl", (0.033,), 0.0, 0.19, "bottle"), Part("cyl", (0.013,), 0.19, 0.25, "bottle_cap")],
        "bowl": [Part("cyl", (0.045,), 0.0, 0.012, "bowl"), Part("cup", (0.078, 0.071, 0.006), 0.012, 0.075,
                                                                   "bowl")],
        "apple": [Part("ball", (0.038,), 0.0, 0.076, "apple")],
        "cracker": [Part("box", (0.08, 0.03), 0.0, 0.22, "cracker")],
    },
    "B": {
        "bottle": [Part("box", (0.035, 0.035), 0.0, 0.17, "bottle"),
                   Part("cyl", (0.016,), 0.17, 0.235, "bottle_cap")],
        "bowl": [Part("cup", (0.10, 0.093, 0.006), 0.0, 0.045, "bowl")],
        "apple": [Part("ball", (0.046,), 0.0, 0.092, "apple"), Part("cyl", (0.004,), 0.092, 0.108, "stem")],
        "cracker": [Part("cyl", (0.038,), 0.0, 0.23, "cracker")],
    },
}


def object_parts(object_set: str) -> dict[str, list[Part]]:
    if object_set not in SETS:
        raise QSRKError(f"object_set: expected one of {list(OBJECT_SETS)}, got {object_set!r}")
    return SETS[object_set]


def footprint(parts: list[Part]) -> float:
    """Largest horizontal distance of the parts from the object's vertical axis (any yaw)."""
    out = 0.0
    for p in parts:
        ext = np.hypot(*p.dims[:2]) if p.kind == "box" else p.dims[0]
        out = max(out, float(np.hypot(p.dx, p.dy) + ext))
    return out


def height(parts: list[Part]) -> float:
    return max(p.z1 for p in parts)


# --- where things go and where the human stands ------------------------------------------------------------
class Slot(NamedTuple):
    name: str
    place: str  # "dining_table" or "refrigerator"
    x: float
    y: float
    z: float  # support surface height
    radius: float  # an object fits when its footprint <= radius ...
    clearance: float  # ... and its height <= clearance


SLOTS = (
    *(Slot(f"table_{i}", "dining_table", x, 1.85, TABLE_TOP, 0.115, 1.0)
      for i, x in enumerate((-0.58, -0.33, -0.08, 0.15))),
    Slot("fridge_low_l", "refrigerator", 1.045, 2.50, SHELVES[0], 0.10, SHELVES[1] - 0.02 - SHELVES[0] - 0.01),
    Slot("fridge_low_r", "refrigerator", 1.30, 2.50, SHELVES[0], 0.10, SHELVES[1] - 0.02 - SHELVES[0] - 0.01),
    Slot("fridge_up_l", "refrigerator", 1.045, 2.50, SHELVES[1], 0.10, FRIDGE_H - WALL - SHELVES[1] - 0.01),
    Slot("fridge_up_r", "refrigerator", 1.30, 2.50, SHELVES[1], 0.10, FRIDGE_H - WALL - SHELVES[1] - 0.01),
)


class Spot(NamedTuple):
    name: str
    x: float
    y: float
    yaw: float  # facing direction (cos yaw, sin yaw)
    place: str  # what standing here approaches ("" = none)


SPOTS = {
    "home": Spot("home", 0.45, 0.80, np.pi / 2, ""),
    "corridor_s": Spot("corridor_s", 0.62, 1.30, np.pi / 2, ""),
    "corridor_n": Spot("corridor_n", 0.58, 2.50, 0.0, ""),
    "refrigerator": Spot("refrigerator", 0.75, 1.90, np.pi / 2, "refrigerator"),
    "table_left": Spot("table_left", -0.45, 2.22, -np.pi / 2, "dining_table"),
    "table_right": Spot("table_right", 0.10, 2.22, -np.pi / 2, "dining_table"),
    "behind_left": Spot("behind_left", -0.45, 2.50, -np.pi / 2, ""),  # step back from the table before turning
    "behind_right": Spot("behind_right", 0.10, 2.50, -np.pi / 2, ""),
}
WALKWAYS = (("home", "corridor_s"), ("corridor_s", "refrigerator"), ("corridor_s", "corridor_n"),
            ("corridor_n", "refrigerator"), ("corridor_n", "behind_right"), ("behind_right", "table_right"),
            ("behind_left", "table_left"), ("behind_left", "behind_right"), ("table_right", "table_left"))


def human_to_world(x, y, yaw, local) -> np.ndarray:
    """World points [T, 3] of a human-frame point (forward, left, z) for poses x, y, yaw [T]."""
    x, y, yaw = np.broadcast_arrays(*(np.atleast_1d(np.asarray(v, dtype=float)) for v in (x, y, yaw)))
    a, b, z = local
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([x + c * a - s * b, y + s * a + c * b, np.full_like(x, z)], axis=-1)


# --- parts to solids ------------------------------------------------------------------------------------------
def part_piece(part: Part, x, y, z, yaw):
    """The exact-geometry piece (Prism or Ball, fields [T]) of a part placed at pose (x, y, z, yaw) [T].

    A cup's piece is its full outer cylinder: a container's region includes what it can hold."""
    x, y, z, yaw = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (x, y, z, yaw)))
    c, s = np.cos(yaw), np.sin(yaw)
    px, py = x + c * part.dx - s * part.dy, y + s * part.dx + c * part.dy
    zero = np.zeros_like(x)
    if part.kind == "ball":
        return Ball(px, py, z + 0.5 * (part.z0 + part.z1), zero + part.dims[0])
    if part.kind == "box":
        hx, hy, rad = part.dims[0], part.dims[1], 0.0
    elif part.kind in ("cyl", "cup"):
        hx, hy, rad = 0.0, 0.0, part.dims[0]
    else:
        raise QSRKError(f"part.kind: expected box, cyl, ball or cup, got {part.kind!r}")
    return Prism(px, py, zero + hx, zero + hy, yaw, zero + rad, z + part.z0, z + part.z1)


def solid(parts: list[Part], x, y, z, yaw) -> tuple:
    """A solid: the tuple of its parts' pieces at the poses [T]."""
    return tuple(part_piece(p, x, y, z, yaw) for p in parts)
