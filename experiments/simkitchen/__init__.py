"""SimKitchen: synthetic RGB-D videos of the paper's kitchen scenario with exact ground truth.

Modules: geometry (exact distances / containment), scene (camera, layout, object sets), motion (minimum-jerk
channels), activities (the random activity script), render (ray casting, shading, sensor), prims / frames (what
is drawn per frame), groundtruth (the 20 pairs' metrics and labels), dataset (writing), cli, picture, stats.
The public names are imported on first use (qsr_kinematics/lazy.py), so registering `qsrk simulate` is cheap.
"""

from qsr_kinematics.lazy import lazy_exports

__all__ = ["PAIRS", "TRACKED", "generate_dataset", "generate_video", "simulate_video"]

__getattr__, __dir__ = lazy_exports(globals(), {".dataset": ("generate_dataset", "generate_video", "simulate_video"),
                                                ".groundtruth": ("PAIRS", "TRACKED")})
