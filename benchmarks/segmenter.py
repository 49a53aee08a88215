"""Segmenter speed on a 640 x 480 image: the decoders alone, a floor, and the shipped model end to end.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/segmenter.py [--runs 25] [--threads 1]

Each figure is the median of --runs calls in this process, as wall time (ms) and as the process's CPU time
(`time.process_time`, ms; on a loaded machine the wall time includes waiting for a core). OpenCV runs on one
thread and onnxruntime on --threads. Inputs:
- class_logits_decode: decoders.decode_class_logits of synthetic logits [1, 10, 240, 320] (background and 9
  classes, 8 objects as rectangles, noise), card input 640 x 480;
- class_logits_floor: the same logits, only cv2.resize of the 10 channels to 640 x 480 and argmax (no softmax,
  no components), the least any decode of them can cost;
- simkitchen_decode: the shipped model's logits of a rendered SimKitchen frame (9 classes, 120 x 160), decoded;
- segment: the shipped model's whole Segmenter.segment on that RGB-D frame; onnxruntime: its session.run alone;
- yolo_seg_decode: decoders.decode_yolo_seg of synthetic outputs, 8400 candidates (300 above the threshold
  around 10 objects), 32 prototypes of 160 x 160, letterboxed 640 x 640 input.
The last line is one JSON object (with the load average, since the figures depend on it).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# Run as a script, this file's folder comes first on sys.path and its name would hide the `perception` package.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))


def timed(fn, runs: int) -> tuple[float, float]:
    """(median wall ms, median CPU ms) of fn() over `runs` calls after one warm-up call."""
    fn()
    wall, cpu = [], []
    for _ in range(runs):
        w, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return 1e3 * statistics.median(wall), 1e3 * statistics.median(cpu)


def class_logits_input(rng):
    """(logits [1, 10, 240, 320], card, resized) with 8 rectangular objects of classes 1..8 on background."""
    from perception.model_card import card_from_dict, preprocess

    classes = ["background"] + [f"c{i}" for i in range(1, 10)]
    card = card_from_dict({"convention": "class_logits", "input": {"width": 640, "height": 480},
                           "classes": classes, "background": "background"})
    logits = rng.normal(0.0, 0.3, size=(1, 10, 240, 320)).astype(np.float32)
    logits[0, 0] += 2.0
    for c in range(1, 9):
        r, k = rng.integers(0, 200), rng.integers(0, 270)
        logits[0, c, r:r + rng.integers(15, 40), k:k + rng.integers(15, 50)] += 5.0
    _, resized = preprocess(card, np.zeros((480, 640, 3), np.uint8))
    return logits, card, resized


def yolo_input(rng):
    """({"output0", "output1"}, card, resized): 8400 candidates, 300 of them around 10 objects."""
    from perception.model_card import card_from_dict, preprocess

    nc, nm, n = 10, 32, 8400
    card = card_from_dict({"convention": "yolo_seg", "input": {"width": 640, "height": 640},
                           "classes": [f"c{i}" for i in range(nc)], "score_threshold": 0.25})
    out = np.zeros((n, 4 + nc + nm), np.float32)
    out[:, :4] = rng.uniform([0, 0, 10, 10], [640, 640, 80, 80], size=(n, 4))
    out[:, 4:4 + nc] = rng.uniform(0.0, 0.1, size=(n, nc))
    out[:, 4 + nc:] = rng.normal(size=(n, nm))
    centres = rng.uniform([80, 160, 40, 40], [560, 480, 120, 120], size=(10, 4))  # 10 objects, 30 boxes each
    for i, box in enumerate(centres):
        rows = slice(30 * i, 30 * i + 30)
        out[rows, :4] = box + rng.normal(0, 4, size=(30, 4))
        out[rows, 4 + i] = rng.uniform(0.3, 0.95, size=30)
    protos = rng.normal(size=(1, nm, 160, 160)).astype(np.float32)
    _, resized = preprocess(card, np.zeros((480, 640, 3), np.uint8))
    return {"output0": out.T[None].copy(), "output1": protos}, card, resized


def simkitchen_frame():
    """One rendered 640 x 480 RGB-D frame (seed 0, video 0, set A, t = 4 s)."""
    from experiments.simkitchen.dataset import generate_video
    from perception.video import VideoFolder

    tmp = tempfile.mkdtemp(prefix="qsrk_bench_seg_")
    out = generate_video(tmp, 0, seed=0, object_set="A", fps=0.25, duration=8.0)
    return VideoFolder(os.path.join(tmp, out["name"])).frame(1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=25)
    ap.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
    args = ap.parse_args()
    import cv2

    from perception.decoders import class_maps, decode_class_logits, decode_yolo_seg
    from perception.model_card import preprocess
    from perception.segmenter import load_default

    cv2.setNumThreads(1)
    rng = np.random.default_rng(0)
    res = {"runs": args.runs, "onnxruntime_threads": args.threads, "cpu_count": os.cpu_count(),
           "load_average_1min": round(os.getloadavg()[0], 2)}

    def record(name, fn):
        res[f"{name}_ms"], res[f"{name}_cpu_ms"] = (round(x, 2) for x in timed(fn, args.runs))

    logits, card, resized = class_logits_input(rng)
    res["class_logits_detections"] = len(decode_class_logits({"logits": logits}, card, resized))
    record("class_logits_decode", lambda: decode_class_logits({"logits": logits}, card, resized))
    record("class_logits_floor", lambda: np.argmax(np.stack([cv2.resize(c, (640, 480)) for c in logits[0]]), 0))
    outputs, ycard, yresized = yolo_input(rng)
    res["yolo_seg_detections"] = len(decode_yolo_seg(outputs, ycard, yresized))
    record("yolo_seg_decode", lambda: decode_yolo_seg(outputs, ycard, yresized))

    seg = load_default(threads=args.threads)
    rgb, depth = simkitchen_frame()
    sk_logits = seg.raw(rgb, depth)["logits"]
    x, sk_resized = preprocess(seg.card, rgb, depth)
    res["simkitchen_logits_shape"] = list(sk_logits.shape)
    res["simkitchen_detections"] = len(seg.segment(rgb, depth))
    record("simkitchen_decode", lambda: decode_class_logits({"logits": sk_logits}, seg.card, sk_resized))
    record("simkitchen_class_maps", lambda: class_maps(sk_logits[0], sk_resized, (320, 240)))
    record("onnxruntime", lambda: seg.session.run(None, {seg.input_name: x}))
    record("segment", lambda: seg.segment(rgb, depth))
    for name in ("class_logits_decode", "class_logits_floor", "yolo_seg_decode", "simkitchen_decode", "onnxruntime",
                 "segment"):
        print(f"{name:20s} {res[f'{name}_ms']:8.2f} ms wall {res[f'{name}_cpu_ms']:8.2f} ms CPU")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
