"""One identity per declared object across frames, from per-frame detections (class, score, mask).

The objects are declared up front (name -> class, from the pairs), so nothing new is ever created: a detection
either continues one of them or is ignored, and an object without a detection in a frame is simply unseen
there (its pairs get NaN metrics). Continuity: a detection continues an object when its mask overlaps the
object's last mask (IoU >= min_iou) or its mask centre moved less than max_jump (a fraction of the image
diagonal) since the object was last seen. Objects of the same class are matched to detections by the Hungarian
method on cost 1 - IoU (ties broken by centre distance); an object that was never seen, or unseen for more than
max_missed frames, takes the best remaining detection of its class, and so does the only object of a class
whatever its history (the declared scene has one object of that class, so a detection of the class is it). With merge_fragments, further detections of
the same class that touch the chosen one (dilated by merge_px) or that overlap the object's last mask join it: an
object split in two by an occluding arm stays one object.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Protocol

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment


class DetectionLike(Protocol):
    class_name: str
    score: float
    mask: np.ndarray


class TrackerOptions(NamedTuple):
    min_iou: float = 0.05
    max_jump: float = 0.15
    max_missed: int = 8
    merge_fragments: bool = True
    merge_px: int = 6


@dataclass
class _Track:
    name: str
    cls: str
    mask: np.ndarray | None = None
    centre: np.ndarray | None = None
    missed: int = 0

    def recent(self, max_missed: int) -> bool:
        return self.mask is not None and self.missed <= max_missed


def _centre(mask: np.ndarray) -> np.ndarray:
    """Pixel centre (x, y) of a bool mask [H, W] (NaN when empty), from its bounding box's moments."""
    x, y, w, h = cv2.boundingRect(mask.view(np.uint8))
    if w == 0:
        return np.array([np.nan, np.nan])
    m = cv2.moments(mask[y:y + h, x:x + w].view(np.uint8), binaryImage=True)
    return np.array([x + m["m10"] / m["m00"], y + m["m01"] / m["m00"]])


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    inter = np.count_nonzero(a & b)
    if inter == 0:
        return 0.0
    return inter / float(np.count_nonzero(a | b))


class Tracker:
    """Assigns each frame's detections to the declared objects. Call `update` once per frame, in order."""

    def __init__(self, objects: dict[str, str], options: TrackerOptions | None = None):
        self.options = options or TrackerOptions()
        self.tracks = [_Track(name, cls) for name, cls in objects.items()]

    def update(self, detections: list[DetectionLike]) -> dict[str, np.ndarray | None]:
        """Masks (bool [H, W]) per object name for this frame; None = not seen."""
        opt = self.options
        out: dict[str, np.ndarray | None] = {t.name: None for t in self.tracks}
        by_class: dict[str, list[DetectionLike]] = {}
        for d in sorted(detections, key=lambda d: -d.score):
            by_class.setdefault(d.class_name, []).append(d)
        for cls, dets in by_class.items():
            tracks = [t for t in self.tracks if t.cls == cls]
            if not tracks:
                continue
            diag = float(np.hypot(*dets[0].mask.shape))
            centres = [_centre(d.mask) for d in dets]
            taken: set[int] = set()
            chosen: dict[int, int] = {}   # track index -> detection index
            recent = [i for i, t in enumerate(tracks) if t.recent(opt.max_missed)]
            if recent:
                cost = np.full((len(recent), len(dets)), 1e6)
                for r, i in enumerate(recent):
                    t = tracks[i]
                    for j, d in enumerate(dets):
                        iou = _iou(t.mask, d.mask)
                        jump = np.linalg.norm(centres[j] - t.centre) / diag
                        if iou >= opt.min_iou or jump <= opt.max_jump:
                            cost[r, j] = 1.0 - iou + 1e-3 * jump
                rows, cols = linear_sum_assignment(cost)
                for r, j in zip(rows, cols, strict=True):
                    if cost[r, j] < 1e6:
                        chosen[recent[r]] = int(j)
                        taken.add(int(j))
            for i, t in enumerate(tracks):   # never seen or lost: the best remaining detection of the class
                if i in chosen or (t.recent(opt.max_missed) and len(tracks) > 1):
                    continue  # (the only object of its class takes any detection of the class)
                free = [j for j in range(len(dets)) if j not in taken]
                if free:
                    chosen[i] = free[0]
                    taken.add(free[0])
            for i, j in chosen.items():
                mask = dets[j].mask.copy()
                if opt.merge_fragments:
                    grown = cv2.dilate(mask.view(np.uint8), np.ones((2 * opt.merge_px + 1,) * 2, np.uint8)).view(bool)
                    last = tracks[i].mask
                    for k, d in enumerate(dets):
                        if k in taken:
                            continue
                        if (grown & d.mask).any() or (last is not None and (last & d.mask).any()):
                            mask |= d.mask
                            taken.add(k)
                out[tracks[i].name] = mask
        for t in self.tracks:
            m = out[t.name]
            if m is None:
                t.missed += 1
            else:
                t.mask, t.centre, t.missed = m, _centre(m), 0
        return out
