"""Perception on held-out SimKitchen videos: mask IoU per class, and perceived vs exact metrics (issue #6).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python -m experiments.perception_eval [--videos 3] [--every 1]
        [--data-a data/simkitchen_A] [--data-b data/simkitchen_B] [--model MODEL.onnx] [--json out.json]

Held-out data: the default SimKitchen data sets (seed 0, sets A and B; the default model trains on other seeds);
each is generated when its folder is missing (`qsrk simulate --seed 0 --object-set A|B`). For the first
--videos videos of each set:
- IoU per class of the segmenter (the pipeline's detections, after its score and area thresholds, per class)
  against masks/*.png, accumulated over all frames (intersection / union of pixel counts);
- the metrics of `perceive` with the segmenter and with the true masks against the exact metrics of the solids
  (tracks.parquet): per metric, median and 90th percentile of |perceived - exact| over the rows where both exist,
  and the share of rows where the exact metric exists but the perceived one is missing. The true-mask row
  separates depth / cloud error (surfaces seen from one side, depth noise) from segmentation error.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd

from perception.pairs import pair_set
from perception.perceive import perceive
from perception.segmenter import Segmenter, default_model_path
from perception.video import VideoFolder, read_image

METRICS = ("m1", "m2", "m3", "m4", "m5")
TARGET_CLASSES = ("refrigerator", "dining_table", "bottle", "bowl", "apple", "cracker", "human", "hand")


class IoUSegmenter:
    """A Segmenter that also accumulates per-class IoU against the frame's masks/ PNG (found from the rgb path)."""

    def __init__(self, segmenter: Segmenter, classes=TARGET_CLASSES):
        self.inner = segmenter
        self.card = segmenter.card
        self.model_path = segmenter.model_path
        self.classes = tuple(classes)
        self.inter = dict.fromkeys(self.classes, 0)
        self.union = dict.fromkeys(self.classes, 0)
        self.seconds = 0.0
        self.frames = 0

    def segment(self, rgb, depth_m=None, source="frame"):
        t0 = time.perf_counter()
        dets = self.inner.segment(rgb, depth_m, source=source)
        self.seconds += time.perf_counter() - t0
        self.frames += 1
        rgb_path = Path(source)
        truth = read_image(rgb_path.parent.parent / "masks" / rgb_path.name, -1)
        ids = {n: i for i, n in _names(rgb_path.parent.parent).items()}
        for c in self.classes:
            pred = np.zeros(truth.shape, bool)
            for d in dets:
                if d.class_name == c:
                    pred |= d.mask
            true = truth == ids[c]
            self.inter[c] += int(np.count_nonzero(pred & true))
            self.union[c] += int(np.count_nonzero(pred | true))
        return dets

    def iou(self) -> dict[str, float]:
        return {c: self.inter[c] / self.union[c] if self.union[c] else float("nan") for c in self.classes}


@functools.cache
def _names(video: Path) -> dict[int, str]:
    return VideoFolder(video).instance_names


def metric_errors(perceived: pd.DataFrame, exact: pd.DataFrame) -> dict[str, dict[str, float]]:
    """Per metric: median and p90 of |perceived - exact| where both exist, and the missing share."""
    m = perceived.merge(exact, on=["sequence", "frame", "subject", "object"], suffixes=("", "_exact"))
    out = {}
    for c in METRICS:
        both = m[c].notna() & m[f"{c}_exact"].notna()
        err = (m.loc[both, c] - m.loc[both, f"{c}_exact"]).abs()
        lost = m[f"{c}_exact"].notna() & m[c].isna()
        out[c] = {"median": round(float(err.median()), 4), "p90": round(float(err.quantile(0.9)), 4),
                  "rows": int(both.sum()), "missing_share": round(float(lost.mean()), 4)}
    return out


def ensure_data(folder: Path, object_set: str, videos: int) -> list[Path]:
    names = [folder / f"simkitchen_{object_set}_s0_{i:03d}" for i in range(videos)]
    if not all((n / "tracks.parquet").is_file() for n in names):
        from experiments.simkitchen.dataset import generate_dataset

        generate_dataset(folder, videos=max(videos, 1), seed=0, object_set=object_set)
    return names


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", type=int, default=3, help="held-out videos per object set (default 3)")
    ap.add_argument("--data-a", default="data/simkitchen_A")
    ap.add_argument("--data-b", default="data/simkitchen_B")
    ap.add_argument("--model", help="ONNX segmenter (default: the shipped model)")
    ap.add_argument("--json", help="also write the result here")
    args = ap.parse_args(argv)
    videos = (ensure_data(Path(args.data_a), "A", args.videos) + ensure_data(Path(args.data_b), "B", args.videos))
    exact = pd.concat([pd.read_parquet(v / "tracks.parquet") for v in videos], ignore_index=True)
    pairs = pair_set()
    seg = IoUSegmenter(Segmenter(args.model or default_model_path()))
    t0 = time.perf_counter()
    with_model = perceive(videos, pairs, seg)
    model_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    with_masks = perceive(videos, pairs, None)
    masks_s = time.perf_counter() - t0
    iou = seg.iou()
    result = {
        "videos": [v.name for v in videos], "frames": seg.frames,
        "iou": {c: round(v, 4) for c, v in iou.items()}, "mean_iou": round(float(np.nanmean(list(iou.values()))), 4),
        "errors_model": metric_errors(with_model, exact), "errors_true_masks": metric_errors(with_masks, exact),
        "seconds": {"perceive_model": round(model_s, 1), "segmentation": round(seg.seconds, 1),
                    "perceive_true_masks": round(masks_s, 1)},
        "model": str(seg.model_path),
    }
    print("| class | " + " | ".join(TARGET_CLASSES) + " | mean |")
    print("|---" * (len(TARGET_CLASSES) + 2) + "|")
    print("| IoU | " + " | ".join(f"{iou[c]:.3f}" for c in TARGET_CLASSES) + f" | {result['mean_iou']:.3f} |")
    print()
    print("| masks | " + " | ".join(f"{c} median / p90 / missing" for c in METRICS) + " |")
    print("|---" * (len(METRICS) + 1) + "|")
    for label, key in (("default model", "errors_model"), ("true masks", "errors_true_masks")):
        e = result[key]
        print(f"| {label} | " + " | ".join(f"{e[c]['median']:.3f} / {e[c]['p90']:.3f} / "
                                           f"{100 * e[c]['missing_share']:.1f} %" for c in METRICS) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
