"""What to draw: the static primitives and the moving ones at one frame (door, items, the human's body).

The arms are drawn from the shoulder and hand positions with two-link inverse kinematics; they are not part of
any tracked solid (the pairs use the torso and the hand only), so their exact shape does not matter for truth.
"""

from __future__ import annotations

import numpy as np

from . import scene as S
from .render import Prim, capsule_prims, part_prims

ID = S.INSTANCES
LEFT_HAND_REST = (0.05, 0.24, 0.84)


def static_prims() -> list[Prim]:
    """Room (id 0), refrigerator body (id 1) and dining table (id 2): cast once."""
    return (part_prims(S.room_parts(), 0, 0, 0, 0, 0) + part_prims(S.fridge_body_render(), 0, 0, 0, 0, ID["refrigerator"])
            + part_prims(S.table_parts(), 0, 0, 0, 0, ID["dining_table"]))


def elbow(shoulder, hand, outward, forward) -> np.ndarray:
    """Elbow [3] of a two-link arm (upper UPPER_ARM, fore FOREARM) from shoulder to hand [3], bending towards
    down, back and a little outward. Law of cosines: a = (L1^2 - L2^2 + d^2) / 2d along the arm, h = sqrt(L1^2 - a^2) off it."""
    L1, L2 = S.UPPER_ARM, S.FOREARM
    v = np.asarray(hand, dtype=float) - shoulder
    dist = float(np.linalg.norm(v))
    e = v / max(dist, 1e-9)
    d = float(np.clip(dist, abs(L1 - L2) + 1e-3, L1 + L2 - 1e-6))
    a = (L1**2 - L2**2 + d**2) / (2 * d)
    h = np.sqrt(max(L1**2 - a**2, 0.0))
    pole = np.array([0.0, 0.0, -0.8]) + 0.2 * np.asarray(outward, dtype=float) - 0.4 * np.asarray(forward, dtype=float)
    pole -= (pole @ e) * e
    pole /= max(np.linalg.norm(pole), 1e-9)
    return shoulder + a * e + h * pole


def arm_prims(shoulder, hand, outward, forward, inst: int) -> list[Prim]:
    el = elbow(shoulder, hand, outward, forward)
    fore = np.asarray(hand) - el
    wrist = hand - S.HAND_R * 0.8 * fore / max(np.linalg.norm(fore), 1e-9)
    return capsule_prims(shoulder, el, 0.045, "shirt", inst) + capsule_prims(el, wrist, 0.036, "skin", inst)


def human_prims(torso, hand) -> list[Prim]:
    """Torso (id human), head, neck, legs, both arms (id body) and the right hand (id hand) at one frame."""
    x, y, yaw = (float(v) for v in torso)
    out = part_prims(S.TORSO_GT, x, y, 0.0, yaw, ID["human"])
    out += part_prims(S.BODY_PARTS, x, y, 0.0, yaw, ID["body"])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    sh_r = S.human_to_world(x, y, yaw, S.SHOULDER)[0]
    sh_l = S.human_to_world(x, y, yaw, S.LEFT_SHOULDER)[0]
    left_hand = S.human_to_world(x, y, yaw, LEFT_HAND_REST)[0]
    out += arm_prims(sh_r, np.asarray(hand, dtype=float), right, forward, ID["body"])
    out += arm_prims(sh_l, left_hand, -right, forward, ID["body"])
    out += [Prim("sphere", (S.HAND_R,), np.eye(3), np.asarray(hand, dtype=float), "skin", ID["hand"]),
            Prim("sphere", (S.HAND_R,), np.eye(3), left_hand, "skin", ID["body"])]
    return out


def dynamic_prims(states: dict, k: int, parts: dict) -> list[Prim]:
    """Door, items and human at frame k of the sampled states (see activities.sample)."""
    angle = float(states["door"][k])
    out = part_prims(S.DOOR_PARTS, S.HINGE[0], S.HINGE[1], 0.0, float(S.door_yaw(angle)), ID["refrigerator"])
    for name in S.ITEMS:
        x, y, z, yaw = (float(v) for v in states[name][k])
        out += part_prims(parts[name], x, y, z, yaw, ID[name])
    return out + human_prims(states["torso"][k], states["hand"][k])
