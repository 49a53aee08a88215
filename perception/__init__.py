"""RGB-D frames -> instance masks (ONNX segmenter, or masks from elsewhere) -> 3-D point clouds -> metric tracks.

See docs/perception.md. The public names are imported from their modules on first use
(qsr_kinematics/lazy.py): `import perception` (and registering `qsrk perceive` / `qsrk overlay`) does not pay
for OpenCV, onnxruntime, SciPy or pandas.
"""

from qsr_kinematics.lazy import lazy_exports

# module -> the public names it defines
_EXPORTS = {
    ".boxes": ("box_coverage", "box_tracks", "check_boxes", "join_labels", "lift_centre", "read_box_labels",
               "read_boxes", "rectangle_gap"),
    ".camera": ("CameraModel", "camera_from_dict", "stitch"),
    ".clouds": ("CloudOptions", "frame_clouds", "object_cloud"),
    ".decoders": ("Detection",),
    ".metrics": ("CloudIndex", "RateOptions", "pair_rates", "savgol_velocity"),
    ".model_card": ("ModelCard", "card_from_dict", "load_card", "preprocess"),
    ".occlusion": ("CarryOptions", "carry_backward", "carry_step", "initial_carry_state", "steps_since_seen",
                   "visibility"),
    ".pairs": ("PAPER_PAIRS", "PairSet", "load_pairs", "pair_set"),
    ".parallel": ("map_videos",),
    ".perceive": ("PerceptionOptions", "detections_from_ids", "metric_tracks", "perceive", "perceive_video",
                  "tracked_frames"),
    ".segmenter": ("Segmenter", "default_model_path", "load_default"),
    ".tracking": ("Tracker", "TrackerOptions"),
    ".video": ("VideoFolder",),
}

__all__ = [
    "CameraModel", "CarryOptions", "CloudIndex", "CloudOptions", "Detection", "ModelCard", "PAPER_PAIRS", "PairSet",
    "PerceptionOptions", "RateOptions", "Segmenter", "Tracker", "TrackerOptions", "VideoFolder", "box_coverage",
    "box_tracks", "camera_from_dict", "card_from_dict", "carry_backward", "carry_step", "check_boxes", "default_model_path",
    "detections_from_ids", "frame_clouds", "initial_carry_state", "join_labels", "lift_centre", "load_card",
    "load_default", "load_pairs", "map_videos", "metric_tracks", "object_cloud", "pair_rates", "pair_set", "perceive", "perceive_video",
    "preprocess", "read_box_labels", "read_boxes", "rectangle_gap", "savgol_velocity", "steps_since_seen", "stitch",
    "tracked_frames", "visibility",
]

__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)
