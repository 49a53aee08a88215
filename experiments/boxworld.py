"""BoxWorld: per-frame 2-D boxes of a hand reaching into a cup, with exact labels, for the real-data workflow.

A stand-in for a box-annotated HAR data set (docs/real-data.md), in pixels at 10 frames/s. Each sequence has a
static cup and plate and a hand that moves between them on random waypoints (approach, touch, reach into the
cup and hold, withdraw). Labels come from the noise-free boxes, for the ordered pairs (hand, cup) and (hand,
plate), in a vocabulary that is not the paper's:
    rcc  DC (the boxes do not overlap), PO (they overlap), PP (>= 90 % of the hand's box inside the other's)
    qtc  one symbol: the sign of the centre-distance rate, "0" within +-20 px/s
The written boxes carry detector noise (corners + N(0, noise^2) px) and dropped detections (the hand missing in
`dropout` of the frames), so a rule applied to them errs where a temporal model need not.

    python -m experiments.boxworld --out DIR [--sequences 12] [--frames 150] [--noise 3] [--dropout 0.05]
        [--seed 0]       -> DIR/boxes.csv, DIR/labels.csv, DIR/pairs.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

FPS = 10.0
DEAD_ZONE = 20.0  # px/s
SIZES = {"hand": (50.0, 50.0), "cup": (70.0, 90.0), "plate": (120.0, 40.0)}


def _boxes_at(centre: np.ndarray, size: tuple[float, float]) -> np.ndarray:
    """centres [T, 2] -> boxes [T, 4] (x1, y1, x2, y2)."""
    w, h = size
    return np.concatenate([centre - [w / 2, h / 2], centre + [w / 2, h / 2]], axis=-1)


def _hand_path(rng, frames: int, cup: np.ndarray, plate: np.ndarray) -> np.ndarray:
    """[frames, 2]: a piecewise-linear walk between rest points, the cup's inside and the plate."""
    rest = rng.uniform([40, 40], [600, 440], size=(8, 2))
    points, t = [rest[0]], [0.0]
    while t[-1] < frames:
        goal = [cup + rng.normal(0, 3, 2), plate + [rng.uniform(-30, 30), -30], rest[rng.integers(8)]][
            rng.integers(3)]
        speed = rng.uniform(60, 160)  # px/s
        travel = np.linalg.norm(goal - points[-1]) / speed * FPS
        points += [goal, goal]
        t += [t[-1] + max(travel, 1.0), t[-1] + max(travel, 1.0) + rng.integers(5, 25)]
    k = np.arange(frames)
    return np.stack([np.interp(k, t, [p[0] for p in points]), np.interp(k, t, [p[1] for p in points])], -1)


def _relations(hand: np.ndarray, other: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact labels of the pair (hand, other) from noise-free boxes [T, 4]: rcc [T], qtc [T] (object arrays)."""
    ix = np.clip(np.minimum(hand[:, 2], other[:, 2]) - np.maximum(hand[:, 0], other[:, 0]), 0, None)
    iy = np.clip(np.minimum(hand[:, 3], other[:, 3]) - np.maximum(hand[:, 1], other[:, 1]), 0, None)
    covered = ix * iy / ((hand[:, 2] - hand[:, 0]) * (hand[:, 3] - hand[:, 1]))
    rcc = np.where(covered >= 0.9, "PP", np.where(covered > 0, "PO", "DC")).astype(object)
    centre = lambda b: 0.5 * (b[:, :2] + b[:, 2:])  # noqa: E731
    dist = np.linalg.norm(centre(hand) - centre(other), axis=-1)
    rate = np.diff(dist, prepend=np.nan) * FPS
    qtc = np.where(rate > DEAD_ZONE, "+", np.where(rate < -DEAD_ZONE, "-", "0")).astype(object)
    qtc[0] = ""  # no rate at the first frame
    return rcc, qtc


def generate(sequences: int = 12, frames: int = 150, noise: float = 3.0, dropout: float = 0.05, seed: int = 0):
    """(boxes, labels) DataFrames (see the module docstring)."""
    rng = np.random.default_rng(seed)
    boxes, labels = [], []
    for s in range(sequences):
        name = f"bw{s:03d}"
        cup = rng.uniform([150, 150], [490, 330])
        plate = np.clip(cup + rng.choice([-1, 1], 2) * rng.uniform(120, 200, 2), 60, 580)
        hand_c = _hand_path(rng, frames, cup, plate)
        true = {"hand": _boxes_at(hand_c, SIZES["hand"]),
                "cup": _boxes_at(np.broadcast_to(cup, (frames, 2)), SIZES["cup"]),
                "plate": _boxes_at(np.broadcast_to(plate, (frames, 2)), SIZES["plate"])}
        k = np.arange(frames)
        for obj, b in true.items():
            seen = np.ones(frames, bool) if obj != "hand" else rng.random(frames) >= dropout
            noisy = b + rng.normal(0, noise, b.shape)
            noisy[:, 2:] = np.maximum(noisy[:, 2:], noisy[:, :2] + 1.0)
            boxes.append(pd.DataFrame({"sequence": name, "frame": k[seen], "t": k[seen] / FPS, "object": obj,
                                       "x1": noisy[seen, 0], "y1": noisy[seen, 1], "x2": noisy[seen, 2],
                                       "y2": noisy[seen, 3]}))
        for other in ("cup", "plate"):
            rcc, qtc = _relations(true["hand"], true[other])
            labels.append(pd.DataFrame({"sequence": name, "frame": k, "subject": "hand", "object": other,
                                        "rcc": rcc, "qtc": qtc}))
    boxes = pd.concat(boxes).sort_values(["sequence", "frame", "object"], kind="stable").reset_index(drop=True)
    return boxes.round(2), pd.concat(labels).reset_index(drop=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="experiments.boxworld", description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="folder to write boxes.csv, labels.csv, pairs.json (created)")
    ap.add_argument("--sequences", type=int, default=12)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--noise", type=float, default=3.0, help="px, standard deviation of each box corner")
    ap.add_argument("--dropout", type=float, default=0.05, help="share of frames without a hand box")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    boxes, labels = generate(args.sequences, args.frames, args.noise, args.dropout, args.seed)
    boxes.to_csv(out / "boxes.csv", index=False)
    labels.to_csv(out / "labels.csv", index=False)
    (out / "pairs.json").write_text('{"pairs": [["hand", "cup"], ["hand", "plate"]]}\n')
    print(f"{args.sequences} sequences x {args.frames} frames: {len(boxes)} boxes -> {out}/boxes.csv, "
          f"{len(labels)} labelled pair-frames -> {out}/labels.csv, pairs -> {out}/pairs.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
