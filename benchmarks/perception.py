"""Frames per second of perception on this machine: segmentation, and masks -> clouds -> metrics of 20 pairs.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/perception.py [--frames 40] [--width 640 --height 480]
        [--model MODEL.onnx] [--video DIR]

Frames come from a SimKitchen video rendered for the run (seed 0, video 0, set A: the default data set's first
video) unless --video names one; they are read into memory first, so disk and PNG decoding are not timed.
- segmentation: `Segmenter.segment` per frame (preprocessing, onnxruntime, decoding into instance masks);
- metrics: the true instance masks -> detections -> tracker -> cleaned point clouds -> m1 of the paper's 20
  pairs and the centroids (`perceive.frame_metrics`), plus the rates m2..m5 of the whole clip.
Targets (issue #6): metrics >= 30 frames/s, segmentation >= 10 frames/s. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# Run as a script, this file's folder comes first on sys.path and its name would hide the `perception` package.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))


def _clip(args):
    from perception.video import VideoFolder

    if args.video:
        return VideoFolder(args.video)
    from experiments.simkitchen.dataset import generate_video

    tmp = tempfile.mkdtemp(prefix="qsrk_bench_")
    duration = args.frames / 4.0
    out = generate_video(tmp, 0, seed=0, object_set="A", fps=4.0, width=args.width, height=args.height,
                         duration=duration)
    return VideoFolder(os.path.join(tmp, out["name"]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--model", help="ONNX segmenter (default: the shipped SimKitchen model)")
    ap.add_argument("--video", help="a video folder to read frames from (default: render one)")
    ap.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    args = ap.parse_args()

    from perception.pairs import pair_set
    from perception.perceive import PerceptionOptions, TrackedFrame, detections_from_ids, frame_metrics
    from perception.segmenter import Segmenter, default_model_path
    from perception.tracking import Tracker
    from qsr_kinematics.calculi import centre_rates

    t0 = time.perf_counter()
    video = _clip(args)
    n = min(args.frames, len(video))
    frames = [video.frame(k) for k in range(n)]
    ids = [video.masks(k) for k in range(n)]
    setup_s = time.perf_counter() - t0
    H, W = frames[0][0].shape[:2]

    seg = Segmenter(args.model or default_model_path(), threads=args.threads)
    for rgb, depth in frames[:3]:
        seg.segment(rgb, depth)                                   # warm-up (session, allocations)
    t0 = time.perf_counter()
    detected = [len(seg.segment(rgb, depth)) for rgb, depth in frames]
    seg_s = time.perf_counter() - t0

    pairs = pair_set()
    options = PerceptionOptions()
    names = video.instance_names
    stage = {"detections": 0.0, "tracking": 0.0, "clouds_and_m1": 0.0}

    def run_metrics():
        tracker = Tracker(pairs.objects, options.tracker)
        centres = {n: np.full((n_frames, 3), np.nan) for n in pairs.names}
        m1 = np.full((n_frames, len(pairs.pairs)), np.nan)
        for k in range(n_frames):
            a = time.perf_counter()
            dets = detections_from_ids(ids[k], names)
            b = time.perf_counter()
            masks = {n: m for n, m in tracker.update(dets).items() if m is not None}
            c = time.perf_counter()
            m1[k], seen = frame_metrics([video], [TrackedFrame(masks, frames[k][1], None)], pairs, options)
            d = time.perf_counter()
            stage["detections"] += b - a
            stage["tracking"] += c - b
            stage["clouds_and_m1"] += d - c
            for name, cen in seen.items():
                centres[name][k] = cen
        return [centre_rates(video.times[:n_frames], centres[s], centres[o]) for s, o in pairs.pairs], m1

    n_frames = min(3, n)
    run_metrics()                                                 # warm-up
    stage = dict.fromkeys(stage, 0.0)
    n_frames = n
    t0 = time.perf_counter()
    _, m1 = run_metrics()
    metrics_s = time.perf_counter() - t0

    result = {
        "frames": n, "width": W, "height": H, "pairs": len(pairs.pairs), "cpu_count": os.cpu_count(),
        "segmentation_fps": round(n / seg_s, 2), "segmentation_ms_per_frame": round(1000 * seg_s / n, 2),
        "segmentation_target_fps": 10, "mean_detections": round(float(np.mean(detected)), 2),
        "metrics_fps": round(n / metrics_s, 2), "metrics_ms_per_frame": round(1000 * metrics_s / n, 2),
        "metrics_target_fps": 30,
        "metrics_stage_ms": {k: round(1000 * v / n, 2) for k, v in stage.items()},
        "m1_missing_share": round(float(np.isnan(m1).mean()), 3),
        "model": str(seg.model_path), "setup_seconds": round(setup_s, 1),
        "openblas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
    }
    print(f"segmentation: {result['segmentation_fps']} frames/s ({result['segmentation_ms_per_frame']} ms), "
          f"target 10; metrics of {len(pairs.pairs)} pairs: {result['metrics_fps']} frames/s "
          f"({result['metrics_ms_per_frame']} ms), target 30; {W} x {H}, {n} frames")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
