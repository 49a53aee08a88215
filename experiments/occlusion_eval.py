"""Occlusion carry-forward on perceived SimKitchen videos: what it recovers and what it costs (issue #11, part 4).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python -m experiments.occlusion_eval [--videos 4] [--test-seed 0] [--train-videos 8]
        [--data out/occlusion] [--masks] [--no-dbn] [--calibrate] [--json out.json]

Data (generated when missing, `qsrk simulate`): held-out set-A videos (--test-seed, 640 x 480, 30 s at 4 Hz), the
training videos of the DBN (seed 1, 160 x 120: only their exact metrics are used) and, for --calibrate, 2
calibration videos (seed 2). The shipped segmenter (or, with --masks, the true masks) perceives each held-out
video without carrying, with carry-forward (`PerceptionOptions(carry=CarryOptions())`, causal) and with carrying
both ways (`CarryOptions(backward=True)`, offline: the next seen cloud is carried back too). Reported:
- unseen pair-steps: rows where an object of the pair is not seen (since_seen_subject or since_seen_object != 0),
  their share, the share of them that get metrics with each option, and of them the shares where an object of
  the pair has not been seen yet (nothing to carry forward) and where the hand is unseen;
- |perceived - exact| per metric (median / p90, as experiments/perception_eval.py) on seen rows and on the unseen
  rows that each option gives metrics;
- accuracy (the paper's: per pair, then the mean over pairs; a missing label is wrong) of the thresholds baseline
  (`pipeline.thresholds_predict`) and of the DBN (`qsrnet()` fitted supervised on the training videos' exact
  metrics, filtered online on the perceived tables) on all steps, seen steps and unseen steps, without / with.
--calibrate prints the measurements behind `CarryOptions`' defaults on the calibration videos: perceived centre
speeds of objects at rest and moving (from the exact centroids), perceived min distances of touching solids.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd

from perception.occlusion import CarryOptions
from perception.pairs import pair_set
from perception.perceive import PerceptionOptions, perceive
from qsr_kinematics.pipeline import evaluate, predict, thresholds_predict

METRICS = ("m1", "m2", "m3", "m4", "m5")
KEY = ["sequence", "frame", "subject", "object"]
# the perceptions compared: without carrying, carrying forward (online), carrying both ways (offline)
VARIANTS = (("today", None), ("carry", CarryOptions()), ("carry_both", CarryOptions(backward=True)))


def ensure_videos(folder: Path, seed: int, videos: int, width: int = 640, height: int = 480,
                  progress: bool = True) -> list[Path]:
    """The first `videos` set-A videos of `seed` under folder, generated when missing (progress: the
    generator's progress bar)."""
    names = [folder / f"simkitchen_A_s{seed}_{i:03d}" for i in range(videos)]
    if not all((n / "tracks.parquet").is_file() for n in names):
        from experiments.simkitchen.dataset import generate_dataset

        generate_dataset(folder, videos=videos, seed=seed, object_set="A", width=width, height=height, workers=1,
                         progress=progress)
    return names


def unseen_rows(table: pd.DataFrame) -> np.ndarray:
    """bool [rows]: an object of the pair is not seen in that frame (NaN since_seen = never seen yet)."""
    return ((table["since_seen_subject"] != 0) | (table["since_seen_object"] != 0)).to_numpy()


def errors(perceived: pd.DataFrame, exact: pd.DataFrame, rows: np.ndarray) -> dict[str, dict[str, float]]:
    """Per metric: median and p90 of |perceived - exact| over the given rows where both exist."""
    m = perceived[rows].merge(exact, on=KEY, suffixes=("", "_exact"))
    out = {}
    for c in METRICS:
        both = m[c].notna() & m[f"{c}_exact"].notna()
        err = (m.loc[both, c] - m.loc[both, f"{c}_exact"]).abs()
        out[c] = {"median": round(float(err.median()), 4), "p90": round(float(err.quantile(0.9)), 4),
                  "rows": int(both.sum())}
    return out


def accuracies(pred: pd.DataFrame, truth: pd.DataFrame, unseen: np.ndarray) -> dict[str, dict[str, float]]:
    """The paper's accuracy (per pair, mean over pairs; a missing prediction is wrong) on all, seen, unseen rows."""
    return {part: {c: round(v, 2) for c, v in evaluate(pred, truth[rows]).items()}
            for part, rows in (("all", np.ones(len(truth), bool)), ("seen", ~unseen), ("unseen", unseen))}


def calibrate(videos: list[Path], segmenter) -> dict:
    """Perceived centre speeds (m/s) by exact motion, and perceived min distances (m) of touching solids."""
    from perception.metrics import CloudIndex
    from perception.perceive import camera_views, seen_clouds, tracked_frames

    pairs, options = pair_set(), PerceptionOptions()
    speeds, dists = [], []
    for v in videos:
        views = camera_views(v)
        times = views[0].times
        prev: dict[str, np.ndarray] = {}
        for k, frame in enumerate(tracked_frames(views, pairs.objects, segmenter)):
            clouds = seen_clouds(views, frame, pairs, options)
            index = CloudIndex(clouds)
            for n in pairs.names:
                c = index.centroid(n) if n in clouds else None
                if c is not None and n in prev:
                    speeds.append((v.name, k, n, float(np.linalg.norm(c - prev[n])) / (times[k] - times[k - 1])))
                prev = {**prev, n: c} if c is not None else {m: p for m, p in prev.items() if m != n}
            for s, o in pairs.pairs:
                if s in clouds and o in clouds:
                    dists.append((v.name, k, s, o, index.min_distance(s, o)))
    speeds = pd.DataFrame(speeds, columns=["sequence", "frame", "name", "speed"])
    poses = pd.concat([pd.read_parquet(v / "poses.parquet").assign(sequence=v.name) for v in videos])
    poses = poses.sort_values(["sequence", "name", "frame"])
    step = poses.groupby(["sequence", "name"])[["cx", "cy", "cz"]].diff().to_numpy()
    poses["exact_speed"] = np.linalg.norm(step, axis=1) / 0.25   # 4 Hz; NaN at each first frame
    s = speeds.merge(poses[["sequence", "frame", "name", "exact_speed"]], on=["sequence", "frame", "name"])
    rest, fast = s[s["exact_speed"] <= 0.02], s[s["exact_speed"] > 0.1]
    exact = pd.concat([pd.read_parquet(v / "tracks.parquet").assign(sequence=v.name) for v in videos])
    d = pd.DataFrame(dists, columns=["sequence", "frame", "subject", "object", "d"]).merge(exact, on=KEY)
    touch, apart = d[d["m1"] <= 0], d[d["m1"] > 0.05]
    out = {"frames": int(speeds.groupby("sequence")["frame"].nunique().sum()),
           "speed_at_rest_quantiles_50_90_99": np.round(rest["speed"].quantile([.5, .9, .99]), 3).tolist(),
           "moving_speed": {}, "contact_distance": {},
           "touching_perceived_distance_quantiles_50_90_99": np.round(touch["d"].quantile([.5, .9, .99]), 3).tolist(),
           "hand_touching_distances": np.round(touch.loc[touch["subject"] == "hand", "d"], 3).tolist()}
    for v in (0.05, 0.1, 0.15, 0.2):
        out["moving_speed"][v] = {"at_rest_counted_moving": round(float((rest["speed"] > v).mean()), 4),
                                  "faster_than_0.1_counted_moving": round(float((fast["speed"] > v).mean()), 4)}
    for c in (0.01, 0.02, 0.03, 0.05, 0.08):
        out["contact_distance"][c] = {"touching_found": round(float((touch["d"] <= c).mean()), 4),
                                      "apart_5cm_called_touching": round(float((apart["d"] <= c).mean()), 4)}
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", type=int, default=4, help="held-out set-A videos (default 4)")
    ap.add_argument("--test-seed", type=int, default=0, help="seed of the held-out videos (default 0)")
    ap.add_argument("--train-videos", type=int, default=8, help="DBN training videos (seed 1; default 8)")
    ap.add_argument("--data", default="out/occlusion", help="where the videos are (generated when missing)")
    ap.add_argument("--masks", action="store_true", help="perceive with the true masks, not the segmenter")
    ap.add_argument("--no-dbn", action="store_true", help="skip the DBN rows")
    ap.add_argument("--calibrate", action="store_true", help="only the calibration of CarryOptions' defaults")
    ap.add_argument("--json", help="also write the result here")
    args = ap.parse_args(argv)
    data = Path(args.data)
    segmenter = None
    if not args.masks:
        from perception.segmenter import load_default

        segmenter = load_default()
    if args.calibrate:
        result = calibrate(ensure_videos(data / "calib_A", 2, 2), segmenter)
        print(json.dumps(result, indent=1))
        return result
    videos = ensure_videos(data / f"test_A_s{args.test_seed}", args.test_seed, args.videos)
    exact = pd.concat([pd.read_parquet(v / "tracks.parquet").assign(sequence=v.name) for v in videos],
                      ignore_index=True)
    tables, seconds = {}, {}
    for name, carry in VARIANTS:
        t0 = time.perf_counter()
        tables[name] = perceive(videos, pair_set(), segmenter, PerceptionOptions(carry=carry), progress=False)
        seconds[name] = round(time.perf_counter() - t0, 1)
    today = tables["today"]
    for t in tables.values():
        assert (today[KEY].to_numpy() == t[KEY].to_numpy()).all()
    unseen = unseen_rows(today)
    got = {n: unseen & t["m1"].notna().to_numpy() for n, t in tables.items()}
    # why nothing can be carried forward: an object of the pair not seen yet (nothing to carry), or the hand unseen
    # (it vanishes while moving: behind the body, reaching into the refrigerator)
    not_yet = (today["since_seen_subject"].isna() | today["since_seen_object"].isna()).to_numpy()
    hand = (((today["subject"] == "hand") & (today["since_seen_subject"] != 0))
            | ((today["object"] == "hand") & (today["since_seen_object"] != 0))).to_numpy()
    result = {
        "videos": [v.name for v in videos], "source": "true masks" if args.masks else "shipped segmenter",
        "rows": len(today), "unseen_rows": int(unseen.sum()), "unseen_share": round(float(unseen.mean()), 4),
        "unseen_not_seen_yet": round(float(not_yet[unseen].mean()), 4),
        "unseen_hand": round(float(hand[unseen].mean()), 4),
        **{f"unseen_with_metrics_{n}": round(float(g[unseen].mean()), 4) for n, g in got.items()},
        "errors_seen": errors(today, exact, ~unseen),
        **{f"errors_{n}": errors(tables[n], exact, got[n]) for n, _ in VARIANTS[1:]},
        "seconds": seconds, "carry_options": {n: c._asdict() for n, c in VARIANTS[1:]},
    }
    rows = {f"thresholds, {n}": accuracies(thresholds_predict(t), t, unseen) for n, t in tables.items()}
    if not args.no_dbn:
        from qsr_kinematics.learning import fit
        from qsr_kinematics.spec import qsrnet

        train_videos = ensure_videos(data / "train_A", 1, args.train_videos, 160, 120)
        train = pd.concat([pd.read_parquet(v / "tracks.parquet").assign(sequence=v.name) for v in train_videos],
                          ignore_index=True)
        model = fit(qsrnet(), train)
        result["dbn_train_videos"] = [v.name for v in train_videos]
        for n, t in tables.items():
            rows[f"DBN (qsrnet, filter), {n}"] = accuracies(predict(model, t, "filter"), t, unseen)
    result["accuracy"] = rows
    print(f"{result['source']}, {len(videos)} held-out videos, {len(today)} pair-steps, unseen "
          f"{100 * result['unseen_share']:.1f} %; unseen with metrics: "
          + ", ".join(f"{n} {100 * result[f'unseen_with_metrics_{n}']:.1f} %" for n, _ in VARIANTS) + "; "
          f"of the unseen: an object not seen yet {100 * result['unseen_not_seen_yet']:.1f} %, the hand unseen "
          f"{100 * result['unseen_hand']:.1f} %")
    print("\n| rows | " + " | ".join(f"{c} median / p90" for c in METRICS) + " |\n" + "|---" * 6 + "|")
    for label, key in (("seen", "errors_seen"), *((f"{n}, unseen", f"errors_{n}") for n, _ in VARIANTS[1:])):
        e = result[key]
        print(f"| {label} ({e['m1']['rows']}) | " + " | ".join(f"{e[c]['median']:.3f} / {e[c]['p90']:.3f}"
                                                            for c in METRICS) + " |")
    print("\n| estimator | all: RCC / QTC / QDC | seen | unseen |\n|---|---|---|---|")
    for label, acc in rows.items():
        print(f"| {label} | " + " | ".join(" / ".join(f"{acc[p][c]:.1f}" for c in ("rcc", "qtc", "qdc"))
                                         for p in ("all", "seen", "unseen")) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
