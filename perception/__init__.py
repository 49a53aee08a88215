"""RGB-D frames -> instance masks (ONNX segmenter, or masks from elsewhere) -> 3-D point clouds -> metric tracks.

See docs/perception.md. The segmenter (and onnxruntime) is imported on first use of its names.
"""

from .camera import CameraModel, camera_from_dict, stitch
from .clouds import CloudOptions, frame_clouds, object_cloud
from .metrics import CloudIndex, RateOptions, pair_rates, savgol_velocity
from .model_card import ModelCard, card_from_dict, load_card, preprocess
from .pairs import PAPER_PAIRS, PairSet, load_pairs, pair_set
from .perceive import PerceptionOptions, detections_from_ids, perceive, perceive_video, tracked_frames
from .tracking import Tracker, TrackerOptions
from .video import VideoFolder

_LAZY = {"Segmenter": "segmenter", "load_default": "segmenter", "default_model_path": "segmenter",
         "Detection": "decoders"}

__all__ = [
    "PAPER_PAIRS", "CameraModel", "CloudIndex", "CloudOptions", "Detection", "ModelCard", "PairSet",
    "PerceptionOptions", "RateOptions", "Segmenter", "Tracker", "TrackerOptions", "VideoFolder", "camera_from_dict",
    "card_from_dict", "default_model_path", "detections_from_ids", "frame_clouds", "load_card", "load_default",
    "load_pairs", "object_cloud", "pair_rates", "pair_set", "perceive", "perceive_video", "preprocess",
    "savgol_velocity", "stitch", "tracked_frames",
]


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'perception' has no attribute {name!r}")
