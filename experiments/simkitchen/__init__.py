"""SimKitchen: synthetic RGB-D videos of the paper's kitchen scenario with exact ground truth.

Modules: geometry (exact distances / containment), scene (camera, layout, object sets), motion (minimum-jerk
channels), activities (the random activity script), render (ray casting, shading, sensor), prims / frames (what
is drawn per frame), groundtruth (the 20 pairs' metrics and labels), dataset (writing), cli, picture, stats.
"""

from .dataset import generate_dataset, generate_video, simulate_video
from .groundtruth import PAIRS, TRACKED

__all__ = ["PAIRS", "TRACKED", "generate_dataset", "generate_video", "simulate_video"]
