"""The main job end to end on generated data.

Part 1: sample labelled sequences from the qsrnet preset, fit the kinematic DBN and the independent-HMM
comparison model, filter held-out sequences online, print accuracies.
Part 2: the paper's kitchen scenario (SimKitchen, exact metrics from the geometry): fit both models on set-A
videos, filter held-out set-A and set-B videos, print accuracies.
Part 3: the whole QSRNet pipeline on RGB-D video, by the paper's Table II protocol (experiments.tables, the
engine of `qsrk experiment table2`): SimKitchen renders (640 x 480) -> the shipped ONNX segmenter -> tracked point
clouds -> perceived m1..m5 (and the boxes / clouds the baselines read) -> QSRNet fitted per fold, filtered
online on the held-out videos, beside the mesh-model, 2-D box, QSRlib, thresholds and hold-last baselines.

    python -m experiments.demo [--train 200] [--test 100] [--steps 120] [--seed 0] [--out out/demo]
                                  [--kitchen-videos 12] [--no-kitchen] [--perceive-videos 6] [--perceive-folds 3]
                                  [--no-perception]
                                  [--no-progress]

Rendering and perceiving show tqdm progress bars on stderr (the results go to stdout).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from qsr_kinematics.learning import fit
from qsr_kinematics.model_io import Model, save_model
from qsr_kinematics.pipeline import evaluate, predict, sample_tracks, thresholds_predict
from qsr_kinematics.sampling import random_params
from qsr_kinematics.spec import independent_hmms, qsrnet
from qsr_kinematics.tracks import write_tracks


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="experiments.demo", description=__doc__.splitlines()[0])
    ap.add_argument("--train", type=int, default=200, help="training sequences (default 200)")
    ap.add_argument("--test", type=int, default=100, help="held-out sequences (default 100)")
    ap.add_argument("--steps", type=int, default=120, help="steps per sequence (default 120 = 30 s at 4 Hz)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/demo", help="folder for the tables and fitted models")
    ap.add_argument("--kitchen-videos", type=int, default=12, help="SimKitchen videos per object set (default 12)")
    ap.add_argument("--no-kitchen", action="store_true", help="skip part 2 (SimKitchen)")
    ap.add_argument("--perceive-videos", type=int, default=6,
                    help="part 3: rendered set-A videos (default 6; k-fold, so each is held out once)")
    ap.add_argument("--perceive-folds", type=int, default=3, help="part 3: folds over videos (default 3)")
    ap.add_argument("--perceive-duration", type=float, default=30.0, help="part 3: seconds per video (default 30)")
    ap.add_argument("--perceive-width", type=int, default=640, help="part 3: image width (default 640)")
    ap.add_argument("--perceive-height", type=int, default=480, help="part 3: image height (default 480)")
    ap.add_argument("--no-perception", action="store_true", help="skip part 3 (perception)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars (on stderr)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    t0 = time.perf_counter()

    def say(msg):
        print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", flush=True)

    truth = Model(qsrnet(), random_params(qsrnet(), seed=args.seed), {"method": "random_params"})
    train = sample_tracks(truth, args.train, args.steps, seed=args.seed + 1)
    test = sample_tracks(truth, args.test, args.steps, seed=args.seed + 2)
    write_tracks(train, out / "train.csv")
    write_tracks(test, out / "test.csv")
    say(f"sampled {args.train} training and {args.test} held-out sequences of {args.steps} steps "
        f"from a random qsrnet model -> {out}/train.csv, test.csv")
    models = {"qsrnet (fitted DBN)": fit(qsrnet(), train), "independent HMMs (fitted)": fit(independent_hmms(), train)}
    for m in models.values():
        save_model(m, out / f"{m.spec.name}.npz")
    say(f"fitted qsrnet and independent HMMs by counting -> {out}/qsrnet.npz, independent.npz")
    rows = {"true model": evaluate(predict(truth, test, "filter"), test)}
    for name, m in models.items():
        rows[name] = evaluate(predict(m, test, "filter"), test)
    rows["thresholds baseline"] = evaluate(thresholds_predict(test), test)
    say("filtered the held-out sequences online (p(z_t | m_1:t), MAP of each marginal)")
    _table("Part 1: sequences sampled from a random qsrnet model", rows)
    if not args.no_kitchen:
        _kitchen(args, out, say)
    if not args.no_perception:
        _perceived(args, out, say)
    say("done")
    return 0


def _table(title, rows):
    print(f"\n{title}\n{'estimator':<30} {'RCC':>8} {'QTC':>8} {'QDC':>8}")
    for name, acc in rows.items():
        print(f"{name:<30} {acc['rcc']:7.2f}% {acc['qtc']:7.2f}% {acc['qdc']:7.2f}%")
    print()


def _kitchen(args, out, say):
    import pandas as pd

    from experiments.simkitchen import generate_dataset

    tables = {}
    for object_set in ("A", "B"):
        summary = generate_dataset(out / f"simkitchen_{object_set}", videos=args.kitchen_videos, seed=args.seed,
                                   object_set=object_set, width=160, height=120,
                                   progress=not args.no_progress)
        tables[object_set] = pd.read_parquet(summary["tracks"])
    say(f"generated {args.kitchen_videos} SimKitchen videos per object set (30 s at 4 Hz, 20 pairs) -> {out}")
    names = sorted(tables["A"]["sequence"].unique())
    n_train = max(1, (2 * len(names)) // 3)
    train, test_a = _split(tables["A"], n_train)
    models = {"qsrnet (fitted DBN)": fit(qsrnet(), train), "independent HMMs (fitted)": fit(independent_hmms(),
                                                                                             train)}
    say(f"fitted both models on {n_train} set-A videos")
    for label, test in ((f"held-out set A ({len(names) - n_train} videos)", test_a),
                        (f"set B, new object shapes ({args.kitchen_videos} videos)", tables["B"])):
        rows = {name: evaluate(predict(m, test, "filter"), test) for name, m in models.items()}
        rows["thresholds baseline"] = evaluate(thresholds_predict(test), test)
        _table(f"Part 2: SimKitchen exact metrics, {label}", rows)
    print("QTC and QDC ground truth are the calculi's thresholds applied to these exact metrics, so the baseline\n"
          "is exact there by construction; the models earn their keep on RCC (PPi/PP from m1 = 0 contacts) and on\n"
          "noisy perceived metrics (part 3). The calculi preset (--spec qsrnet-calculi) observes through those\n"
          "thresholds: python -m experiments.calculi_eval.\n")


def _split(table, n_train):
    names = sorted(table["sequence"].unique())
    return table[table["sequence"].isin(names[:n_train])], table[table["sequence"].isin(names[n_train:])]


# Part 3's rows: the paper's Table II estimators that need no oracle, in its order.
DEMO_ROWS = ("QSRNet", "Mesh model", "2-D bounding box", "QSRlib", "Thresholds", "Hold last")


def _perceived(args, out, say):
    from experiments.tables import run_table

    result = run_table("table2", out / "table2", videos=args.perceive_videos, folds=args.perceive_folds,
                       seed=args.seed, rows=list(DEMO_ROWS), duration=args.perceive_duration,
                       width=args.perceive_width, height=args.perceive_height, progress=not args.no_progress)
    t = result["timings"]
    say(f"rendered {args.perceive_videos} set-A RGB-D videos ({t['render']['A']:.0f} s), perceived them with the "
        f"ONNX segmenter ({t['perceive']['segmenter']:.0f} s), ran {args.perceive_folds}-fold cross-validation "
        f"over videos -> {out}/table2 (table.md, figures; `qsrk experiment table2` is the full protocol)")
    summary = result["summary"]
    rows = {}
    for _, r in summary[(summary["mode"] == "filter") & (summary["subset"] == "all")].iterrows():
        rows[r["estimator"]] = {c: r[c] for c in ("rcc", "qtc", "qdc")}
    _table(f"Part 3: perceived RGB-D video, Table II protocol ({args.perceive_videos} set-A videos, each held out "
           f"once; mean over {args.perceive_folds} folds)", rows)
    seen = summary[(summary["mode"] == "filter") & (summary["estimator"] == "QSRNet")].set_index("subset")
    print(f"QSRNet on the {100 * seen.loc['seen', 'share']:.0f} % of steps where both objects are seen: RCC "
          f"{seen.loc['seen', 'rcc']:.2f} / QTC {seen.loc['seen', 'qtc']:.2f} / QDC {seen.loc['seen', 'qdc']:.2f} %; "
          f"where one is unseen: {seen.loc['unseen', 'rcc']:.2f} / {seen.loc['unseen', 'qtc']:.2f} / "
          f"{seen.loc['unseen', 'qdc']:.2f} % (experiments/RESULTS.md).\n")
    return result


if __name__ == "__main__":
    sys.exit(main())
