"""The mesh-model baseline (paper Table II, [3]): known object shapes placed at poses fitted to the clouds, and
the relations of the placed shapes.

Shapes known beforehand (`simkitchen_shapes`): SimKitchen's own part lists (scene.py) of the object set the
method was built for, set A, also when the video shows set B's objects (the paper's Table III). The human is
its torso box and the hand its ball: the same rigid solids SimKitchen's labels use (the arms are not part of
any pair), so no articulated body model is needed. The refrigerator is articulated: body plus a door on its
hinge, whose opening angle is fitted too (a grid of angles, the best trimmed fit). Each shape has surface
samples (shapes.py: for furniture its rendered surfaces, so the open refrigerator's inside and shelves) to fit
with, and its exact solid (scene.solid: boxes, cylinders, balls; containers include their cavity) to measure.

Per video, object and frame where the object is seen, its pose (x, y, z, yaw) is fitted by trimmed ICP of the
surface samples to its sampled cloud (icp.py: cloud -> model matching, upright poses: SimKitchen's objects
only turn about z, and its exact geometry is of vertical prisms). Initial pose: the previous frame's fit,
moved by the cloud centroid's displacement since (a carried item moves fast between frames); at an object's
first sighting, the model centroid on the cloud centroid at a few headings, the best fit kept; every later
frame also tries a fresh start at the tracked heading, the model's top on the cloud's highest point (the
tracked start alone stayed in a local minimum once carried into one), the lower trimmed RMS winning. Furniture
(`static`: the refrigerator, the dining table) is not moved: it stands where the scene's layout puts it (the
identity pose, its parts being in world coordinates); only the refrigerator door's opening is fitted, the
candidate angle whose surface fits the cloud best.

Relations: groundtruth.pair_truth on the placed solids, the geometry SimKitchen's labels come from: m1 = the
solids' surface distance, containment by solid_inside, rates from the solids' volume centroids, then the
calculi's thresholds. A pair gets "" where one of its objects is unseen (QTC also at the next frame).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pandas as pd

from experiments.simkitchen import scene as S
from experiments.simkitchen.groundtruth import pair_truth
from experiments.simkitchen.scene import Part
from qsr_kinematics.calculi import Thresholds
from qsr_kinematics.errors import QSRKError

from .icp import icp, inverse_transform, pose_matrix, tree_nearest, trimmed_rms, upright_pose
from .shapes import shape_surface
from .tracks import check_columns, check_mode, frame_times, label_rows, video_pairs

DOOR_ANGLES = np.radians(np.arange(0.0, 90.1, 4.5))  # candidate door openings (SimKitchen: 0 or 60-72 deg)
HEADINGS = np.radians((0.0, 45.0, 90.0, 135.0))     # first-sighting starts; SimKitchen's shapes are pi-symmetric
ANGLE_POINTS = 64  # cloud points that score the door angles (evenly spaced; the fit itself uses them all)


@dataclass(frozen=True)
class Hinge:
    """A door on a vertical hinge: parts and surface samples [M, 3] in the door's frame, the hinge (x, y) in
    the body's frame; the door frame's yaw relative to the body is scene.door_yaw(opening angle)."""

    parts: tuple[Part, ...]
    surface: np.ndarray
    origin: tuple[float, float]


@dataclass(frozen=True)
class ShapeModel:
    """A known shape: its solid's parts and surface samples [M, 3] in its frame, whether it is furniture
    (static: kept at its nominal pose, the identity), and an optional hinged door."""

    name: str
    parts: tuple[Part, ...]
    surface: np.ndarray
    static: bool = False
    hinge: Hinge | None = None


@lru_cache(maxsize=4)
def simkitchen_shapes(object_set: str = "A", spacing: float = 0.01) -> dict[str, ShapeModel]:
    """The shape models of SimKitchen's tracked objects, items of `object_set` (module docstring). Furniture is
    sampled twice as coarsely (it is large; its fit needs no finer detail)."""
    items = S.object_parts(object_set)
    coarse = 2 * spacing
    door = Hinge(tuple(S.DOOR_PARTS), shape_surface(S.DOOR_PARTS, coarse), S.HINGE)
    shapes = {
        "human": ShapeModel("human", tuple(S.TORSO_GT), shape_surface(S.TORSO_GT, spacing)),
        "hand": ShapeModel("hand", tuple(S.HAND_GT), shape_surface(S.HAND_GT, spacing)),
        "refrigerator": ShapeModel("refrigerator", tuple(S.FRIDGE_BODY_GT),
                                   shape_surface(S.fridge_body_render(), coarse), True, door),
        "dining_table": ShapeModel("dining_table", tuple(S.table_parts()), shape_surface(S.table_parts(), coarse),
                                   True),
    }
    for name in S.ITEMS:
        shapes[name] = ShapeModel(name, tuple(items[name]), shape_surface(items[name], spacing))
    return shapes


def hinged_nearest(body, door, hinge: Hinge, angle: float):
    """`nearest` (icp.Nearest) of a body with its door open by `angle`: per query point (body frame) the
    closer of the body's nearest sample and the door's (the door's mapped from its frame to the body's)."""
    door_pose = pose_matrix(hinge.origin[0], hinge.origin[1], 0.0, float(S.door_yaw(angle)))

    def nearest(query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cb, db = body(query)
        cd, dd = door(inverse_transform(door_pose, query))
        cd = cd @ door_pose[:3, :3].T + door_pose[:3, 3]
        use_door = dd < db
        return np.where(use_door[:, None], cd, cb), np.where(use_door, dd, db)

    return nearest


@dataclass
class ObjectTracker:
    """Fits one shape to its clouds frame by frame (module docstring); `step` returns the frame's pose [4]
    (x, y, z, yaw) and the door angle (NaN without a hinge)."""

    model: ShapeModel
    iterations: int = 10
    trim: float = 0.8
    upright: bool = True   # False: full 6-D ICP, its heading kept for the (upright) solid

    def __post_init__(self):
        self.nearest = tree_nearest(self.model.surface)
        self.centroid = self.model.surface.mean(axis=0)
        self.top = self.model.surface[:, 2].max()
        self.door = tree_nearest(self.model.hinge.surface) if self.model.hinge else None
        self.pose: np.ndarray | None = None        # the last fit [4, 4]
        self.seen_at: np.ndarray | None = None     # the cloud centroid at the last fit

    def _placed(self, cloud: np.ndarray, yaw: float, top: bool) -> np.ndarray:
        """A start at heading yaw: the model's centroid on the cloud's in x, y; in z its centroid on the
        cloud's (top=False) or its top on the cloud's highest point (top=True: seen from above, the top is
        in view while the centroid of the visible surface lies above the solid's)."""
        T = pose_matrix(0, 0, 0, yaw)
        T[:3, 3] = cloud.mean(axis=0) - T[:3, :3] @ self.centroid
        if top:
            T[2, 3] = cloud[:, 2].max() - self.top
        return T

    def _starts(self, cloud: np.ndarray) -> list[np.ndarray]:
        """The tracked start (the last fit moved by the centroid's displacement) and a fresh one at its heading:
        the fresh start gets the fit out of a local minimum it was carried into; at a first sighting, fresh
        starts at HEADINGS."""
        if self.pose is None:
            return [self._placed(cloud, yaw, top) for yaw in HEADINGS for top in (False, True)]
        moved = self.pose.copy()
        moved[:3, 3] += cloud.mean(axis=0) - self.seen_at
        return [moved, self._placed(cloud, float(upright_pose(self.pose)[3]), True)]

    def door_angle(self, cloud: np.ndarray) -> float:
        """The candidate opening (DOOR_ANGLES) whose body-and-door surface fits `cloud` (body frame) best by
        the trimmed RMS, scored on ANGLE_POINTS evenly spaced points."""
        local = cloud[np.linspace(0, len(cloud) - 1, min(len(cloud), ANGLE_POINTS)).astype(int)]
        fits = [trimmed_rms(hinged_nearest(self.nearest, self.door, self.model.hinge, a)(local)[1], self.trim)
                for a in DOOR_ANGLES]
        return float(DOOR_ANGLES[int(np.argmin(fits))])

    def step(self, cloud: np.ndarray) -> tuple[np.ndarray, float]:
        if self.model.static:
            # furniture stays where the scene puts it: fitting its body let the refrigerator slide along its
            # front by 5-30 cm (a front-on view hardly constrains it), so only the door is fitted
            self.pose = np.eye(4)
            return upright_pose(self.pose), (self.door_angle(cloud) if self.door is not None else float("nan"))
        fits = [icp(self.nearest, cloud, start, self.iterations, self.trim, self.upright)
                for start in self._starts(cloud)]
        best = min(fits, key=lambda f: f.rms)
        self.pose, self.seen_at = best.pose, cloud.mean(axis=0)
        return upright_pose(best.pose), float("nan")


def fit_poses(model: ShapeModel, clouds: list[np.ndarray | None], iterations: int = 10, trim: float = 0.8,
              upright: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Poses [T, 4] (x, y, z, yaw) and door angles [T] of one shape over a video's clouds (None / empty =
    unseen: NaN rows)."""
    tracker = ObjectTracker(model, iterations, trim, upright)
    poses, angles = np.full((len(clouds), 4), np.nan), np.full(len(clouds), np.nan)
    for k, cloud in enumerate(clouds):
        if cloud is not None and len(cloud):
            poses[k], angles[k] = tracker.step(np.asarray(cloud, dtype=float))
    return poses, angles


def placed_solid(model: ShapeModel, poses: np.ndarray, angles: np.ndarray | None = None) -> tuple:
    """The shape's exact solid (scene.solid pieces with fields [T]) at poses [T, 4] (x, y, z, yaw), its door
    (if any) at opening angles [T] on the hinge carried by the pose."""
    x, y, z, yaw = np.asarray(poses, dtype=float).T
    solid = S.solid(list(model.parts), x, y, z, yaw)
    if model.hinge is not None:
        if angles is None:
            raise QSRKError(f"{model.name}: angles: expected door angles [T] for a hinged shape, got None")
        hx, hy = model.hinge.origin
        c, s = np.cos(yaw), np.sin(yaw)
        solid += S.solid(list(model.hinge.parts), x + c * hx - s * hy, y + s * hx + c * hy, z,
                         yaw + S.door_yaw(angles))
    return solid


def pair_labels(t: np.ndarray, a: tuple, b: tuple, seen_a: np.ndarray, seen_b: np.ndarray,
                thresholds: Thresholds | None = None) -> dict[str, np.ndarray]:
    """{"rcc", "qtc", "qdc"} labels [T] of two placed solids by SimKitchen's ground-truth rule
    (groundtruth.pair_truth), "" where one is unseen (QTC: now or at the previous frame)."""
    with np.errstate(invalid="ignore"):
        truth = pair_truth(t, a, b, thresholds or Thresholds())
    both = np.asarray(seen_a, bool) & np.asarray(seen_b, bool)
    out = {c: np.where(both, truth[c], "").astype(object) for c in ("rcc", "qdc")}
    out["qtc"] = np.where(both & np.r_[False, both[:-1]], truth["qtc"], "").astype(object)
    return out


def video_labels(metrics: pd.DataFrame, points: dict, shapes: dict[str, ShapeModel],
                 thresholds: Thresholds | None = None, iterations: int = 10, trim: float = 0.8,
                 upright: bool = True) -> pd.DataFrame:
    """The mesh-model labels of one video (a row per row of `metrics`, tracks.OUTPUT_COLUMNS); points:
    (frame, object) -> world points [N, 3] of the seen objects (ObjectRecorder.points())."""
    frames, t = frame_times(metrics)
    pairs = video_pairs(metrics)
    names = list(dict.fromkeys(n for p in pairs for n in p))
    unknown = [n for n in names if n not in shapes]
    if unknown:
        raise QSRKError(f"pairs: object(s) {unknown} have no shape model; the shapes are {sorted(shapes)}")
    solids, seen = {}, {}
    for n in names:
        clouds = [points.get((int(k), n)) for k in frames]
        poses, angles = fit_poses(shapes[n], clouds, iterations, trim, upright)
        seen[n] = np.isfinite(poses[:, 0])
        solids[n] = placed_solid(shapes[n], np.nan_to_num(poses), np.nan_to_num(angles))
    labels = {(s, o): pair_labels(t, solids[s], solids[o], seen[s], seen[o], thresholds) for s, o in pairs}
    return label_rows(metrics, labels)


class MeshModel:
    """Estimator "Mesh model" (source "segmenter"): set A's shapes (always: the paper's protocol), nothing to
    fit from the training videos; see the module docstring."""

    name = "Mesh model"
    source = "segmenter"

    def __init__(self, object_set: str = "A", thresholds: Thresholds | None = None, iterations: int = 10,
                 trim: float = 0.8, upright: bool = True):
        S.object_parts(object_set)   # checks the name; the shapes are built (once, cached) at the first predict
        self.object_set = object_set
        self.thresholds = thresholds or Thresholds()
        self.iterations, self.trim, self.upright = int(iterations), float(trim), bool(upright)

    def fit(self, train: list) -> None:
        return None

    def predict(self, fitted, test: list, mode: str = "filter") -> pd.DataFrame:
        check_mode(mode)
        shapes = simkitchen_shapes(self.object_set)
        out = []
        for v in test:
            check_columns(v.metrics, ("sequence", "frame", "t", "subject", "object"), f"{v.name}: metrics")
            out.append(video_labels(v.metrics, v.points, shapes, self.thresholds, self.iterations, self.trim,
                                    self.upright))
        return pd.concat(out, ignore_index=True)
