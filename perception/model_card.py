"""The model card: a small JSON file beside an .onnx segmenter saying how to feed it and how to read it.

Example (the default model's card, ``perception/models/simkitchen_seg.json``)::

    {
      "name": "simkitchen-seg",
      "convention": "class_logits",          # or "yolo_seg" (YOLOv8/YOLO11-seg), "maskrcnn" (torchvision)
      "input": {"name": "image", "width": 320, "height": 240, "layout": "NCHW",
                "channels": ["r", "g", "b", "depth"],      # depth in metres, 0 = no reading
                "mean": [0.5, 0.5, 0.5, 2.0], "std": [0.25, 0.25, 0.25, 1.0],
                "resize": "stretch"},                       # or "letterbox" (YOLO)
      "classes": ["background", "refrigerator", ...],      # output channel (or label) order
      "background": "background",                          # the non-object class, or null
      "score_threshold": 0.5, "mask_threshold": 0.5, "min_area": 30, "nms_iou": 0.5,
      "instances": "components"                            # class_logits: one instance per connected component
    }

Preprocessing (``preprocess``) is the one definition shared by the runtime and the training script: colour is
scaled to [0, 1] (value / 255), depth stays in metres; the image is resized to (width, height) - area
interpolation for colour, nearest for depth - or letterboxed (aspect kept, padded with 114 / 255 grey and zero
depth); then each channel is normalised as (x - mean) / std.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from qsr_kinematics.errors import QSRKError

CONVENTIONS = ("class_logits", "yolo_seg", "maskrcnn")
CHANNELS = ("r", "g", "b", "depth")
LAYOUTS = ("NCHW", "CHW")
RESIZES = ("stretch", "letterbox")
INSTANCE_MODES = ("components", "one_per_class")
LETTERBOX_PAD = 114.0 / 255.0


@dataclass(frozen=True)
class InputSpec:
    """How the network's image tensor is made: size, layout, channel order and normalisation."""

    width: int
    height: int
    channels: tuple[str, ...] = ("r", "g", "b")
    mean: tuple[float, ...] = (0.0, 0.0, 0.0)
    std: tuple[float, ...] = (1.0, 1.0, 1.0)
    layout: str = "NCHW"
    resize: str = "stretch"
    name: str | None = None  # the ONNX input's name; None = the model's first input

    @property
    def uses_depth(self) -> bool:
        return "depth" in self.channels


@dataclass(frozen=True)
class ModelCard:
    """What a segmenter's card says (see the module docstring); `source` names the file for error messages."""

    convention: str
    input: InputSpec
    classes: tuple[str, ...]
    background: str | None = None
    score_threshold: float = 0.5
    mask_threshold: float = 0.5
    min_area: int = 30
    nms_iou: float = 0.5
    instances: str = "components"
    name: str = "segmenter"
    source: str = field(default="<card>", compare=False)

    @property
    def object_classes(self) -> tuple[str, ...]:
        return tuple(c for c in self.classes if c != self.background)

    def to_dict(self) -> dict:
        inp = self.input
        return {
            "name": self.name, "convention": self.convention,
            "input": {"name": inp.name, "width": inp.width, "height": inp.height, "layout": inp.layout,
                      "channels": list(inp.channels), "mean": list(inp.mean), "std": list(inp.std),
                      "resize": inp.resize},
            "classes": list(self.classes), "background": self.background,
            "score_threshold": self.score_threshold, "mask_threshold": self.mask_threshold,
            "min_area": self.min_area, "nms_iou": self.nms_iou, "instances": self.instances,
        }


def _fail(source: str, field_name: str, expected: str, actual) -> QSRKError:
    return QSRKError(f"{source}: {field_name}: expected {expected}, got {actual!r}")


def _number(src, name, value, lo=-math.inf, hi=math.inf) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (lo <= value <= hi):
        raise _fail(src, name, f"a number in [{lo}, {hi}]", value)
    return float(value)


def _integer(src, name, value, lo, hi) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not (lo <= value <= hi):
        raise _fail(src, name, f"an integer in [{lo}, {hi}]", value)
    return int(value)


def card_from_dict(data: dict, source: str = "<card>") -> ModelCard:
    """Validate a card's JSON object; errors name the file, the field, the expected and the actual value."""
    if not isinstance(data, dict):
        raise _fail(source, "card", "a JSON object", type(data).__name__)
    known = {"name", "convention", "input", "classes", "background", "score_threshold", "mask_threshold",
             "min_area", "nms_iou", "instances", "notes", "training", "metrics"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise _fail(source, "fields", f"only {sorted(known)}", unknown)
    conv = data.get("convention")
    if conv not in CONVENTIONS:
        raise _fail(source, "convention", f"one of {list(CONVENTIONS)}", conv)
    inp = data.get("input")
    if not isinstance(inp, dict):
        raise _fail(source, "input", "an object with width, height, channels, mean, std", inp)
    width = _integer(source, "input.width", inp.get("width"), 8, 8192)
    height = _integer(source, "input.height", inp.get("height"), 8, 8192)
    channels = inp.get("channels", ["r", "g", "b"])
    if (not isinstance(channels, list) or not channels or any(c not in CHANNELS for c in channels)
            or len(set(channels)) != len(channels)):
        raise _fail(source, "input.channels", f"distinct names from {list(CHANNELS)}", channels)
    n = len(channels)
    mean = inp.get("mean", [0.0] * n)
    std = inp.get("std", [1.0] * n)
    for key, vec in (("mean", mean), ("std", std)):
        if not isinstance(vec, list) or len(vec) != n:
            raise _fail(source, f"input.{key}", f"a list of {n} numbers (one per channel)", vec)
    mean = tuple(_number(source, f"input.mean[{i}]", v) for i, v in enumerate(mean))
    std = tuple(_number(source, f"input.std[{i}]", v, 1e-12) for i, v in enumerate(std))
    layout = inp.get("layout", "CHW" if conv == "maskrcnn" else "NCHW")
    if layout not in LAYOUTS:
        raise _fail(source, "input.layout", f"one of {list(LAYOUTS)}", layout)
    resize = inp.get("resize", "letterbox" if conv == "yolo_seg" else "stretch")
    if resize not in RESIZES:
        raise _fail(source, "input.resize", f"one of {list(RESIZES)}", resize)
    name = inp.get("name")
    if name is not None and not isinstance(name, str):
        raise _fail(source, "input.name", "a string or null", name)
    classes = data.get("classes")
    if (not isinstance(classes, list) or not classes or not all(isinstance(c, str) and c for c in classes)
            or len(set(classes)) != len(classes)):
        raise _fail(source, "classes", "a non-empty list of distinct class names", classes)
    background = data.get("background")
    if background is not None and background not in classes:
        raise _fail(source, "background", f"null or one of the classes {classes}", background)
    instances = data.get("instances", "components")
    if instances not in INSTANCE_MODES:
        raise _fail(source, "instances", f"one of {list(INSTANCE_MODES)}", instances)
    return ModelCard(
        convention=conv,
        input=InputSpec(width, height, tuple(channels), mean, std, layout, resize, name),
        classes=tuple(classes), background=background,
        score_threshold=_number(source, "score_threshold", data.get("score_threshold", 0.5), 0.0, 1.0),
        mask_threshold=_number(source, "mask_threshold", data.get("mask_threshold", 0.5), 0.0, 1.0),
        min_area=_integer(source, "min_area", data.get("min_area", 30), 0, 10**9),
        nms_iou=_number(source, "nms_iou", data.get("nms_iou", 0.5), 0.0, 1.0),
        instances=instances, name=str(data.get("name", "segmenter")), source=source,
    )


def load_card(path) -> ModelCard:
    """Read and validate a model card JSON file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise QSRKError(f"{path}: model card not found (expected a JSON file beside the .onnx model)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise QSRKError(f"{path}: cannot read the model card: {err}") from None
    return card_from_dict(data, source=str(path))


def save_card(card: ModelCard, path, extra: dict | None = None) -> None:
    """Write a card (plus optional `extra` fields such as "training" or "metrics")."""
    Path(path).write_text(json.dumps({**card.to_dict(), **(extra or {})}, indent=1) + "\n")


class Resized(NamedTuple):
    """Where the image went in the network's input: scale and offset of the (possibly letterboxed) image.

    Input pixel (x, y) = (scale_x * u + pad_x, scale_y * v + pad_y) for image pixel (u, v)."""

    scale_x: float
    scale_y: float
    pad_x: float
    pad_y: float
    image_width: int
    image_height: int

    def to_image_boxes(self, boxes: np.ndarray) -> np.ndarray:
        """Boxes [N, 4] (x0, y0, x1, y1) in input pixels -> image pixels, clipped to the image."""
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4).copy()
        b[:, [0, 2]] = (b[:, [0, 2]] - self.pad_x) / self.scale_x
        b[:, [1, 3]] = (b[:, [1, 3]] - self.pad_y) / self.scale_y
        b[:, [0, 2]] = b[:, [0, 2]].clip(0, self.image_width)
        b[:, [1, 3]] = b[:, [1, 3]].clip(0, self.image_height)
        return b


def check_frame(rgb: np.ndarray, depth_m: np.ndarray | None, source: str = "frame") -> None:
    """RGB must be [H, W, 3] uint8; depth (metres) [H, W] of the same size."""
    if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        desc = (rgb.shape, rgb.dtype) if isinstance(rgb, np.ndarray) else type(rgb).__name__
        raise QSRKError(f"{source}: rgb: expected a uint8 array [H, W, 3], got {desc}")
    if depth_m is not None:
        if not isinstance(depth_m, np.ndarray) or depth_m.ndim != 2:
            desc = depth_m.shape if isinstance(depth_m, np.ndarray) else type(depth_m).__name__
            raise QSRKError(f"{source}: depth: expected an array [H, W] in metres, got {desc}")
        if depth_m.shape != rgb.shape[:2]:
            raise QSRKError(f"{source}: depth and RGB sizes differ: depth {depth_m.shape[1]} x "
                            f"{depth_m.shape[0]}, RGB {rgb.shape[1]} x {rgb.shape[0]} (width x height)")


def preprocess(card: ModelCard, rgb: np.ndarray, depth_m: np.ndarray | None = None,
               source: str = "frame") -> tuple[np.ndarray, Resized]:
    """The network input for one frame: float32 [1, C, h, w] (NCHW) or [C, h, w] (CHW), and where the image went.

    rgb: uint8 [H, W, 3] in RGB order; depth_m: float [H, W] metres (0 = no reading), needed when the card's
    channels include "depth"."""
    check_frame(rgb, depth_m, source)
    spec = card.input
    if spec.uses_depth and depth_m is None:
        raise QSRKError(f"{source}: the model {card.name!r} ({card.source}) needs a depth image, got none")
    H, W = rgb.shape[:2]
    if spec.resize == "stretch":
        sx, sy, px, py = spec.width / W, spec.height / H, 0.0, 0.0
        new_w, new_h = spec.width, spec.height
    else:
        s = min(spec.width / W, spec.height / H)
        new_w, new_h = max(1, int(round(W * s))), max(1, int(round(H * s)))
        sx = sy = s
        px, py = (spec.width - new_w) / 2.0, (spec.height - new_h) / 2.0
    colour = rgb if (new_w, new_h) == (W, H) else cv2.resize(rgb, (new_w, new_h), interpolation=cv2.INTER_AREA)
    planes = {}
    colour = colour.astype(np.float32) * np.float32(1.0 / 255.0)
    for i, c in enumerate("rgb"):
        planes[c] = colour[:, :, i]
    if spec.uses_depth:
        d = np.nan_to_num(np.asarray(depth_m, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        planes["depth"] = d if (new_w, new_h) == (W, H) else cv2.resize(d, (new_w, new_h),
                                                                          interpolation=cv2.INTER_NEAREST)
    x = np.empty((len(spec.channels), spec.height, spec.width), np.float32)
    x0, y0 = int(round(px)), int(round(py))
    for k, c in enumerate(spec.channels):
        if spec.resize == "letterbox":
            x[k] = 0.0 if c == "depth" else LETTERBOX_PAD
            x[k, y0:y0 + new_h, x0:x0 + new_w] = planes[c]
        else:
            x[k] = planes[c]
        x[k] -= np.float32(spec.mean[k])
        x[k] *= np.float32(1.0 / spec.std[k])
    if spec.layout == "NCHW":
        x = x[None]
    return x, Resized(sx, sy, float(x0), float(y0), W, H)
